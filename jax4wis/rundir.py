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
- What ``--out`` may be (``check_out``): absent or empty; with ``overwrite``, a folder
  this project wrote (it holds the ``MARKER`` file); never the current folder or one
  that contains it, never an input of the same command or a folder holding one.
- A killed run leaves its temporary folder behind; the next run beside it removes it
  (the folder's name carries the owner's process id), or, for a resumable one
  (``atomic_folder(resume=...)``), takes it over and goes on.
- Folders are created with the user's umask (``mkdtemp`` alone makes them 0700).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
import warnings

import numpy as np

#: the file that marks a folder as written by this project (``--overwrite`` replaces only
#: such folders)
MARKER = ".jax4wis-run"
_RESUME = ".resume.json"   # in a resumable temporary folder: what it is the output of


def _umask() -> int:
    u = os.umask(0o022)
    os.umask(u)
    return u


def _apply_umask(path):
    os.chmod(path, 0o777 & ~_umask())


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:   # another user's process
        return True
    return True


def _temp_prefix(path) -> str:
    return ".tmp-" + os.path.basename(path) + "-"


#: what follows ``.tmp-<name>-`` in a temporary folder's name: its owner's process id,
#: mkdtemp's random part (no "-"), and ".old" for the trash of a swap
_TEMP_TAIL = re.compile(r"pid(\d+)-[A-Za-z0-9_]+(\.old)?")


def stale_temp_folders(path) -> list:
    """Temporary siblings of ``path`` left by runs that were killed:
    ``.tmp-<name>-pid<PID>-<random>`` (and its ``.old`` trash of a swap) whose process no
    longer exists. The pattern is matched whole, so another output's folders (``name-2``)
    are never taken for these."""
    path = os.path.abspath(path)
    parent, prefix = os.path.dirname(path), _temp_prefix(path)
    out = []
    try:
        names = os.listdir(parent)
    except OSError:
        return out
    for n in names:
        m = _TEMP_TAIL.fullmatch(n[len(prefix):]) if n.startswith(prefix) else None
        if m and not _pid_alive(int(m.group(1))):
            out.append(os.path.join(parent, n))
    return out


def temp_sibling(path) -> str:
    """A new empty temporary folder beside ``path`` (same filesystem, so renames are
    atomic), named with this process's id, mode from the umask; the parent is created if
    needed. Temporary folders of killed runs beside ``path`` are removed first."""
    path = os.path.abspath(path)
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    for old in stale_temp_folders(path):
        shutil.rmtree(old, ignore_errors=True)
    tmp = tempfile.mkdtemp(prefix=f"{_temp_prefix(path)}pid{os.getpid()}-", dir=parent)
    _apply_umask(tmp)
    return tmp


def _adopt(path, resume: dict):
    """A killed run's temporary folder for ``path`` made with the same ``resume``
    settings, renamed as this process's, or None."""
    want = json.loads(json.dumps(resume))
    for old in stale_temp_folders(path):
        try:
            with open(os.path.join(old, _RESUME)) as f:
                if json.load(f) != want:
                    continue
        except (OSError, ValueError):
            continue
        new = tempfile.mkdtemp(prefix=f"{_temp_prefix(os.path.abspath(path))}pid{os.getpid()}-",
                               dir=os.path.dirname(os.path.abspath(path)))
        os.rmdir(new)
        os.rename(old, new)
        return new
    return None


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


def _inside(a, b) -> bool:
    """``a`` is ``b`` or lies inside it (real paths)."""
    a, b = os.path.realpath(a), os.path.realpath(b)
    return a == b or a.startswith(b.rstrip(os.sep) + os.sep)


def is_ours(folder, legacy=()) -> bool:
    """``folder`` was written by this project: it holds ``MARKER`` (or one of the
    ``legacy`` files that run folders of earlier versions hold)."""
    return any(os.path.isfile(os.path.join(folder, n)) for n in (MARKER, *legacy))


def mark(folder, command: str) -> None:
    """Write ``MARKER`` into ``folder`` (``command``: which command made it)."""
    write_json(os.path.join(folder, MARKER), {"format": "jax4wis-run/1", "command": command})


def _check_place(out, inputs, flag):
    cwd = os.getcwd()
    if _inside(cwd, out):
        raise OutputError(f"{flag} {out} is the current folder or contains it; name a new "
                          "folder")
    for name, p in inputs:
        if p is not None and os.path.exists(p) and _inside(p, out):
            raise OutputError(f"{flag} {out} is, or holds, {name} {os.path.abspath(p)}, an "
                              "input of this command; name another folder")


def _check_parent(out, flag):
    """``out`` can be made: the nearest existing folder above it is a folder in which a
    folder can be created (tried, and removed at once), so a job fails before its work,
    not after."""
    p = os.path.dirname(out)
    while not os.path.exists(p):
        p = os.path.dirname(p)
    if not os.path.isdir(p):
        raise OutputError(f"{flag} {out} cannot be made: {p} is a file")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".jax4wis-probe-", dir=p))
    except OSError as e:
        raise OutputError(f"{flag} {out} cannot be made in {p}: {e.strerror}") from None


def check_out(out, overwrite: bool, inputs=(), flag="--out") -> str:
    """``out`` as an absolute path if it may be written, else ``OutputError``: absent or
    empty; with ``overwrite``, a folder this project wrote (``MARKER``); never the
    current folder or one holding it, never an input (``inputs``: (flag, path) pairs)
    or a folder holding one."""
    out = os.path.abspath(out)
    _check_place(out, inputs, flag)
    _check_parent(out, flag)
    if os.path.exists(out):
        if not os.path.isdir(out):
            raise OutputError(f"{flag} {out} exists and is not a folder")
        if os.listdir(out):
            if not overwrite:
                raise OutputError(f"{flag} {out} already holds data; pass --overwrite to "
                                  "replace it")
            if not is_ours(out):
                raise OutputError(f"{flag} {out} was not written by jax4wis (no {MARKER} "
                                  "file); --overwrite replaces only such folders")
    return out


def open_run_folder(out, command: str, inputs=(), legacy=(), flag="--out") -> str:
    """A resumable run folder (``train``, ``tune``, ``tune-controller``): created and
    marked if absent or empty; an existing one must be this project's (``is_ours``);
    never the current folder or one holding it, nor an input. Returns its absolute path."""
    out = os.path.abspath(out)
    _check_place(out, inputs, flag)
    _check_parent(out, flag)
    if os.path.exists(out) and not os.path.isdir(out):
        raise OutputError(f"{flag} {out} exists and is not a folder")
    if os.path.isdir(out) and os.listdir(out) and not is_ours(out, legacy):
        raise OutputError(f"{flag} {out} holds files jax4wis did not write; name a new or "
                          "empty folder")
    if not os.path.isdir(out):
        parent = os.path.dirname(out)
        os.makedirs(parent, exist_ok=True)
        os.mkdir(out)
    if not os.path.isfile(os.path.join(out, MARKER)):
        mark(out, command)
    return out


@contextlib.contextmanager
def atomic_folder(out, overwrite: bool, inputs=(), command: str = "jax4wis",
                  resume: dict | None = None):
    """Yield a temporary folder that becomes ``out`` (marked as this project's) only if
    the body succeeds; ``check_out`` first. On an exception the temporary folder is
    removed and ``out`` is untouched, except with ``resume`` (the settings that make the
    output): then an interrupted or killed run's folder is kept, and the next run with
    the same settings takes it over (the body finds what it holds and goes on)."""
    out = check_out(out, overwrite, inputs)
    tmp = _adopt(out, resume) if resume is not None else None
    if tmp is None:
        tmp = temp_sibling(out)
        if resume is not None:
            write_json(os.path.join(tmp, _RESUME), resume)
    try:
        yield tmp
    except BaseException as e:
        if resume is None or not isinstance(e, KeyboardInterrupt):
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    if resume is not None:
        os.remove(os.path.join(tmp, _RESUME))
    mark(tmp, command)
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
