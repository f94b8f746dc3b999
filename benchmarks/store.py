"""The driver's side of the cell files: atomic writes, keyed reads, conflicts and the run lock.

Layout under ``OUT``::

    OUT/.ni4c-bench.lock                      the running bench's pid (one bench per OUT)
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
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.cells import CellOutput, Task
from ni4c_learn.io import atomic_write_bytes, atomic_write_text, to_jsonable

__all__ = ["write_cell", "read_record", "finished", "key_conflicts", "table_records",
           "portable", "portable_argv", "record_text", "write_record",
           "RunLock", "LockHeld", "LOCK_NAME"]

LOCK_NAME = ".ni4c-bench.lock"


def record_text(obj: Any) -> str:
    """A record as JSON text: one line per top-level key (its value compact), so that a record's
    long number lists take a line, not a line per number."""
    items = to_jsonable(obj).items()
    body = ",\n".join(f"  {json.dumps(k, ensure_ascii=False)}: "
                      f"{json.dumps(v, ensure_ascii=False, allow_nan=False)}" for k, v in items)
    return "{\n" + body + "\n}\n"


def write_record(path: str | os.PathLike[str], obj: dict[str, Any]) -> None:
    """Write a record (`record_text`) atomically."""
    atomic_write_text(path, record_text(obj))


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


def _write_tree(root: Path, files: dict[str, bytes]) -> None:
    root.mkdir(parents=True, exist_ok=True)
    for rel, data in files.items():
        target = (root / rel).resolve()
        if root.resolve() not in target.parents:
            raise ValueError(f"model/TensorBoard file {rel!r} escapes its folder")
        atomic_write_bytes(target, data)


def write_cell(task: Task, output: CellOutput) -> dict[str, Any]:
    """Write a cell's model, arrays, TensorBoard files and (last) its JSON record, atomically.

    Returns the record as written (``model_path``, ``arrays`` and ``tensorboard`` added; their
    paths relative to the task's ``out_dir``).
    """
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
        atomic_write_bytes(task.cell_npz, buf.getvalue())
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


def finished(task: Task) -> bool:
    """Whether the task's cell is on disk, finished, with the task's key."""
    rec = read_record(task.cell_json)
    return rec is not None and rec.get("status") == "ok" and rec.get("cell_key") == task.cell_key


def _diff(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for k in sorted(set(old) | set(new)):
            out += _diff(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    return [] if old == new else [f"{prefix.rstrip('.')}: {old!r} -> {new!r}"]


def key_conflicts(tasks: Sequence[Task]) -> list[str]:
    """Existing files this run would overwrite although they belong to another configuration.

    A cell JSON with another ``cell_key``, and an env ``config.json`` with another
    ``table_key`` (its table would be rewritten from other cells), each with what differs.
    """
    out: list[str] = []
    seen_env: set[Path] = set()
    for t in tasks:
        rec = read_record(t.cell_json)
        if rec is not None and rec.get("cell_key") != t.cell_key:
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
    key counts as ``missing``), then finished cells of earlier runs in ``env_dir/cells`` with the
    same ``table_key`` (same env, budget level, evaluation and versions) whose ``cell_key`` is
    ``expected_key(method, seed)`` (the key this configuration gives that cell; None: skip it)."""
    recs: list[dict[str, Any]] = []
    mine = {(t.method, t.seed) for t in tasks}
    for t in tasks:
        rec = read_record(t.cell_json)
        if rec is None or rec.get("cell_key") != t.cell_key:
            rec = {"method": t.method, "seed": t.seed, "status": "missing",
                   "error": {"type": "missing", "message": "the cell did not finish"}}
        recs.append(rec)
    if tasks and expected_key is not None:
        table_key = tasks[0].table_key
        extra = []
        for path in sorted((env_dir / "cells").glob("*.json")):
            rec = read_record(path)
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
    return True


class RunLock:
    """``OUT/.ni4c-bench.lock``: one bench per output folder.

    The lock file holds the holder's pid, host and start time. It is created with ``O_EXCL``; a
    lock whose pid is dead (on this host) is stale and taken over; a live holder raises
    `LockHeld` with a message naming the lock file and the pid. Released on exit (also on
    Ctrl-C); a SIGKILLed bench leaves a stale lock that the next run takes over.
    """

    def __init__(self, out: Path) -> None:
        self.path = Path(out) / LOCK_NAME
        self.host = socket.gethostname()
        self._held = False

    def _payload(self) -> bytes:
        return json.dumps({"pid": os.getpid(), "host": self.host,
                           "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
                          ).encode()

    def _holder(self) -> dict[str, Any] | None:
        return read_record(self.path)

    def acquire(self) -> RunLock:
        for _ in range(5):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                if holder is None:  # being written, or garbage: look again, then take it
                    time.sleep(0.1)
                    holder = self._holder()
                    if holder is None:
                        self._take_over(None)
                        continue
                pid = int(holder.get("pid", -1))
                same_host = holder.get("host") == self.host
                if pid == os.getpid() or (same_host and not _alive(pid)):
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

    def _take_over(self, holder: dict[str, Any] | None) -> None:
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
        if holder is not None and int(holder.get("pid", -1)) == os.getpid():
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
        self._held = False

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def clean_stale_tmp(dirs: Iterable[Path]) -> None:
    """Remove ``.<model>.tmp<pid>`` / ``.old<pid>`` folders left by a killed driver."""
    for d in dirs:
        for p in Path(d).glob(".*_model.*"):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
