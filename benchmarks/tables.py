"""The tables of `ni4c-bench`: per-cell rows, per-method mean ± std, Markdown / CSV / JSON.

Built from cell records only (`benchmarks.store.table_records` picks the records of the run's
own key). ``samples used`` is the method's ``samples_used`` (data it learns from); ``plant
samples`` is its ``plant_samples`` (every true-plant sample: data plus selection / tuning
simulation), or ``samples_used`` for a method that does not report it.

Beside the paper's ROA (V̄ <= 1e-3): ``roa_loose`` (V̄ <= the run's ``v_loose``, 5e-2 by
default, the same trajectories re-judged), ``roa_pole_only`` (the plant's ``"pole_only"`` rule
variant, cart-pole only; "—" elsewhere) and ``certified`` (the Monte-Carlo volume fraction of the
ROA box inside the certified set ``{V <= c}``, with ``certified_sound``: the classifier found no
shared start inside it that fails in simulation). Records written before these columns existed,
and cells whose certificate failed (``certified_error``), show "—".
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
from benchmarks.store import write_record, write_text

__all__ = ["write_env_report", "format_table", "summarise", "row", "code_notes", "CSV_FIELDS",
           "SUMMARY_FIELDS"]


CSV_FIELDS = [
    "env", "env_kwargs", "method", "seed", "status", "roa_fraction", "roa_ci_lo", "roa_ci_hi",
    "roa_inside_train", "inside_ci_lo", "inside_ci_hi", "roa_outside_train", "outside_ci_lo",
    "outside_ci_hi", "n_eval", "n_inside_train", "n_outside_train", "samples_used",
    "plant_samples", "fit_seconds", "eval_seconds", "roa_loose", "roa_loose_ci_lo",
    "roa_loose_ci_hi", "roa_pole_only", "pole_only_ci_lo", "pole_only_ci_hi", "certified",
    "certified_ci_lo", "certified_ci_hi", "certified_sound", "certified_contained_failed",
    "certified_c", "certified_plant_queries", "certified_confidence", "certified_seconds",
    "certified_error", "error", "code",
]
MISSING = "—"
SUMMARY_FIELDS = ["env", "env_kwargs", "method", "seeds", "seeds_ok", "metric", "mean", "std"]
_METRICS = (
    ("roa_fraction", "ROA"),
    ("roa_inside_train", "inside train"),
    ("roa_outside_train", "outside train"),
    ("roa_loose", "ROA (loose V̄)"),
    ("roa_pole_only", "pole-only ROA"),
    ("certified", "certified"),
    ("samples_used", "samples used"),
    ("plant_samples", "plant samples"),
    ("fit_seconds", "fit time [s]"),
)

# Fields of a cell record kept in its own ``cells/<stem>.json`` only, not repeated in
# ``results.json``: its per-epoch curves, its fitted extras and its full key.
CELL_ONLY = ("learning_curves", "extras", "key")

def _plant_samples(rec: dict[str, Any]) -> Any:
    ps = rec.get("plant_samples")
    return rec.get("samples_used") if ps is None else ps


def _rule_columns(rec: dict[str, Any]) -> dict[str, Any]:
    """The loose-threshold and pole-only columns of a record (None where it has none)."""
    loose = rec.get("roa_loose") or {}
    pole = (rec.get("roa_exempt") or {}).get("pole_only") or {}
    lci, pci = loose.get("ci95") or [None, None], pole.get("ci95") or [None, None]
    return {"roa_loose": loose.get("fraction"), "roa_loose_ci_lo": lci[0],
            "roa_loose_ci_hi": lci[1], "roa_pole_only": pole.get("fraction"),
            "pole_only_ci_lo": pci[0], "pole_only_ci_hi": pci[1],
            "v_loose": loose.get("v_threshold")}


def _certified_columns(rec: dict[str, Any]) -> dict[str, Any]:
    """The certificate's columns of a record (None where it has none or it failed)."""
    cert = rec.get("certified") or {}
    err = cert.get("error") or {}
    ok = bool(cert) and not err
    cls = cert.get("classifier") or {}
    ci = cert.get("fraction_ci95") or [None, None]
    return {
        "certified": cert.get("fraction") if ok else None,
        "certified_ci_lo": ci[0] if ok else None, "certified_ci_hi": ci[1] if ok else None,
        "certified_sound": (cls.get("contained_failed") == 0) if ok and cls else None,
        "certified_contained_failed": cls.get("contained_failed") if ok else None,
        "certified_c": cert.get("c") if ok else None,
        "certified_plant_queries": cert.get("plant_queries") if ok else None,
        "certified_confidence": cert.get("confidence") if ok else None,
        "certified_seconds": rec.get("certify_seconds") if cert else None,
        "certified_error": f"{err.get('type')}: {err.get('message')}" if err else "",
    }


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
        "code": rec.get("code"),
        **_rule_columns(rec),
        **_certified_columns(rec),
    }
    if rec.get("status") == "ok" and rec.get("load_error"):
        le = rec["load_error"]
        row["error"] = (f"saved model did not reload ({le.get('type')}: {le.get('message')}); "
                        "the in-memory policy was evaluated")
    return row


def code_notes(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Which code made which cells (`benchmarks.cells.code_fingerprint`: the ni4c version and a
    hash of the ni4c_envs, ni4c_learn and baselines sources), one note per code."""
    by_code: dict[str, list[str]] = {}
    for r in rows:
        if r.get("status") in ("ok", "error"):
            code = r.get("code") or "unknown"
            by_code.setdefault(str(code), []).append(f"{r['method']} seed {r['seed']}")
    if len(by_code) == 1:
        return [f"code: every cell was made by `{next(iter(by_code))}` (ni4c version + hash of "
                "the ni4c_envs, ni4c_learn and baselines sources)."]
    return [f"code `{c}` made: {', '.join(cells)}." for c, cells in by_code.items()]


def summarise(rows: list[dict[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    """Mean and (sample, ddof=1; 0 for one seed) std over the finished seeds of each method."""
    out: dict[str, Any] = {}
    for m in methods:
        mine = [r for r in rows if r["method"] == m]
        ok = [r for r in mine if r["status"] == "ok"]
        entry: dict[str, Any] = {"seeds": [r["seed"] for r in mine],
                                 "seeds_ok": [r["seed"] for r in ok]}
        for key, _ in _METRICS:
            vals = np.array([r[key] for r in ok if r.get(key) is not None], dtype=np.float64)
            if vals.size:
                std = float(vals.std(ddof=1)) if vals.size > 1 else 0.0
                entry[key] = {"mean": float(vals.mean()), "std": std, "n": int(vals.size)}
            else:
                entry[key] = {"mean": None, "std": None, "n": 0}
        sound = [r.get("certified_sound") for r in ok if r.get("certified_sound") is not None]
        entry["certified"]["sound"] = int(sum(bool(v) for v in sound))
        entry["certified"]["sound_of"] = len(sound)
        out[m] = entry
    return out


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return MISSING
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{v:.{digits}f}"


def _fmt_ci(v: Any, lo: Any, hi: Any) -> str:
    if v is None:
        return MISSING
    return f"{_fmt(v)} [{_fmt(lo)}, {_fmt(hi)}]"


def _fmt_ms(stat: dict[str, Any], digits: int = 3) -> str:
    if stat["mean"] is None:
        return MISSING
    if digits == 0:
        return f"{stat['mean']:.0f} ± {stat['std']:.0f}"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _fmt_cert_ms(stat: dict[str, Any]) -> str:
    """``mean ± std (sound k/n)`` of the certified column."""
    if stat["mean"] is None:
        return MISSING
    return f"{_fmt_ms(stat)} (sound {stat.get('sound', 0)}/{stat.get('sound_of', 0)})"


def _fmt_cert(r: dict[str, Any]) -> str:
    """One cell's certified fraction: ``0.012 (sound)``, ``0.012 (**3 failed inside**)``, or
    "—" (no certificate in the record, or it failed)."""
    if r.get("certified") is None:
        return MISSING
    if r.get("certified_sound") is None:
        return _fmt(r["certified"])
    failed = r["certified_contained_failed"]
    tag = "sound" if r["certified_sound"] else f"**{failed} failed inside**"
    return f"{_fmt(r['certified'])} ({tag})"


def format_table(spec: dict[str, Any], rows: list[dict[str, Any]], summary: dict[str, Any],
                 cfg: dict[str, Any], notes: Sequence[str] = ()) -> str:
    """The Markdown table of one env: per-method mean ± std, then every cell with its CI."""
    kw = ", ".join(f"{k}={v!r}" for k, v in sorted(spec["kwargs"].items()))
    title = f"{spec['id']}" + (f" ({kw})" if kw else "")
    n_eval = cfg["n_eval"]
    v_loose = next((r.get("v_loose") for r in rows if r.get("v_loose") is not None), "the loose "
                   "threshold")
    lines = [
        f"## {title}",
        "",
        f"ROA fraction of {n_eval} starts uniform in the ROA box (eval seed {cfg['eval_seed']}, "
        f"horizon {cfg['horizon']:g} s, the same starts for every cell); budget "
        f"`{cfg['budget_level']}`; 95% Wilson intervals. ROA: V̄ <= 1e-3 (the paper's rule); "
        f"loose: V̄ <= {f'{v_loose:g}' if isinstance(v_loose, float) else v_loose} on the same "
        "trajectories; pole-only: cart position and velocity exempt from the convergence test "
        "(cart-pole only); certified: volume fraction of the ROA box in the certified set "
        "{V <= c} (sampled mode, confidence per cell in results.json), 'sound' when no shared "
        "start inside it fails in simulation. Mean ± std over seeds:",
        "",
        "| method | seeds ok | ROA | ROA (loose) | pole-only ROA | certified | inside train "
        "| outside train | samples used | plant samples | fit time [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m, s in summary.items():
        lines.append(
            f"| {m} | {len(s['seeds_ok'])}/{len(s['seeds'])} | {_fmt_ms(s['roa_fraction'])} | "
            f"{_fmt_ms(s['roa_loose'])} | {_fmt_ms(s['roa_pole_only'])} | "
            f"{_fmt_cert_ms(s['certified'])} | "
            f"{_fmt_ms(s['roa_inside_train'])} | {_fmt_ms(s['roa_outside_train'])} | "
            f"{_fmt_ms(s['samples_used'], 0)} | {_fmt_ms(s['plant_samples'], 0)} | "
            f"{_fmt_ms(s['fit_seconds'], 1)} |"
        )
    lines += [
        "",
        "| method | seed | status | ROA [95% CI] | ROA (loose) [95% CI] | pole-only ROA [95% CI] "
        "| certified | inside train [95% CI] | outside train [95% CI] "
        "| samples used | plant samples | fit [s] | eval [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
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
            f"{_fmt_ci(r.get('roa_loose'), r.get('roa_loose_ci_lo'), r.get('roa_loose_ci_hi'))} | "
            f"{_fmt_ci(r.get('roa_pole_only'), r.get('pole_only_ci_lo'), r.get('pole_only_ci_hi'))}"
            f" | {_fmt_cert(r)} | "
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
    # --sweep fields: one table.csv column each, named "option_<field>" where the field's own
    # name is a result column (so a swept option never overwrites a measured value)
    taken = set(CSV_FIELDS).union(*(r.keys() for r in rows))
    swept = {k: f"option_{k}" if k in taken else k for k in cfg.get("sweep") or {}}
    for r, rec in zip(rows, recs, strict=True):
        r.update({col: (rec.get("options") or {}).get(k) for k, col in swept.items()})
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
    for r in rows:
        if r.get("certified_error"):
            notes.append(f"{r['method']} seed {r['seed']}: the certificate failed "
                         f"({r['certified_error'][:200]}); its cell is kept, certified is "
                         f"{MISSING}.")
    notes += code_notes(rows)
    table = format_table(spec, rows, summary, cfg, notes)
    write_text(env_dir / "table.md", table)
    write_text(env_dir / "table.csv",
                      _csv_text(CSV_FIELDS[:3] + list(swept.values()) + CSV_FIELDS[3:], rows))
    srows = []
    for m, s in summary.items():
        for key, _ in _METRICS:
            srows.append({"env": spec["id"],
                          "env_kwargs": json.dumps(spec["kwargs"], sort_keys=True),
                          "method": m, "seeds": " ".join(map(str, s["seeds"])),
                          "seeds_ok": " ".join(map(str, s["seeds_ok"])), "metric": key,
                          "mean": s[key]["mean"], "std": s[key]["std"]})
    write_text(env_dir / "summary.csv", _csv_text(SUMMARY_FIELDS, srows))
    results = {
        "schema": SCHEMA,
        "env": {"id": spec["id"], "kwargs": spec["kwargs"], "tag": spec["tag"]},
        "config": {k: v for k, v in cfg.items() if k != "versions"},
        "versions": cfg.get("versions"),
        "summary": summary,
        "cells": [{k: v for k, v in r.items() if k not in CELL_ONLY} for r in recs],
    }
    write_record(env_dir / "results.json", results)
    return table
