"""Run folders: what a command may write to, and how it writes so that a crash never
leaves half a result.

- Whole folders are written atomically: into a temporary sibling (same filesystem), then
  renamed into place (``atomic_folder``, ``write_folder``).
- Single files are replaced atomically (``write_json``, ``save_npz``: a temporary file,
  fsynced, then ``os.replace``).
- Logs are JSON lines appended and fsynced one at a time (``append_jsonl``); a torn last
  line (a crash mid-write) is dropped on reading (``read_jsonl``).
- A resumable run stores what it was started with (``check_identity``); a resume with
  other settings is refused, naming what differs.
- ``check_out``: an output folder may be written if it is absent or empty, or with
  ``overwrite``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import warnings

import numpy as np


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


class OutputError(ValueError):
    """An output folder that may not be written (the message names why)."""


def check_out(out, overwrite: bool) -> str:
    """``out`` as an absolute path, if it may be written: absent, empty, or ``overwrite``."""
    out = os.path.abspath(out)
    if os.path.exists(out):
        if not os.path.isdir(out):
            raise OutputError(f"--out {out} exists and is not a folder")
        if os.listdir(out) and not overwrite:
            raise OutputError(f"--out {out} already holds data; pass --overwrite to replace it")
    return out


@contextlib.contextmanager
def atomic_folder(out, overwrite: bool):
    """Yield a temporary folder that becomes ``out`` only if the body succeeds (checked
    by ``check_out`` first); on any exception it is removed and ``out`` is untouched."""
    out = check_out(out, overwrite)
    tmp = temp_sibling(out)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    replace_folder(tmp, out)


def write_folder(path, files: dict):
    """Write ``{name: bytes}`` as the folder ``path``, atomically: into a temporary sibling,
    which replaces ``path`` only when every file is written and synced."""
    tmp = temp_sibling(path)
    try:
        for name, data in files.items():
            with open(os.path.join(tmp, name), "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        replace_folder(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _replace_file(path, write, mode="w"):
    tmp = os.fspath(path) + ".tmp"
    with open(tmp, mode) as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_json(path, obj, *, sort_keys=False, allow_nan=True):
    """Replace the file ``path`` by ``obj`` as indented JSON, atomically."""
    _replace_file(path, lambda f: json.dump(obj, f, indent=1, sort_keys=sort_keys,
                                            allow_nan=allow_nan))


def save_npz(path, **arrays):
    """Replace the file ``path`` by an ``.npz`` of ``arrays``, atomically."""
    _replace_file(path, lambda f: np.savez(f, **arrays), "wb")


def append_jsonl(path, obj) -> None:
    """Append one JSON line to a log and fsync it (a crash loses at most that line)."""
    with open(path, "a") as f:
        f.write(json.dumps(obj, allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path, warn_torn=False) -> list:
    """The objects of a JSON-lines file ([] if it does not exist). A torn last line (no
    final newline: a crash mid-write) is dropped, with a warning if ``warn_torn``; any
    other line that is not JSON is an error naming the line."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        text = f.read()
    if text and not text.endswith("\n"):
        if warn_torn:
            warnings.warn(f"{path}: ignoring a torn last line", stacklevel=2)
        text = text[: text.rfind("\n") + 1]
    out = []
    for k, ln in enumerate(text.splitlines()):
        if not ln.strip():
            continue
        try:
            out.append(json.loads(ln))
        except json.JSONDecodeError:
            raise ValueError(f"{path}: line {k + 1} is not JSON (corrupt run folder)") from None
    return out


def rewrite_jsonl(path, rows):
    """Replace a JSON-lines file by ``rows``, atomically (e.g. cut back to a checkpoint)."""
    _replace_file(path, lambda f: f.writelines(json.dumps(r, allow_nan=False) + "\n"
                                               for r in rows))


def check_identity(path, want: dict, what: str, hint: str) -> None:
    """Record ``want`` (what a resumable run was started with) at ``path``, or, if the
    file exists, check that it equals ``want``; otherwise raise ValueError saying the
    folder holds a run with another ``what``, the differing keys, then ``hint`` (what
    the user can do)."""
    if not os.path.exists(path):
        write_json(path, want, allow_nan=False)
        return
    try:
        with open(path) as f:
            have = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable ({e})") from None
    want = json.loads(json.dumps(want))
    if have != want:
        diff = _differing_keys(have, want)
        raise ValueError(f"{os.path.dirname(os.path.abspath(path))} holds a run with another "
                         f"{what} (differs in {', '.join(diff)}); {hint}")


def _differing_keys(a, b, pre="") -> list:
    """Dotted names of the keys where two JSON objects differ, descending into dicts."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return [pre or "(whole file)"] if a != b else []
    out = []
    for k in sorted(set(a) | set(b), key=str):
        if k not in a or k not in b:
            out.append(pre + str(k))
        else:
            out += _differing_keys(a[k], b[k], f"{pre}{k}.")
    return [o.rstrip(".") for o in out]
