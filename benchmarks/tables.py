"""The tables of `ni4c-bench`: per-cell rows, per-method mean ± std, Markdown / CSV / JSON.

Built from cell records only (`benchmarks.store.table_records` picks the records of the run's
own key). ``samples used`` is the method's ``samples_used`` (data it learns from); ``plant
samples`` is its ``plant_samples`` (every true-plant sample: data plus selection / tuning
simulation), or ``samples_used`` for a method that does not report it.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.cells import SCHEMA
from ni4c_learn.io import atomic_write_json, atomic_write_text

__all__ = ["write_env_report", "format_table", "summarise", "row", "CSV_FIELDS",
           "SUMMARY_FIELDS"]


CSV_FIELDS = [
    "env", "env_kwargs", "method", "seed", "status", "roa_fraction", "roa_ci_lo", "roa_ci_hi",
    "roa_inside_train", "inside_ci_lo", "inside_ci_hi", "roa_outside_train", "outside_ci_lo",
    "outside_ci_hi", "n_eval", "n_inside_train", "n_outside_train", "samples_used",
    "plant_samples", "fit_seconds", "eval_seconds", "error",
]
SUMMARY_FIELDS = ["env", "env_kwargs", "method", "seeds", "seeds_ok", "metric", "mean", "std"]
_METRICS = (
    ("roa_fraction", "ROA"),
    ("roa_inside_train", "inside train"),
    ("roa_outside_train", "outside train"),
    ("samples_used", "samples used"),
    ("plant_samples", "plant samples"),
    ("fit_seconds", "fit time [s]"),
)


def _plant_samples(rec: dict[str, Any]) -> Any:
    ps = rec.get("plant_samples")
    return rec.get("samples_used") if ps is None else ps


def row(env_id: str, kwargs: dict, rec: dict[str, Any]) -> dict[str, Any]:
    roa = rec.get("roa") or {}
    ci = roa.get("ci95") or [None, None]
    ci_in = roa.get("ci95_inside_train") or [None, None]
    ci_out = roa.get("ci95_outside_train") or [None, None]
    err = rec.get("error") or {}
    row = {
        "env": env_id, "env_kwargs": json.dumps(kwargs, sort_keys=True),
        "method": rec.get("method"), "seed": rec.get("seed"), "status": rec.get("status"),
        "roa_fraction": roa.get("fraction"), "roa_ci_lo": ci[0], "roa_ci_hi": ci[1],
        "roa_inside_train": roa.get("fraction_inside_train"),
        "inside_ci_lo": ci_in[0], "inside_ci_hi": ci_in[1],
        "roa_outside_train": roa.get("fraction_outside_train"),
        "outside_ci_lo": ci_out[0], "outside_ci_hi": ci_out[1],
        "n_eval": roa.get("n"), "n_inside_train": roa.get("n_inside_train"),
        "n_outside_train": roa.get("n_outside_train"),
        "samples_used": rec.get("samples_used"), "plant_samples": _plant_samples(rec),
        "fit_seconds": rec.get("fit_seconds"),
        "eval_seconds": rec.get("eval_seconds"),
        "error": f"{err.get('type')}: {err.get('message')}" if rec.get("status") != "ok" else "",
    }
    if rec.get("status") == "ok" and rec.get("load_error"):
        le = rec["load_error"]
        row["error"] = (f"saved model did not reload ({le.get('type')}: {le.get('message')}); "
                        "the in-memory policy was evaluated")
    return row


def summarise(rows: list[dict[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    """Mean and (sample, ddof=1; 0 for one seed) std over the finished seeds of each method."""
    out: dict[str, Any] = {}
    for m in methods:
        mine = [r for r in rows if r["method"] == m]
        ok = [r for r in mine if r["status"] == "ok"]
        entry: dict[str, Any] = {"seeds": [r["seed"] for r in mine],
                                 "seeds_ok": [r["seed"] for r in ok]}
        for key, _ in _METRICS:
            vals = np.array([r[key] for r in ok if r[key] is not None], dtype=np.float64)
            if vals.size:
                std = float(vals.std(ddof=1)) if vals.size > 1 else 0.0
                entry[key] = {"mean": float(vals.mean()), "std": std, "n": int(vals.size)}
            else:
                entry[key] = {"mean": None, "std": None, "n": 0}
        out[m] = entry
    return out


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{v:.{digits}f}"


def _fmt_ci(v: Any, lo: Any, hi: Any) -> str:
    if v is None:
        return "–"
    return f"{_fmt(v)} [{_fmt(lo)}, {_fmt(hi)}]"


def _fmt_ms(stat: dict[str, Any], digits: int = 3) -> str:
    if stat["mean"] is None:
        return "–"
    if digits == 0:
        return f"{stat['mean']:.0f} ± {stat['std']:.0f}"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def format_table(spec: dict[str, Any], rows: list[dict[str, Any]], summary: dict[str, Any],
                 cfg: dict[str, Any], notes: Sequence[str] = ()) -> str:
    """The Markdown table of one env: per-method mean ± std, then every cell with its CI."""
    kw = ", ".join(f"{k}={v!r}" for k, v in sorted(spec["kwargs"].items()))
    title = f"{spec['id']}" + (f" ({kw})" if kw else "")
    n_eval = cfg["n_eval"]
    lines = [
        f"## {title}",
        "",
        f"ROA fraction of {n_eval} starts uniform in the ROA box (eval seed {cfg['eval_seed']}, "
        f"horizon {cfg['horizon']:g} s, the same starts for every cell); budget "
        f"`{cfg['budget_level']}`; 95% Wilson intervals. Mean ± std over seeds:",
        "",
        "| method | seeds ok | ROA | inside train | outside train | samples used | plant samples "
        "| fit time [s] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m, s in summary.items():
        lines.append(
            f"| {m} | {len(s['seeds_ok'])}/{len(s['seeds'])} | {_fmt_ms(s['roa_fraction'])} | "
            f"{_fmt_ms(s['roa_inside_train'])} | {_fmt_ms(s['roa_outside_train'])} | "
            f"{_fmt_ms(s['samples_used'], 0)} | {_fmt_ms(s['plant_samples'], 0)} | "
            f"{_fmt_ms(s['fit_seconds'], 1)} |"
        )
    lines += [
        "",
        "| method | seed | status | ROA [95% CI] | inside train [95% CI] | outside train [95% CI] "
        "| samples used | plant samples | fit [s] | eval [s] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        status = "ok" if r["status"] == "ok" else f"**{r['status']}**: {r['error']}"
        if r["status"] == "ok" and r["error"]:
            status = f"ok ({r['error']})"
        status = status.replace("|", "\\|").replace("\n", " ")
        if len(status) > 160:
            status = status[:157] + "..."
        lines.append(
            f"| {r['method']} | {r['seed']} | {status} | "
            f"{_fmt_ci(r['roa_fraction'], r['roa_ci_lo'], r['roa_ci_hi'])} | "
            f"{_fmt_ci(r['roa_inside_train'], r['inside_ci_lo'], r['inside_ci_hi'])} | "
            f"{_fmt_ci(r['roa_outside_train'], r['outside_ci_lo'], r['outside_ci_hi'])} | "
            f"{_fmt(r['samples_used'])} | {_fmt(r['plant_samples'])} | "
            f"{_fmt(r['fit_seconds'], 1)} | "
            f"{_fmt(r['eval_seconds'], 1)} |"
        )
    if notes:
        lines += [""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def _csv_text(fields: Sequence[str], rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fields), lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    return buf.getvalue()


def write_env_report(env_dir: Path, spec: dict[str, Any], recs: list[dict[str, Any]],
                     cfg: dict[str, Any]) -> str:
    """Write ``table.md``, ``table.csv``, ``summary.csv`` and ``results.json`` of one env from
    its cell records (`benchmarks.store.table_records`); return the Markdown table."""
    rows = [row(spec["id"], spec["kwargs"], r) for r in recs]
    swept = list(cfg.get("sweep") or {})  # --sweep fields: one table.csv column each
    for r, rec in zip(rows, recs, strict=True):
        r.update({k: (rec.get("options") or {}).get(k) for k in swept})
    methods = list(dict.fromkeys(str(r.get("method")) for r in recs))
    summary = summarise(rows, methods)
    notes = []
    for m in methods:
        steps = [(r.get("extras") or {}).get("tuning_steps") for r in recs
                 if r.get("method") == m and r.get("status") == "ok"]
        steps = [int(v) for v in steps if v is not None]
        if steps:
            notes.append(f"{m}: of its `plant samples`, its tuning simulated "
                         f"{int(np.mean(steps))} closed-loop plant steps per seed (mean).")
    table = format_table(spec, rows, summary, cfg, notes)
    atomic_write_text(env_dir / "table.md", table)
    atomic_write_text(env_dir / "table.csv",
                      _csv_text(CSV_FIELDS[:3] + swept + CSV_FIELDS[3:], rows))
    srows = []
    for m, s in summary.items():
        for key, _ in _METRICS:
            srows.append({"env": spec["id"],
                          "env_kwargs": json.dumps(spec["kwargs"], sort_keys=True),
                          "method": m, "seeds": " ".join(map(str, s["seeds"])),
                          "seeds_ok": " ".join(map(str, s["seeds_ok"])), "metric": key,
                          "mean": s[key]["mean"], "std": s[key]["std"]})
    atomic_write_text(env_dir / "summary.csv", _csv_text(SUMMARY_FIELDS, srows))
    results = {
        "schema": SCHEMA,
        "env": {"id": spec["id"], "kwargs": spec["kwargs"], "tag": spec["tag"]},
        "config": {k: v for k, v in cfg.items() if k != "versions"},
        "versions": cfg.get("versions"),
        "summary": summary,
        "cells": recs,
    }
    atomic_write_json(env_dir / "results.json", results, sort_keys=False)
    return table
