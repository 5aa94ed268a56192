"""Atomic output folders: write into a temporary sibling, then swap it into place."""

from __future__ import annotations

import os
import shutil
import tempfile


def temp_sibling(path) -> str:
    """A new empty temporary folder beside ``path`` (same filesystem, so renames are
    atomic); the parent is created if needed."""
    path = os.path.abspath(path)
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    return tempfile.mkdtemp(prefix=".tmp-" + os.path.basename(path) + "-", dir=parent)


def replace_folder(tmp, path):
    """Make the finished folder ``tmp`` become ``path``, replacing what ``path`` held."""
    path = os.path.abspath(path)
    if os.path.exists(path):
        trash = tmp + ".old"
        os.rename(path, trash)
        os.rename(tmp, path)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.rename(tmp, path)
