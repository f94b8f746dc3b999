"""The driver's side of the cell files: atomic writes, keyed reads, conflicts and the run lock.

Layout under ``OUT``::

    OUT/.ni4c-bench.lock                      the running bench's pid (one bench per OUT)
    OUT/.ni4c-tmp/                            the cells' temporary folders (during a run only)
    OUT/<env-tag>/config.json                 the env's resolved config, with its table_key
    OUT/<env-tag>/cells/<method>_seed<k>.json the cell's record (its cell_key and table_key)
    OUT/<env-tag>/cells/<method>_seed<k>.npz  its arrays
    OUT/<env-tag>/cells/<method>_seed<k>_model/   the saved model (stem ``model``)
    OUT/tb/<env-tag>/<method>_seed<k>/        TensorBoard: the method's own logs + ``bench/``

A cell is finished when its JSON exists with ``status == "ok"`` and the task's ``cell_key``; the
JSON is written last, so an interrupted write leaves an unfinished cell, never a torn one. Only
the driver writes here (`write_cell`); workers return `benchmarks.cells.CellOutput`.

A finished cell needs only its JSON: the tables are built from the records, and a resume skips a
cell whose model and arrays are absent (a committed record keeps the JSON alone; the figures
that draw arrays keep their earlier files then). The paths a record holds are relative to
``OUT`` (`portable`): ``model_path`` and the TensorBoard ``dir``; ``arrays`` is a file name in
the cell's own folder.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import socket
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.cells import CellOutput, Task
from ni4c_learn.io import atomic_write_bytes, to_jsonable

__all__ = ["write_cell", "read_record", "finished", "key_conflicts", "table_records",
           "portable", "portable_argv", "record_text", "write_record", "write_bytes",
           "write_text", "write_json",
           "RunLock", "LockHeld", "LOCK_NAME", "UnsafePath", "check_inside", "stale_cells",
           "read_cell", "record_problem",
           "proc_start", "boot_id", "reset_tmp", "TMP_NAME"]

LOCK_NAME = ".ni4c-bench.lock"


def record_text(obj: Any) -> str:
    """A record as JSON text: one line per top-level key (its value compact), so that a record's
    long number lists take a line, not a line per number."""
    items = to_jsonable(obj).items()
    body = ",\n".join(f"  {json.dumps(k, ensure_ascii=False)}: "
                      f"{json.dumps(v, ensure_ascii=False, allow_nan=False)}" for k, v in items)
    return "{\n" + body + "\n}\n"


def write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (`ni4c_learn.io.atomic_write_bytes`: the old file
    stays whole until the new one is complete). Every file the driver writes goes through here,
    so an `OSError` (a full disk) always names the file: one without a file name is raised again
    with ``path`` as its ``filename``."""
    try:
        atomic_write_bytes(path, data)
    except OSError as exc:
        if exc.filename is not None:
            raise
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write UTF-8 ``text`` atomically (`write_bytes`)."""
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike[str], obj: Any, sort_keys: bool = True) -> None:
    """JSON-dump ``to_jsonable(obj)`` (indented) atomically (`write_bytes`)."""
    write_text(path, json.dumps(to_jsonable(obj), indent=2, sort_keys=sort_keys) + "\n")


def write_record(path: str | os.PathLike[str], obj: dict[str, Any]) -> None:
    """Write a record (`record_text`) atomically."""
    write_text(path, record_text(obj))


def portable(path: str | os.PathLike[str], root: str | os.PathLike[str]) -> str:
    """``path`` as a record stores it: relative to ``root`` (the results folder), in POSIX form,
    so that a record names no folder of the machine that wrote it."""
    rel = os.path.relpath(Path(path).resolve(), Path(root).resolve())
    return Path(rel).as_posix()


def portable_argv(argv: Sequence[str], root: str | os.PathLike[str]) -> list[str]:
    """A command line as a record stores it: every absolute path in it (a token, or the value of
    a ``--flag=VALUE`` token) made relative to ``root`` (`portable`)."""
    out = []
    for tok in argv:
        flag, eq, value = tok.partition("=") if tok.startswith("-") else ("", "", tok)
        if os.path.isabs(value):
            value = portable(value, root)
        out.append(f"{flag}{eq}{value}")
    return out


class UnsafePath(Exception):
    """A path the bench would write lies outside ``--out`` (through a symbolic link)."""


def check_inside(path: str | os.PathLike[str], root: str | os.PathLike[str]) -> None:
    """Raise `UnsafePath` unless writing ``path`` stays inside ``root`` (the ``--out`` folder).

    ``path`` is checked before it is resolved: it must lie under ``root`` as written, and no
    folder or file on the way from ``root`` to it may be a symbolic link that leads outside
    ``root`` (a link that stays inside is fine; ``root`` itself may be a link).
    """
    root_abs = os.path.abspath(root)
    rel = os.path.relpath(os.path.abspath(path), root_abs)
    if rel == os.pardir or rel.startswith(os.pardir + os.sep) or os.path.isabs(rel):
        raise UnsafePath(f"{path} lies outside --out {root}")
    real_root = Path(root_abs).resolve()
    cur = Path(root_abs)
    for part in Path(rel).parts:
        if part == os.curdir:
            continue
        cur = cur / part
        if cur.is_symlink():
            target = cur.resolve()
            if target != real_root and real_root not in target.parents:
                raise UnsafePath(f"{cur} is a symbolic link to {target}, outside --out {root}: "
                                 "remove the link, or use another --out")
        elif not cur.exists():
            return


def task_paths(task: Task) -> list[Path]:
    """Every path `write_cell` writes for ``task``."""
    return [task.cell_json, task.cell_npz, task.model_dir, task.tb_dir]


def _write_tree(root: Path, files: dict[str, bytes]) -> None:
    root.mkdir(parents=True, exist_ok=True)
    for rel, data in files.items():
        target = (root / rel).resolve()
        if root.resolve() not in target.parents:
            raise ValueError(f"model/TensorBoard file {rel!r} escapes its folder")
        write_bytes(target, data)


def write_cell(task: Task, output: CellOutput) -> dict[str, Any]:
    """Write a cell's model, arrays, TensorBoard files and (last) its JSON record, atomically.

    Returns the record as written (``model_path``, ``arrays`` and ``tensorboard`` added; their
    paths relative to the task's ``out_dir``). Raises `UnsafePath` (writing nothing) when a
    symbolic link would lead one of its paths out of the task's ``out_dir``.
    """
    for path in task_paths(task):
        check_inside(path, task.out_dir)
    rec = dict(output.record)
    cell_json = task.cell_json
    cell_json.parent.mkdir(parents=True, exist_ok=True)
    if cell_json.exists():  # the old record goes first: a half-written cell is never "finished"
        cell_json.unlink()
    if output.ok:
        model_dir = task.model_dir
        tmp = model_dir.parent / f".{model_dir.name}.tmp{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        _write_tree(tmp, output.model_files)
        old = model_dir.parent / f".{model_dir.name}.old{os.getpid()}"
        if model_dir.exists():
            os.replace(model_dir, old)
        os.replace(tmp, model_dir)
        shutil.rmtree(old, ignore_errors=True)
        rec["model_path"] = portable(model_dir / "model", task.out_dir)
        buf = io.BytesIO()
        np.savez_compressed(buf, **output.arrays)
        write_bytes(task.cell_npz, buf.getvalue())
        rec["arrays"] = task.cell_npz.name
    shutil.rmtree(task.tb_dir, ignore_errors=True)
    if output.tb_files:
        _write_tree(task.tb_dir, output.tb_files)
    rec["tensorboard"] = {"dir": portable(task.tb_dir, task.out_dir),
                          "method_files": len(output.tb_files)}
    if output.ok:
        try:
            _log_tensorboard(rec, task.tb_dir, curves=not output.tb_files)
        except Exception as exc:  # noqa: BLE001 - TB is a convenience
            warnings.warn(f"TensorBoard logging failed: {exc}", stacklevel=2)
    write_record(cell_json, rec)
    return rec


def _log_tensorboard(rec: dict[str, Any], tb_dir: Path, curves: bool) -> None:
    """Write the cell's eval numbers (and its curves, if the method wrote no TB logs) to TB."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # pragma: no cover
        return
    writer = SummaryWriter(log_dir=str(Path(tb_dir) / "bench"))
    try:
        if curves:
            for key, vals in (rec.get("learning_curves") or {}).items():
                for step, v in enumerate(vals):
                    if v is not None:
                        writer.add_scalar(key, v, step)
        roa = rec.get("roa") or {}
        for key in ("fraction", "fraction_inside_train", "fraction_outside_train"):
            if roa.get(key) is not None:
                writer.add_scalar(f"eval/roa_{key}", roa[key], 0)
        for key in ("samples_used", "plant_samples", "fit_seconds"):
            if rec.get(key) is not None:
                writer.add_scalar(f"eval/{key}", rec[key], 0)
    finally:
        writer.close()


def read_record(path: Path) -> dict[str, Any] | None:
    """A cell JSON, or None if missing or unreadable."""
    try:
        rec = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return rec if isinstance(rec, dict) else None


_NUMBER = (int, float)
# The fields the tables and figures read from a cell record, and the types they must have
# (a missing field, or null, is always fine except for the first three).
_REQUIRED = {"method": str, "seed": int, "status": str}
_FIELDS: dict[str, Any] = {
    "samples_used": _NUMBER, "plant_samples": _NUMBER, "fit_seconds": _NUMBER,
    "eval_seconds": _NUMBER, "certify_seconds": _NUMBER, "cell_seconds": _NUMBER,
    "code": str, "cell_key": str, "table_key": str, "arrays": str, "model_path": str,
    "error": dict, "load_error": dict, "options": dict, "budget": dict, "key": dict,
    "learning_curves": {"*": [_NUMBER]},
    "extras": {"tuning_steps": _NUMBER},
    "roa": {"fraction": _NUMBER, "fraction_inside_train": _NUMBER,
            "fraction_outside_train": _NUMBER, "n": _NUMBER, "n_inside_train": _NUMBER,
            "n_outside_train": _NUMBER, "ci95": "pair", "ci95_inside_train": "pair",
            "ci95_outside_train": "pair"},
    "roa_loose": {"fraction": _NUMBER, "ci95": "pair", "v_threshold": _NUMBER},
    "roa_exempt": {"pole_only": {"fraction": _NUMBER, "ci95": "pair"}},
    "certified": {"error": dict, "classifier": {"contained_failed": _NUMBER},
                  "fraction": _NUMBER, "fraction_ci95": "pair", "c": _NUMBER,
                  "plant_queries": _NUMBER, "confidence": _NUMBER},
}


def _type_problem(name: str, value: Any, spec: Any) -> str | None:
    if value is None:
        return None
    if spec == "pair":
        if (isinstance(value, list) and len(value) == 2
                and all(v is None or (isinstance(v, _NUMBER) and not isinstance(v, bool))
                        for v in value)):
            return None
        return f"{name} is {value!r}, expected a list of two numbers"
    if isinstance(spec, list):  # a list of values of spec[0]
        if not isinstance(value, list):
            return f"{name} is {value!r}, expected a list"
        for i, v in enumerate(value):
            problem = _type_problem(f"{name}[{i}]", v, spec[0])
            if problem:
                return problem
        return None
    if isinstance(spec, dict):
        if not isinstance(value, dict):
            return f"{name} is {value!r}, expected an object"
        for key, v in value.items():
            sub = spec.get(key, spec.get("*"))
            problem = None if sub is None else _type_problem(f"{name}.{key}", v, sub)
            if problem:
                return problem
        return None
    if isinstance(value, bool) and spec is not bool or not isinstance(value, spec):
        kind = {str: "a string", int: "an integer", dict: "an object"}.get(spec, "a number")
        return f"{name} is {value!r}, expected {kind}"
    return None


def record_problem(rec: Any) -> str | None:
    """What makes ``rec`` unusable as a cell record (a field the tables read has the wrong type,
    or ``method``, ``seed`` or ``status`` is missing), or None when it is usable."""
    if not isinstance(rec, dict):
        return f"expected a JSON object, got {type(rec).__name__}"
    for name, spec in _REQUIRED.items():
        if rec.get(name) is None:
            return f"{name} is missing"
        problem = _type_problem(name, rec[name], spec)
        if problem:
            return problem
    for name, spec in _FIELDS.items():
        problem = _type_problem(name, rec.get(name), spec)
        if problem:
            return problem
    return None


_WARNED: set[tuple[str, str]] = set()


def read_cell(path: Path) -> dict[str, Any] | None:
    """A cell record (`read_record`) that the tables can use, or None: missing, unreadable, or
    malformed (`record_problem`; then a warning naming the file goes to stderr, once)."""
    rec = read_record(path)
    if rec is None:
        return None
    problem = record_problem(rec)
    if problem is None:
        return rec
    if (str(path), problem) not in _WARNED:
        _WARNED.add((str(path), problem))
        print(f"ni4c-bench: warning: skipping cell file {path}: {problem}", file=sys.stderr)
    return None


def finished(task: Task) -> bool:
    """Whether the task's cell is on disk, finished, usable, with the task's key."""
    rec = read_cell(task.cell_json)
    return rec is not None and rec.get("status") == "ok" and rec.get("cell_key") == task.cell_key


def _diff(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for k in sorted(set(old) | set(new)):
            out += _diff(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    return [] if old == new else [f"{prefix.rstrip('.')}: {old!r} -> {new!r}"]


# Parts of a cell's key that the code, not the command, decides: a cell that differs from the
# task only there is stale (made by other code, or under other option defaults) and is
# recomputed without --rerun.
STALE_PARTS = ("resolved", "code")


def _stale_diff(rec: dict[str, Any], task: Task) -> list[str] | None:
    """What differs between a record's key and ``task``'s when only `STALE_PARTS` differ
    (None: the record is of another configuration, or has the task's key)."""
    key = rec.get("key")
    if rec.get("cell_key") == task.cell_key or not isinstance(key, dict):
        return None
    diff = _diff(key, task.key_payload())
    stale = all(d.split(":", 1)[0].split(".", 1)[0] in STALE_PARTS for d in diff)
    return diff if diff and stale else None


def stale_cells(tasks: Sequence[Task]) -> list[str]:
    """The cells on disk that this run recomputes because they were made by other code or under
    other option defaults (their key differs from the task's only in `STALE_PARTS`), each with
    what differs."""
    out = []
    for t in tasks:
        rec = read_cell(t.cell_json)
        diff = None if rec is None else _stale_diff(rec, t)
        if diff:
            out.append(f"{t.cell_json} ({'; '.join(diff[:4])})")
    return out


def key_conflicts(tasks: Sequence[Task]) -> list[str]:
    """Existing files this run would overwrite although they belong to another configuration.

    A cell JSON with another ``cell_key`` (unless it differs only in `STALE_PARTS`: a stale
    cell, see `stale_cells`), and an env ``config.json`` with another ``table_key`` (its table
    would be rewritten from other cells), each with what differs.
    """
    out: list[str] = []
    seen_env: set[Path] = set()
    for t in tasks:
        rec = read_cell(t.cell_json)
        if (rec is not None and rec.get("cell_key") != t.cell_key
                and _stale_diff(rec, t) is None):
            diff = _diff(rec.get("key") or {}, t.key_payload())[:4]
            out.append(f"{t.cell_json} ({'; '.join(diff) or 'older cell format'})")
        if t.env_dir in seen_env:
            continue
        seen_env.add(t.env_dir)
        cfg = read_record(t.env_dir / "config.json")
        if cfg is not None and cfg.get("table_key") != t.table_key:
            diff = _diff(cfg.get("table") or {}, t.table_payload())[:4]
            out.append(f"{t.env_dir / 'table.md'} ({'; '.join(diff) or 'older table format'})")
    return out


def table_records(tasks: Sequence[Task], env_dir: Path,
                  expected_key: Callable[[str, int], str | None] | None = None
                  ) -> list[dict[str, Any]]:
    """The records one env's table is built from: this run's cells (a cell on disk with another
    key counts as ``missing``; a malformed one, `record_problem`, as an ``error`` naming its
    file, with a warning), then finished cells of earlier runs in ``env_dir/cells`` with the
    same ``table_key`` (same env, budget level, evaluation and versions) whose ``cell_key`` is
    ``expected_key(method, seed)`` (the key this configuration gives that cell; None: skip it)."""
    recs: list[dict[str, Any]] = []
    mine = {(t.method, t.seed) for t in tasks}
    for t in tasks:
        rec, raw = read_cell(t.cell_json), read_record(t.cell_json)
        if rec is None and raw is not None:
            rec = {"method": t.method, "seed": t.seed, "status": "error",
                   "error": {"type": "malformed cell file",
                             "message": f"{t.cell_json}: {record_problem(raw)}"}}
        elif rec is None or rec.get("cell_key") != t.cell_key:
            rec = {"method": t.method, "seed": t.seed, "status": "missing",
                   "error": {"type": "missing", "message": "the cell did not finish"}}
        recs.append(rec)
    if tasks and expected_key is not None:
        table_key = tasks[0].table_key
        extra = []
        for path in sorted((env_dir / "cells").glob("*.json")):
            rec = read_cell(path)
            if rec is None or rec.get("table_key") != table_key or rec.get("status") != "ok":
                continue
            method, seed = str(rec.get("method")), int(rec.get("seed") or 0)
            if (method, seed) in mine or rec.get("cell_key") != expected_key(method, seed):
                continue
            extra.append(rec)
        recs += sorted(extra, key=lambda r: (str(r.get("method")), int(r.get("seed") or 0)))
    return recs


# -------------------------------------------------------------------------------- the run lock
class LockHeld(RuntimeError):
    """Another live bench holds ``OUT``'s lock."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OverflowError, ValueError):
        return False
    return True


def proc_start(pid: int) -> str | None:
    """The start time of process ``pid`` (field 22 of ``/proc/PID/stat``, clock ticks since
    boot), or None where it cannot be read (no such process, no ``/proc``)."""
    try:
        text = Path(f"/proc/{int(pid)}/stat").read_text()
        return text[text.rindex(")") + 2:].split()[19]
    except (OSError, ValueError, IndexError):
        return None


def boot_id() -> str | None:
    """This boot's id (``/proc/sys/kernel/random/boot_id``), or None without it."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip() or None
    except OSError:
        return None


def _holder_pid(holder: Any) -> int | None:
    """The pid of a well-formed lock record (a JSON object with an integer ``pid`` > 0 and a
    string ``host``), else None."""
    if not isinstance(holder, dict):
        return None
    pid = holder.get("pid")
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return None
    return pid if isinstance(holder.get("host"), str) else None


class RunLock:
    """``OUT/.ni4c-bench.lock``: one bench per output folder.

    The lock file holds the holder's pid, host, boot id (``/proc/sys/kernel/random/boot_id``),
    the process's start time (field 22 of ``/proc/PID/stat``) and the wall-clock start. It is
    created with ``O_EXCL``. A lock of this host is stale, and taken over, when its pid is dead,
    when it was written in another boot, or when the live process of that pid started at
    another time than the holder did (the pid was reused by an unrelated process); a lock
    without those fields (an older bench's) is judged by its pid alone. A lock that is not a
    JSON object with an integer ``pid`` and a string ``host`` (garbage, a half-written or
    hand-edited file) is stale too. A live holder, or any holder on another host (a shared
    folder: its process cannot be checked from here), raises `LockHeld` with a message naming
    the lock file and the pid. Released on exit (also on Ctrl-C); a SIGKILLed bench leaves a
    stale lock that the next run takes over.
    """

    def __init__(self, out: Path) -> None:
        self.path = Path(out) / LOCK_NAME
        self.host = socket.gethostname()
        self._held = False

    def _payload(self) -> bytes:
        return json.dumps({"pid": os.getpid(), "host": self.host, "boot_id": boot_id(),
                           "proc_start": proc_start(os.getpid()),
                           "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
                          ).encode()

    def _holder(self) -> dict[str, Any] | None:
        return read_record(self.path)

    def _stale(self, holder: dict[str, Any], pid: int) -> bool:
        """Whether a well-formed lock of ``pid`` on this host names no live holder."""
        if pid == os.getpid():
            return True
        if not _alive(pid):
            return True
        mine, theirs = boot_id(), holder.get("boot_id")
        if mine and isinstance(theirs, str) and theirs != mine:
            return True  # written before this machine's last boot
        recorded, now = holder.get("proc_start"), proc_start(pid)
        return recorded is not None and now is not None and str(recorded) != now

    def acquire(self) -> RunLock:
        for _ in range(5):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                pid = _holder_pid(holder)
                if pid is None:  # being written, or garbage: look again, then take it
                    time.sleep(0.1)
                    holder = self._holder()
                    pid = _holder_pid(holder)
                if holder is None or pid is None:
                    self._take_over(holder)
                    continue
                same_host = holder.get("host") == self.host
                if same_host and self._stale(holder, pid):
                    self._take_over(holder)
                    continue
                where = "" if same_host else f" on host {holder.get('host')}"
                raise LockHeld(
                    f"another ni4c-bench (pid {pid}{where}, started {holder.get('started')}) "
                    f"is writing to this --out: lock {self.path}. Wait for it to finish, or use "
                    "another --out; delete the lock file only if that process is gone."
                ) from None
            with os.fdopen(fd, "wb") as fh:
                fh.write(self._payload())
            self._held = True
            return self
        raise LockHeld(f"could not take the lock {self.path} (it keeps changing)")

    def _take_over(self, holder: Any) -> None:
        """Remove a stale lock, if it is still the one we saw."""
        if self._holder() == holder:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass

    def release(self) -> None:
        if not self._held:
            return
        holder = self._holder()
        if _holder_pid(holder) == os.getpid():
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
        self._held = False

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


TMP_NAME = ".ni4c-tmp"


def reset_tmp(out: Path, keep: bool = True) -> Path:
    """``OUT/.ni4c-tmp``, the cells' temporary folders (`benchmarks.cells.Task.tmp_root`),
    emptied of what a killed worker left there (the caller holds the run lock, so no cell of
    another run is using it); created again unless ``keep`` is False (the end of a run)."""
    root = Path(out) / TMP_NAME
    if root.is_symlink():
        root.unlink()
    shutil.rmtree(root, ignore_errors=True)
    if keep:
        root.mkdir(parents=True, exist_ok=True)
    return root


def clean_stale_tmp(dirs: Iterable[Path]) -> None:
    """Remove ``.<model>.tmp<pid>`` / ``.old<pid>`` folders left by a killed driver."""
    for d in dirs:
        for p in Path(d).glob(".*_model.*"):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
