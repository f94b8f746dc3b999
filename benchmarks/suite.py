"""The runner of ``ni4c-bench --suite paper``: the head-to-head plus the paper's studies.

One suite run (under the bench's lock on ``--out``):

1. The head-to-head cells (`benchmarks.driver.make_tasks` of the suite's plants and methods) and
   every study's cells (`benchmarks.studies`: the same `benchmarks.cells.Task`, with other budgets
   or options, under ``OUT/studies/<name>/``) run in **one** backend run (``--jobs``,
   ``--backend``, longest first, one progress bar). A study cell with the key of a head-to-head
   cell *is* that cell (run once, read from the head-to-head folder). Finished cells are skipped
   (resume); ``--rerun`` runs them again.
2. The head-to-head tables and figures are written as by a plain bench run.
3. Each study writes ``OUT/studies/<name>/``: ``table.md``, ``table.csv``, ``table.json``, a PNG
   figure and ``config.json`` (the command, versions, resolved settings and the keys of the cells
   it read), written last. A study whose ``config.json`` holds the same resolved key and whose
   files are all present is skipped; a study that fails is reported and the others go on.

``--study NAMES`` runs only those studies and the cells they read (a head-to-head cell a study
reads is run; the others are not); the head-to-head tables are still written from what is on
disk, and ``studies/index.json`` keeps the other studies' entries.

The studies run on the first of ``--seeds``; their settings per budget level are in
`benchmarks.suite_def`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from benchmarks import store
from benchmarks.backends import Backend
from benchmarks.cells import Task, key_versions
from benchmarks.driver import make_tasks, run_cells, versions
from ni4c_learn.io import to_jsonable

__all__ = ["run_suite", "study_dir", "StudyContext"]


def study_dir(out: Path, name: str) -> Path:
    """``OUT/studies/<name>``."""
    return Path(out) / "studies" / name


class StudyContext:
    """What a study sees: the resolved ``args``, ``out``, the head-to-head tasks, the level."""

    def __init__(self, args: argparse.Namespace, out: Path, head: list[Task]) -> None:
        self.args = args
        self.out = Path(out)
        self.head = head
        self.level = args.budget
        self.seed = int(args.seeds[0])
        self._by_key = {t.cell_key: t for t in head}

    def head_task(self, env_id: str, kwargs: dict[str, Any], method: str) -> Task | None:
        """The head-to-head task of ``(env, method)`` at the study seed (None if not run)."""
        for t in self.head:
            if (t.env_id == env_id and dict(t.env_kwargs) == dict(kwargs)
                    and t.method == method and t.seed == self.seed):
                return t
        return None

    def canonical(self, task: Task) -> Task:
        """``task`` itself, or the head-to-head task with the same cell key."""
        return self._by_key.get(task.cell_key, task)


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(to_jsonable(obj), sort_keys=True).encode()).hexdigest()[:16]


def _plan(ctx: StudyContext, names: list[str] | None = None
          ) -> tuple[list[Any], dict[str, list[Task]], list[Task]]:
    """The studies (all, or those ``names``), their (canonical) cells, and the study cells not
    among the head-to-head."""
    from benchmarks.studies import all_studies

    studies = [st for st in all_studies() if names is None or st.name in names]
    cells: dict[str, list[Task]] = {}
    extra: dict[str, Task] = {}
    head_keys = {t.cell_key for t in ctx.head}
    for st in studies:
        ts = [ctx.canonical(t) for t in st.tasks(ctx)]
        cells[st.name] = ts
        for t in ts:
            if t.cell_key not in head_keys:
                extra.setdefault(t.cell_key, t)
    return studies, cells, list(extra.values())


def _study_key(st: Any, ctx: StudyContext, tasks: list[Task]) -> dict[str, Any]:
    return {"study": st.name, "level": ctx.level, "seed": ctx.seed,
            "settings": st.settings(ctx), "cells": sorted(t.cell_key for t in tasks),
            "versions": key_versions(), "eval_seed": int(ctx.args.eval_seed),
            "n_eval": int(ctx.args.n_eval), "horizon": float(ctx.args.horizon)}


def _finished(sdir: Path, key: str, files: list[str]) -> bool:
    try:
        cfg = json.loads((sdir / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return cfg.get("key") == key and all((sdir / f).exists() for f in files)


def run_suite(args: argparse.Namespace, out: Path, backend: Backend) -> dict[str, Path]:
    """Run (or resume) the suite of ``args`` into ``out`` (the bench's lock is held).

    Returns
    -------
    dict
        ``{env_tag or "studies/<name>": folder}`` of everything written.
    """
    head = make_tasks(args, out)
    ctx = StudyContext(args, out, head)
    chosen = getattr(args, "study", None)
    studies, cells, extra = _plan(ctx, chosen)
    # with --study only the head-to-head cells those studies read are run
    run_only = None if chosen is None else {t.cell_key for ts in cells.values() for t in ts}
    dirs = run_cells(args, out, backend, extra_tasks=extra, run_only=run_only)
    vers = versions()
    index = Path(out) / "studies" / "index.json"
    summary: dict[str, Any] = {}
    if chosen is not None:  # the other studies' entries stay as an earlier run left them
        summary = {k: v for k, v in (store.read_record(index) or {}).get("studies", {}).items()
                   if k not in chosen}
    for st in studies:
        sdir = study_dir(out, st.name)
        key_payload = _study_key(st, ctx, cells[st.name])
        key = _digest(key_payload)
        if not args.rerun and _finished(sdir, key, st.files):
            print(f"study {st.name}: finished with the same settings, skipped", file=sys.stderr)
            summary[st.name] = "skipped (finished)"
            dirs[f"studies/{st.name}"] = sdir
            continue
        print(f"study {st.name}: running", file=sys.stderr)
        t0 = time.perf_counter()
        sdir.mkdir(parents=True, exist_ok=True)
        try:
            recs = [(t, store.read_record(t.cell_json)) for t in cells[st.name]]
            info = st.run(ctx, sdir, recs) or {}
        except Exception as exc:  # noqa: BLE001 - one study must not lose the others
            tb = traceback.format_exc(limit=6)
            print(f"study {st.name}: ERROR {type(exc).__name__}: {exc}\n{tb}", file=sys.stderr)
            store.write_json(sdir / "error.json", {"type": type(exc).__name__,
                                                  "message": str(exc), "traceback": tb})
            summary[st.name] = f"error: {type(exc).__name__}: {exc}"
            continue
        (sdir / "error.json").unlink(missing_ok=True)
        seconds = time.perf_counter() - t0
        argv = store.portable_argv(getattr(args, "argv", []) or [], out)
        store.write_json(sdir / "config.json", {
            "study": st.name, "key": key, "argv": argv,
            "command": " ".join(["ni4c-bench", *argv]), "versions": vers, "resolved": key_payload,
            "cell_files": [str(t.cell_json.relative_to(out)) for t in cells[st.name]],
            "study_seconds": seconds, **({"info": to_jsonable(info)} if info else {}),
        }, sort_keys=False)
        summary[st.name] = f"done in {seconds:.1f} s"
        dirs[f"studies/{st.name}"] = sdir
    store.write_json(index, {"studies": summary, "versions": vers}, sort_keys=False)
    for name, state in summary.items():
        if chosen is not None and name not in chosen:
            continue
        print(f"study {name}: {state}", file=sys.stderr)
    return dirs
