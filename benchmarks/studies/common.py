"""Shared pieces of the suite's studies: study cells, record rows, tables and figure files."""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import pickle
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.cells import Task
from ni4c_learn.io import atomic_write_bytes, atomic_write_json, atomic_write_text, to_jsonable

__all__ = ["Study", "variant", "rec_row", "write_table", "save_figure", "fmt", "ROA_COLUMNS",
           "load_arrays", "load_policy", "plant_label", "spec_of"]

TABLE_FILES = ["table.md", "table.csv", "table.json"]


class Study:
    """One study of the suite: ``tasks(ctx)`` (bench cells it needs), ``settings(ctx)`` (its
    resolved settings, in its key), ``run(ctx, folder, records)`` (writes table and figure;
    ``records`` is ``[(task, record or None), ...]`` in the order of ``tasks``)."""

    name = ""
    figure = "figure.png"

    @property
    def files(self) -> list[str]:
        return [*TABLE_FILES, self.figure]

    def settings(self, ctx: Any) -> dict[str, Any]:
        from benchmarks.suite_def import study_settings

        return study_settings(self.name, ctx.level)

    def tasks(self, ctx: Any) -> list[Task]:
        return []

    def run(self, ctx: Any, folder: Path, records: list[tuple[Task, dict | None]]) -> dict:
        raise NotImplementedError


def spec_of(ctx: Any, env_id: str, kwargs: dict[str, Any]) -> dict[str, Any] | None:
    """The resolved ``--env`` spec (with its ``system``) of a head-to-head plant."""
    for spec in ctx.args.envs:
        if spec["id"] == env_id and dict(spec["kwargs"]) == dict(kwargs):
            return spec
    return None


def plant_label(env_id: str, kwargs: dict[str, Any]) -> str:
    """``NLinkPendulum-v0 (n=2)``."""
    if not kwargs:
        return env_id
    return f"{env_id} (" + ", ".join(f"{k}={v}" for k, v in sorted(kwargs.items())) + ")"


def variant(base: Task, folder: Path, label: str, options: dict | None = None,
            budget: dict | None = None) -> Task:
    """A study cell: ``base`` (a head-to-head task) with other options / budget, labelled
    ``label`` and written under ``folder``; ``base`` itself when nothing changes."""
    opts = {**dict(base.options), **(options or {})}
    bud = {**dict(base.budget), **(budget or {})}
    if opts == dict(base.options) and bud == dict(base.budget):
        return base
    fpickle = base.factory_pickle
    if fpickle is None:  # a built-in: its label is no registry name, so ship the class
        from ni4c_learn.judge.methods import get_method

        fpickle = pickle.dumps(get_method(base.method))
    return dataclasses.replace(base, method=label, options=opts, budget=bud,
                               out_dir=str(folder), factory_pickle=fpickle)


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def rec_row(rec: dict[str, Any] | None) -> dict[str, Any]:
    """The numbers of a cell record a study table shows (``status`` ``missing`` without one)."""
    if rec is None:
        return {"status": "missing"}
    if rec.get("status") != "ok":
        err = rec.get("error") or {}
        return {"status": f"error: {err.get('type')}: {err.get('message')}"}
    roa = rec.get("roa") or {}
    ci = roa.get("ci95") or [None, None]
    return {
        "status": "ok",
        "roa": _num(roa.get("fraction")), "roa_ci_lo": _num(ci[0]), "roa_ci_hi": _num(ci[1]),
        "roa_inside_train": _num(roa.get("fraction_inside_train")),
        "roa_outside_train": _num(roa.get("fraction_outside_train")),
        "n_eval": roa.get("n"),
        "samples_used": rec.get("samples_used"), "plant_samples": rec.get("plant_samples"),
        "fit_seconds": _num(rec.get("fit_seconds")),
    }


def fmt(v: Any, digits: int = 3) -> str:
    """A table cell: numbers rounded, ints with separators, None as a dash."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, (int, np.integer)):
        return f"{int(v)}"
    if isinstance(v, float):
        return "–" if not math.isfinite(v) else f"{v:.{digits}f}"
    return str(v)


ROA_COLUMNS = [("roa", "ROA"), ("roa_ci", "95% CI"), ("roa_inside_train", "inside train"),
               ("roa_outside_train", "outside train"), ("plant_samples", "plant samples")]


def _cell(row: dict[str, Any], key: str) -> str:
    if key == "roa_ci":
        lo, hi = row.get("roa_ci_lo"), row.get("roa_ci_hi")
        return "–" if lo is None or hi is None else f"[{lo:.3f}, {hi:.3f}]"
    return fmt(row.get(key))


def write_table(folder: Path, title: str, columns: Sequence[tuple[str, str]],
                rows: list[dict[str, Any]], notes: Sequence[str] = (),
                meta: dict[str, Any] | None = None) -> None:
    """``table.md`` (title, a Markdown table of ``columns`` = ``[(key, header)]``, notes),
    ``table.csv`` (every key of every row) and ``table.json`` (rows, columns, meta); atomic."""
    head = "| " + " | ".join(h for _, h in columns) + " |"
    sep = "|" + "---|" * len(columns)
    body = ["| " + " | ".join(_cell(r, k) for k, _ in columns) + " |" for r in rows]
    md = [f"## {title}", "", head, sep, *body]
    if not rows:
        md.append("| " + " | ".join(["(no rows)"] + [""] * (len(columns) - 1)) + " |")
    if notes:
        md += [""] + [f"- {n}" for n in notes]
    atomic_write_text(folder / "table.md", "\n".join(md) + "\n")
    fields: list[str] = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    atomic_write_text(folder / "table.csv", buf.getvalue())
    atomic_write_json(folder / "table.json", {"title": title, "columns": [list(c) for c in columns],
                                              "rows": to_jsonable(rows), "notes": list(notes),
                                              "meta": to_jsonable(meta or {})}, sort_keys=False)


def save_figure(fig: Any, path: Path) -> Path:
    """Render a `matplotlib.figure.Figure` to PNG atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_arrays(task: Task) -> dict[str, np.ndarray]:
    """A finished cell's arrays (empty when its ``.npz`` is missing)."""
    try:
        with np.load(task.cell_npz, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError):
        return {}


def load_policy(task: Task, env: Any) -> Any:
    """The saved model of a finished cell, reloaded through its method's ``load``."""
    if task.factory_pickle is not None:
        factory = pickle.loads(task.factory_pickle)  # noqa: S301 - pickled by this run
    else:
        from ni4c_learn.judge.methods import get_method

        factory = get_method(task.method)
    return factory.load(str(task.model_dir / "model"), env)
