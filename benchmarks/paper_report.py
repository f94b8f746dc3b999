"""Write the generated results of the README and of ``docs/results.md`` from committed tables.

Usage::

    python -m benchmarks.paper_report [--results benchmarks/results/paper \\
        --results benchmarks/results/paper_budget] [--readme README.md] \\
        [--results-doc docs/results.md] [--root .] [--print]

A committed file that is not JSON, or does not hold what the report reads (wrong types), is an
error naming the file (exit status 2), never a traceback. Every number written comes from a
JSON table a bench or suite run committed: per plant, the
first ``--results`` folder holding ``<plant>/results.json`` (the head-to-head) and, for the
studies, ``<folder>/studies/<name>/table.json``; the record's time sums the cells' own JSON
records. What no folder holds is reported as *not run*, never filled in. Three sections, each
between its markers: the headline table (``<!-- paper-headline -->``, in the README), the full
head-to-head table with its figures (``<!-- paper-results -->``) and the paper's claims
(``<!-- paper-reproduce -->``), both in ``docs/results.md``. Each file gets the sections whose
markers it holds (atomic write); ``--print`` prints them instead. Paths in the text are
relative to ``--root`` (default: the README's folder), links relative to the file they are in,
so the output does not depend on where the files are written.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from benchmarks.cells import env_tag
from benchmarks.suite_def import PAPER_METHODS, PAPER_PLANTS
from ni4c_learn.io import atomic_write_text

__all__ = ["headline_section", "results_section", "reproduce_section", "update_file", "main",
           "MARKERS"]

DEFAULT_RESULTS = ("benchmarks/results/paper", "benchmarks/results/paper_budget")
MARKERS = {"headline": ("<!-- paper-headline -->", "<!-- /paper-headline -->"),
           "results": ("<!-- paper-results -->", "<!-- /paper-results -->"),
           "reproduce": ("<!-- paper-reproduce -->", "<!-- /paper-reproduce -->")}
COMPARABLE = 0.02  # "comparable" ROA: within 2 percentage points
BEYOND = 0.5  # "the ROA extends beyond the training region": most starts outside it converge
CART_POLE = ("CartPole-NI4C-v0", {})
HEADLINE = (("ni4c", "NI4C (`ni4c`)"), ("ni4c-paper", "paper's method (`ni4c-paper`)"),
            ("lqr", "LQR"), ("ppo", "PPO"))


def _rel(path: Path, base: Path) -> str:
    """``path`` relative to ``base`` (``..`` where needed), with forward slashes."""
    return Path(os.path.relpath(path, base)).as_posix()


def _f(v: Any, d: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.{d}f}" if isinstance(v, float) else str(v)


def _label(env_id: str, kw: dict[str, Any]) -> str:
    return env_id + (" (" + ", ".join(f"{k}={v}" for k, v in sorted(kw.items())) + ")"
                     if kw else "")


class ReportError(ValueError):
    """A committed file does not hold what the report reads (its message names the file)."""


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _results_problem(res: dict[str, Any]) -> str | None:
    """What a plant's ``results.json`` lacks of what the report reads, or None."""
    from benchmarks.store import record_problem

    summary, cells, cfg = res.get("summary"), res.get("cells"), res.get("config")
    if summary is not None and not isinstance(summary, dict):
        return f"summary is {type(summary).__name__}, expected an object"
    for m, entry in (summary or {}).items():
        if not isinstance(entry, dict):
            return f"summary.{m} is {entry!r}, expected an object"
        for key, stat in entry.items():
            if key in ("seeds", "seeds_ok"):
                if stat is not None and not isinstance(stat, list):
                    return f"summary.{m}.{key} is {stat!r}, expected a list"
            elif stat is not None and not isinstance(stat, dict):
                return f"summary.{m}.{key} is {stat!r}, expected an object"
            elif stat and not all(stat.get(k) is None or _is_number(stat[k])
                                  for k in ("mean", "std")):
                return f"summary.{m}.{key} is {stat!r}, expected numbers for mean and std"
    if cells is not None and not isinstance(cells, list):
        return f"cells is {type(cells).__name__}, expected a list"
    for i, c in enumerate(cells or []):
        problem = record_problem(c)
        if problem:
            return f"cells[{i}]: {problem}"
        roa = c.get("roa") or {}
        if c["status"] == "ok" and roa and not (
                isinstance(roa.get("ci95"), list) and all(_is_number(v) for v in roa["ci95"])):
            return f"cells[{i}].roa.ci95 is {roa.get('ci95')!r}, expected two numbers"
    if cfg is not None and not isinstance(cfg, dict):
        return f"config is {type(cfg).__name__}, expected an object"
    if isinstance(cfg, dict) and cfg.get("seeds") is not None and not isinstance(cfg["seeds"],
                                                                                 list):
        return f"config.seeds is {cfg['seeds']!r}, expected a list"
    return None


def _table_problem(tab: dict[str, Any]) -> str | None:
    rows = tab.get("rows")
    if rows is not None and not (isinstance(rows, list) and all(isinstance(r, dict)
                                                                for r in rows)):
        return "rows is not a list of objects"
    return None


def _cell_problem(rec: dict[str, Any]) -> str | None:
    for key in ("cell_seconds", "study_seconds"):
        if rec.get(key) is not None and not _is_number(rec[key]):
            return f"{key} is {rec[key]!r}, expected a number"
    return None


_CHECKS = {"results": _results_problem, "table": _table_problem, "cell": _cell_problem}


def _load(path: Path, kind: str = "cell") -> dict[str, Any] | None:
    """The JSON object in ``path`` (None when there is no such file). `ReportError`, naming the
    file, when it is not JSON, not an object, or lacks what the report reads from a file of its
    ``kind`` (``"results"``, ``"table"`` or ``"cell"``)."""
    try:
        text = path.read_text()
    except OSError:
        return None
    try:
        obj = json.loads(text)
    except ValueError as exc:
        raise ReportError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(obj).__name__}")
    problem = _CHECKS[kind](obj)
    if problem:
        raise ReportError(f"{path}: {problem}")
    return obj


@contextlib.contextmanager
def _reading(folders: Sequence[Path], study: str) -> Iterator[None]:
    """Turn a study row the report cannot read into a `ReportError` naming its table."""
    try:
        yield
    except ReportError:
        raise
    except (TypeError, KeyError, AttributeError, ValueError, IndexError) as exc:
        where, _ = _study(folders, study)
        raise ReportError(f"{where / 'table.json' if where else study}: a row lacks what the "
                          f"report reads ({type(exc).__name__}: {exc})") from None


def _plant_results(folders: Sequence[Path], tag: str) -> tuple[Path | None, dict | None]:
    for f in folders:
        res = _load(f / tag / "results.json", "results")
        if res is not None:
            return f / tag, res
    return None, None


def _study(folders: Sequence[Path], name: str) -> tuple[Path | None, dict | None]:
    for f in folders:
        tab = _load(f / "studies" / name / "table.json", "table")
        if tab is not None:
            return f / "studies" / name, tab
    return None, None


def _method_stats(res: dict[str, Any], method: str) -> dict[str, Any] | None:
    """Mean ± std over seeds and the union of the per-seed 95% intervals, from results.json."""
    summ = (res.get("summary") or {}).get(method)
    if not summ or not summ.get("seeds_ok"):
        return None
    cis = [c["roa"]["ci95"] for c in res.get("cells", [])
           if c.get("method") == method and c.get("status") == "ok" and c.get("roa")]
    out = {k: summ.get(k) or {} for k in ("roa_fraction", "roa_loose", "roa_inside_train",
                                          "roa_outside_train", "plant_samples", "fit_seconds")}
    out["ci"] = [min(c[0] for c in cis), max(c[1] for c in cis)] if cis else None
    # against the seeds the table's run asked for, not only the cells on disk (a seed that is
    # missing shows as missing)
    asked = set(summ.get("seeds") or []) | set((res.get("config") or {}).get("seeds") or [])
    out["seeds"] = f"{len(summ['seeds_ok'])}/{len(asked)}"
    return out


def _ms(stat: dict[str, Any], d: int = 3) -> str:
    if not stat or stat.get("mean") is None:
        return "–"
    return f"{stat['mean']:.{d}f} ± {(stat.get('std') or 0.0):.{d}f}"


def results_section(folders: Sequence[Path], root: Path, link_base: Path | None = None) -> str:
    """The full table (every plant × method) and the key figures, as Markdown; sources
    relative to ``root``, links relative to ``link_base`` (default ``root``)."""
    base = root if link_base is None else link_base
    lines = ["| plant | method | seeds ok | ROA (mean ± std) | 95% interval | ROA, loose V̄ | "
             "inside train | outside train | plant samples | fit time [s] | source |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    figs = []
    for env_id, kw in PAPER_PLANTS:
        where, res = _plant_results(folders, env_tag(env_id, kw))
        for m in PAPER_METHODS:
            st = _method_stats(res, m) if res else None
            if st is None:
                lines.append(f"| {_label(env_id, kw)} | {m} | – | not run | | | | | | | |")
                continue
            ci = st["ci"]
            lines.append(
                f"| {_label(env_id, kw)} | {m} | {st['seeds']} | {_ms(st['roa_fraction'])} | "
                + (f"[{ci[0]:.3f}, {ci[1]:.3f}]" if ci else "–")
                + f" | {_ms(st['roa_loose'])} | {_ms(st['roa_inside_train'])} | "
                f"{_ms(st['roa_outside_train'])} | "
                f"{_ms(st['plant_samples'], 0)} | {_ms(st['fit_seconds'], 1)} | "
                f"`{_rel(where, root)}` |")
        if where is not None and (where / "roa_maps.png").is_file():
            figs.append(f"[{_label(env_id, kw)}]({_rel(where / 'roa_maps.png', base)})")
    notes = ["", "ROA: fraction of the plant's shared evaluation starts the closed loop brings to "
             "x_eq (the ROA rule of the judge); mean ± std over seeds; 95% interval: the union "
             "of the per-seed Wilson intervals; loose: the same trajectories judged by V̄ ≤ 5e-2 "
             "instead of the paper's 1e-3; plant samples: each method's own count "
             "(`plant_samples`). *not run*: no committed table holds that cell yet."]
    if figs:
        notes.append("ROA maps: " + " · ".join(figs) + ".")
    studies = []
    for f in folders:
        studies = [f"[{fig.parent.name}]({_rel(fig, base)})"
                   for fig in sorted((f / "studies").glob("*/figure.png"))]
        if studies:
            break
    notes.append("Study figures: " + (" · ".join(studies) if studies else
                                      "not run yet (`ni4c-bench --suite paper`)") + ".")
    notes += [f"\n![{label}]({_rel(path, base)})" for label, path in _key_figures(folders)]
    notes.append(suite_time_note(folders[0]))
    return "\n".join(lines + notes)


def _big(v: float | None) -> str:
    """A sample count in K / M."""
    if v is None:
        return "–"
    return f"{v / 1e6:.1f}M" if v >= 1e6 else f"{v / 1e3:.0f}K" if v >= 1e3 else f"{v:.0f}"


def headline_section(folders: Sequence[Path], docs_link: str = "docs/results.md") -> str:
    """The README's table: each method's mean ROA per plant and the plant samples it used."""
    lines = ["| plant | " + " | ".join(label for _, label in HEADLINE)
             + " | plant samples (NI4C / LQR / PPO) |", "|---|" + "---|" * (len(HEADLINE) + 1)]
    n_eval, seeds = set(), set()
    for env_id, kw in PAPER_PLANTS:
        _, res = _plant_results(folders, env_tag(env_id, kw))
        roa = {m: _stat(folders, env_id, kw, m, "roa_fraction") for m, _ in HEADLINE}
        best = max((round(v, 3) for v in roa.values() if v is not None), default=None)
        cells = [("not run" if v is None else f"**{v:.3f}**" if round(v, 3) == best
                  else f"{v:.3f}") for v in roa.values()]
        samples = " / ".join(_big(_stat(folders, env_id, kw, m, "plant_samples"))
                             for m in ("ni4c", "lqr", "ppo"))
        lines.append(f"| {_label(env_id, kw)} | " + " | ".join(cells) + f" | {samples} |")
        cfg = (res or {}).get("config") or {}
        n_eval.add(cfg.get("n_eval"))
        seeds.add(", ".join(str(s) for s in cfg.get("seeds") or []))
    starts = (f"{next(iter(n_eval)):,}" if len(n_eval) == 1 and None not in n_eval
              else "the")
    seed_text = next(iter(seeds)) if len(seeds) == 1 else "the committed seeds"
    lines += ["", f"ROA: the fraction of {starts} shared starts of the plant's ROA box that the "
              "closed loop brings to x_eq on the true plant (bold: the best), mean over seeds "
              f"{seed_text}, at the paper's data budget; plant samples: every true-plant sample "
              "a method used, its data and its tuning or selection rollouts. Intervals, figures "
              f"and the paper's claims: [results]({docs_link})."]
    return "\n".join(lines)


KEY_FIGURES = (("NLinkPendulum-v0", {"n": 2}, "roa_maps.png"), (*CART_POLE, "roa_maps.png"))
KEY_STUDIES = ("sample_efficiency", "algorithm2", "mc_dropout")


def _key_figures(folders: Sequence[Path]) -> list[tuple[str, Path]]:
    """The figures shown inline: the ROA maps of the 2-link and the cart-pole (where the
    methods differ most) and the headline studies, those that exist."""
    out = []
    for env_id, kw, name in KEY_FIGURES:
        where, _ = _plant_results(folders, env_tag(env_id, kw))
        if where is not None and (where / name).is_file():
            out.append((f"ROA maps, {_label(env_id, kw)}", where / name))
    for study in KEY_STUDIES:
        where, _ = _study(folders, study)
        if where is not None and (where / "figure.png").is_file():
            out.append((f"study: {study}", where / "figure.png"))
    return out


def suite_time_note(folder: Path) -> str:
    """The committed record's time: every cell's own seconds and every study's, summed."""
    per_method: dict[str, float] = {}
    for rec_path in folder.glob("*/cells/*.json"):
        rec = _load(rec_path, "cell") or {}
        if rec.get("status") == "ok" and rec.get("cell_seconds"):
            if not isinstance(rec.get("method"), str):
                raise ReportError(f"{rec_path}: method is {rec.get('method')!r}, expected a "
                                  "string")
            per_method[rec["method"]] = per_method.get(rec["method"], 0.0) + rec["cell_seconds"]
    study_recs = [_load(r) or {} for r in folder.glob("studies/*/*/cells/*.json")]
    study_cells = sum(r.get("cell_seconds") or 0.0 for r in study_recs if r.get("status") == "ok")
    # each study's config.json is written by its last finished run and kept while later runs
    # skip it (studies/index.json only says "skipped" then)
    study_runs = sum(float((_load(c) or {}).get("study_seconds") or 0.0)
                     for c in folder.glob("studies/*/config.json"))
    total = sum(per_method.values()) + study_cells + study_runs
    if not total:
        return "Time of the record: no finished cells yet."
    by = ", ".join(f"{m} {t / 3600:.1f} h" for m, t in sorted(per_method.items()))
    return (f"Time of the record (each cell's and study's own wall time, summed): head-to-head "
            f"{by}; study cells {study_cells / 3600:.1f} h; the studies' own runs "
            f"{study_runs / 3600:.1f} h; total {total / 3600:.1f} h, so about "
            f"{total / 7200:.1f} h with `--jobs 2` on 2 cores (each cell timed while sharing "
            "the 2 cores with another).")


def _roa(folders: Sequence[Path], env_id: str, kw: dict, method: str) -> float | None:
    return _stat(folders, env_id, kw, method, "roa_fraction")


def _rows(folders: Sequence[Path], name: str) -> list[dict[str, Any]] | None:
    _, tab = _study(folders, name)
    return None if tab is None else list(tab.get("rows") or [])


def _verdict(ok: bool | None) -> str:
    return "not run" if ok is None else ("holds" if ok else "does not hold")


def _stat(folders: Sequence[Path], env_id: str, kw: dict, method: str, key: str) -> float | None:
    _, res = _plant_results(folders, env_tag(env_id, kw))
    summ = ((res or {}).get("summary") or {}).get(method) or {}
    return (summ.get(key) or {}).get("mean") if summ.get("seeds_ok") else None


def _beyond_training_claim(folders: Sequence[Path]) -> tuple[str, str, str, str]:
    """Per method, on how many plants most starts outside the training box converge."""
    def count(method: str) -> tuple[str, int, int]:
        vals = [_stat(folders, e, k, method, "roa_outside_train") for e, k in PAPER_PLANTS]
        vals = [v for v in vals if v is not None]
        held = sum(v >= BEYOND for v in vals)
        text = f"{held}/{len(vals)} plants (min {min(vals):.3f})" if vals else "–"
        return text, held, len(vals)

    paper, held, n = count("ni4c-paper")
    ours = count("ni4c")[0]
    if n == 0 or held < n:  # nothing to judge, or a plant already fails the claim
        verdict = _verdict(None if n == 0 else False)
    else:
        verdict = (_verdict(True) if n == len(PAPER_PLANTS)
                   else "no verdict: not every plant is in the record")
    return (f"ROA beyond the training region: at least {BEYOND:.0%} of the starts outside the "
            "training box converge, on every plant", paper, ours, verdict)


def _cart_drift_claim(folders: Sequence[Path]) -> tuple[str, str, str, str]:
    """The cart-pole's pole-only ROA (cart exempt) against its full-state ROA."""
    env_id, kw = CART_POLE
    def pair(method: str) -> tuple[float | None, float | None]:
        return (_stat(folders, env_id, kw, method, "roa_pole_only"),
                _stat(folders, env_id, kw, method, "roa_fraction"))

    pole, full = pair("ni4c-paper")
    ours_pole, ours_full = pair("ni4c")
    ok = None if pole is None or full is None else (pole >= BEYOND and pole - full >= COMPARABLE)
    return ("Cart-pole: the pole is held upright (pole-only ROA, cart exempt, at least "
            f"{BEYOND:.0%}) while the cart drifts (full-state ROA lower)",
            f"pole-only {_f(pole)}, full {_f(full)}",
            f"pole-only {_f(ours_pole)}, full {_f(ours_full)}", _verdict(ok))


def _sample_efficiency_claim(folders: Sequence[Path]) -> tuple[str, str, str, str]:
    """NI4C's best ROA in the sample-efficiency study against PPO's, with the samples each used."""
    rows = [r for r in (_rows(folders, "sample_efficiency") or [])
            if r.get("status") == "ok" and r.get("roa") is not None]
    plants = list(dict.fromkeys(r["plant"] for r in rows))

    def of(plant: str, method: str) -> list[dict[str, Any]]:
        return [r for r in rows if r["plant"] == plant and r["method"] == method]

    def show(method: str) -> tuple[str, bool | None]:
        parts, oks = [], []
        for plant in plants:
            mine, ppo_rows = of(plant, method), of(plant, "ppo")
            if not mine or not ppo_rows:
                continue
            ppo = max(ppo_rows, key=lambda r: r["roa"])
            # the cheapest of the method's points that is comparable to PPO's best, else its best
            close = [r for r in mine if r["roa"] >= ppo["roa"] - COMPARABLE]
            pick = (min(close, key=lambda r: r.get("plant_samples") or math.inf) if close
                    else max(mine, key=lambda r: r["roa"]))
            parts.append(f"{plant}: {pick['roa']:.3f} ({_f(pick.get('plant_samples'))} samples)"
                         f" vs PPO {ppo['roa']:.3f} ({_f(ppo.get('plant_samples'))})")
            n_mine, n_ppo = pick.get("plant_samples"), ppo.get("plant_samples")
            oks.append(None if n_mine is None or n_ppo is None else bool(close) and n_mine < n_ppo)
        ok = None if not oks or None in oks else all(oks)
        return ("; ".join(parts) or "–"), ok

    paper, ok = show("ni4c-paper")
    ours, _ = show("ni4c")
    return ("Sample efficiency: NI4C reaches PPO's best ROA (within "
            f"{COMPARABLE:.2f}) with fewer plant samples (2-link, cart-pole; NI4C's cheapest such "
            "point, else its best)",
            paper, ours, _verdict(ok))


def _claims(folders: Sequence[Path]) -> list[tuple[str, str, str, str]]:
    """``(claim, paper's method (ni4c-paper), ours (ni4c), verdict)`` rows."""
    out = []
    for env_id, kw in PAPER_PLANTS:
        p = _roa(folders, env_id, kw, "ni4c-paper")
        o = _roa(folders, env_id, kw, "ni4c")
        base = [v for v in (_roa(folders, env_id, kw, m) for m in ("lqr", "ppo")) if v is not None]
        ok = None if p is None or not base else p >= max(base) - COMPARABLE
        best = f"; best baseline {max(base):.3f}" if base else ""
        out.append((f"{_label(env_id, kw)}: ROA larger than or comparable (within "
                    f"{COMPARABLE:.2f}) to the baselines'", _f(p), _f(o) + best, _verdict(ok)))
    out.append(_beyond_training_claim(folders))
    out.append(_cart_drift_claim(folders))
    with _reading(folders, "sample_efficiency"):
        out.append(_sample_efficiency_claim(folders))
    with _reading(folders, "random_weights"):
        rw = _rows(folders, "random_weights")
        if rw:
            th = [r for r in rw if r["field"].startswith("Theorem")]
            pl = [r for r in rw if r["field"].startswith("plain")]
            ok = all(r["converged"] == 1.0 and r["max_vdot_plus_alpha_v"] <= 1e-4 for r in th)
            out.append(("Random weights: Theorem-1 f_s is stable without training, a plain MLP is "
                        "not (starts decayed at rate α)",
                        _f(min(r["converged"] for r in th)),
                        f"plain MLP {_f(max(r['converged'] for r in pl))}", _verdict(ok)))
        else:
            out.append(("Random weights: Theorem-1 f_s is stable without training", "–", "–",
                        _verdict(None)))
    with _reading(folders, "alpha"):
        al = _rows(folders, "alpha")
        if al:
            def spread(plant: str) -> float | None:
                """Settling-time spread over α; None unless every α's response settled."""
                ts = [r.get("settling_s") for r in al if r["plant"] == plant]
                return None if len(ts) < 2 or None in ts else max(ts) - min(ts)

            pend = [spread("NLinkPendulum-v0 (n=2)"), spread("CartPole-NI4C-v0")]
            veh = spread("VehiclePath-v0")
            ok = None if veh is None or None in pend else min(pend) > veh
            out.append(("α changes the pendulums' responses much more than the vehicle's "
                        "(settling-time spread over α, 2-link / cart-pole vs vehicle, s)",
                        " / ".join(_f(v, 2) for v in pend) + f" vs {_f(veh, 2)}", "–",
                        _verdict(ok) if ok is not None else
                        "no verdict: a response did not settle (or is missing) at some α"))
        else:
            out.append(("α changes the pendulums' responses more than the vehicle's", "–", "–",
                        _verdict(None)))
    with _reading(folders, "depth"):
        dp = _rows(folders, "depth")
        if dp:
            def delta(plant: str) -> float | None:
                r2, r3 = (next((r.get("roa") for r in dp
                                if r["plant"] == plant and r["depth"] == d), None) for d in (2, 3))
                return None if r2 is None or r3 is None else r2 - r3

            d2, dv = delta("NLinkPendulum-v0 (n=2)"), delta("VehiclePath-v0")
            ok = None if d2 is None or dv is None else (d2 < 0 and abs(dv) <= COMPARABLE)
            out.append(("Depth: 2 layers reduce the 2-link's ROA slightly, the vehicle's barely "
                        "(ROA(2) − ROA(3), 2-link / vehicle)", f"{_f(d2)} / {_f(dv)}", "–",
                        _verdict(ok)))
        else:
            out.append(("Depth: 2 vs 3 hidden layers", "–", "–", _verdict(None)))
    with _reading(folders, "algorithm2"):
        a2 = _rows(folders, "algorithm2")
        if a2:
            rounds = [r for r in a2 if isinstance(r.get("round"), int)]
            ok = len(rounds) >= 2 and rounds[-1]["roa"] > rounds[0]["roa"]
            out.append(("Algorithm 2: the ROA grows from round 1 to the last round (2-link)",
                        " → ".join(_f(r["roa"]) for r in rounds), "–", _verdict(ok)))
        else:
            out.append(("Algorithm 2: the ROA grows round by round", "–", "–", _verdict(None)))
    with _reading(folders, "mc_dropout"):
        mc = _rows(folders, "mc_dropout")
        if mc:
            r = next((r for r in mc if r["region"] == "outside training box"), None)
            v = None if r is None else r.get("never_fails")
            ok = None if v is None else v >= 0.1
            out.append(("MC dropout: never fails on a significant part (≥ 10%) of the slice "
                        "outside the training box", _f(v), "–", _verdict(ok)))
        else:
            out.append(("MC dropout: robust outside the training domain", "–", "–", _verdict(None)))
    return out


def _spread_note(folders: Sequence[Path]) -> str:
    """The paper's method's range of per-seed ROA on the 2-link, where the record has it."""
    _, res = _plant_results(folders, env_tag("NLinkPendulum-v0", {"n": 2}))
    roas = [c["roa"]["fraction"] for c in (res or {}).get("cells", [])
            if c.get("method") == "ni4c-paper" and c.get("status") == "ok" and c.get("roa")]
    if len(roas) < 2:
        return ""
    return (f" (the paper's method's per-seed ROA on the 2-link ranges from {min(roas):.3f} "
            f"to {max(roas):.3f})")


def reproduce_section(folders: Sequence[Path]) -> str:
    """The 'Does it reproduce?' table as Markdown."""
    lines = ["| paper claim | paper's method (`ni4c-paper`) | ours (`ni4c`) | verdict |",
             "|---|---|---|---|"]
    lines += [f"| {c} | {p} | {o} | {v} |" for c, p, o, v in _claims(folders)]
    lines += ["", "The paper states these claims from figures, without numbers; the numbers here "
              "are this project's runs of the paper's method (`ni4c-paper`) and of its default "
              "learner (`ni4c`). The head-to-head rows are means over the committed seeds; the "
              "studies' rows (sample efficiency, random weights, α, depth, Algorithm 2, MC "
              "dropout) come from one seed (the suite's first), so their verdicts are "
              "single-seed readings"
              + _spread_note(folders) + ". *not run*: the study's table is not committed yet."]
    return "\n".join(lines)


def update_file(path: Path, sections: dict[str, str]) -> list[str]:
    """Replace the text between the markers of each section ``path`` holds; returns their names
    (a file holding none, or a start marker without its end, is an error)."""
    text, done = path.read_text(), []
    for name, body in sections.items():
        start, end = MARKERS[name]
        i = text.find(start)
        if i < 0:
            continue
        j = text.find(end, i)
        if j < 0:
            raise ValueError(f"{path} has {start} without {end}")
        text = text[: i + len(start)] + "\n" + body.strip() + "\n" + text[j:]
        done.append(name)
    if not done:
        raise ValueError(f"{path} holds none of the markers "
                         + ", ".join(m[0] for m in MARKERS.values()))
    atomic_write_text(path, text)
    return done


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.paper_report", description=__doc__
                                .split("\n")[0])
    p.add_argument("--results", action="append", default=None,
                   help=f"results folder, repeatable, first wins (default {DEFAULT_RESULTS})")
    p.add_argument("--readme", default="README.md")
    p.add_argument("--results-doc", default=None,
                   help="the long results page (default: docs/results.md beside the README; "
                        "skipped when the default does not exist)")
    p.add_argument("--root", default=None,
                   help="the repository root paths are written relative to (default: the "
                        "README's folder)")
    p.add_argument("--print", action="store_true", help="print instead of editing the files")
    args = p.parse_args(argv)
    readme = Path(args.readme)
    root = Path(args.root).resolve() if args.root else readme.resolve().parent
    folders = [Path(f).resolve() for f in (args.results or DEFAULT_RESULTS)]
    doc = Path(args.results_doc) if args.results_doc else readme.parent / "docs" / "results.md"
    targets = [(readme, root)]
    if args.results_doc or doc.is_file():  # its links: relative to where it lies beside the README
        targets.append((doc, root / os.path.relpath(doc.resolve().parent, readme.resolve().parent)))
    try:
        for path, base in targets:
            sections = {"headline": headline_section(folders, _rel(root / "docs/results.md",
                                                                   base)),
                        "results": results_section(folders, root, base),
                        "reproduce": reproduce_section(folders)}
            if args.print:
                print(f"## {path}\n\n" + "\n\n".join(sections.values()))
                continue
            update_file(path, sections)
    except (OSError, ValueError) as exc:
        print(f"paper_report: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
