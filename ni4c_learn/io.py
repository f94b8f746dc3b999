"""Atomic file writes and JSON conversion shared by the learner, the baselines and the bench.

Nothing a user made is lost to an interrupted write: every file is written to a temporary file in
the same folder and moved into place with ``os.replace``. The file gets the mode ``open()`` would
give a new file, ``0o666 & ~umask`` (``tempfile.mkstemp`` alone would leave it ``0o600``, unreadable
by collaborators).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "atomic_folder",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "to_jsonable",
    "current_umask",
]


_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process umask, read without changing it where the OS allows.

    Linux reports it in ``/proc/self/status``; elsewhere it is read with ``os.umask`` under a
    lock, setting the restrictive ``0o077`` for the instant in between (a file another thread
    creates in that instant is at worst private, never world-writable).

    Returns
    -------
    int
        The umask, e.g. ``0o022``.
    """
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:
        old = os.umask(0o077)
        os.umask(old)
    return old


def _set_default_mode(fd: int, tmp: str) -> None:
    """Give the temporary file the mode a new file from ``open()`` would have."""
    mode = 0o666 & ~current_umask()
    if hasattr(os, "fchmod"):
        os.fchmod(fd, mode)
    else:  # pragma: no cover - platforms without fchmod
        os.chmod(tmp, mode)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder + os.replace).

    Parameters
    ----------
    path : str or os.PathLike
        Destination; missing parent folders are created.
    data : bytes
        The whole content.

    Notes
    -----
    The final file has mode ``0o666 & ~umask``, as a file created by ``open(path, "wb")``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            _set_default_mode(fh.fileno(), tmp)
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any, sort_keys: bool = True) -> None:
    """JSON-dump ``to_jsonable(obj)`` to ``path`` atomically (indented)."""
    text = json.dumps(to_jsonable(obj), indent=2, sort_keys=sort_keys) + "\n"
    atomic_write_text(path, text)


def to_jsonable(obj: Any) -> Any:
    """Plain JSON values from numpy scalars/arrays, tuples, paths; non-finite floats -> None.

    Complex arrays with a zero imaginary part become real lists, others ``{"real", "imag"}``;
    any other object becomes its ``repr`` (a results file is never lost to an odd value).
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        if np.iscomplexobj(obj):
            if np.allclose(obj.imag, 0.0):
                return to_jsonable(obj.real.tolist())
            return {"real": to_jsonable(obj.real.tolist()), "imag": to_jsonable(obj.imag.tolist())}
        return to_jsonable(obj.tolist())
    if isinstance(obj, (complex, np.complexfloating)):
        return [float(obj.real), float(obj.imag)]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (str, int)):
        return obj
    return repr(obj)


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Write a folder as one unit: yields a new temporary folder beside ``path``; when the block
    ends without an error it replaces ``path`` (an existing folder is moved aside first and
    removed after the rename), so a reader sees the old folder or the new one, never a mix.
    On an error (or an interrupt) the temporary folder is removed and ``path`` is untouched.

    Raises
    ------
    ValueError
        If ``path`` exists and is not a folder (a file, or a link: nothing is written through
        it).
    """
    path = Path(path)
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise ValueError(f"{path}: expected a folder to write into, found a file or a link")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent))
    os.chmod(tmp, 0o777 & ~current_umask())
    try:
        yield tmp
        old = None
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.rmdir(old)
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
