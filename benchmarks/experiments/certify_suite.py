"""Certified vs simulated ROA on every shipped plant
(``python -m benchmarks.experiments.certify_suite``).

For each plant: fit (LQR) or load (``--method ni4c|ppo --model-dir DIR``) the controller, estimate
its simulated ROA on shared uniform starts (`ni4c_learn.judge.roa.estimate_roa`, seed 0), certify a
sublevel set (`ni4c_learn.judge.certify.certify_roa`), score it as a classifier of the shared
starts and simulate states drawn uniformly from the certified set. Rows are merged into
``benchmarks/results/certified/results.json`` (keyed by plant and method, so NI4C rows can be
added later without rerunning LQR) and ``table.md`` is rewritten from all rows.

``--model-dir DIR``: ``DIR/<plant tag>`` when it exists (tags: ``2link``, ``3link``,
``cartpole``, ``vehicle``, ``track``), else ``DIR`` itself (one plant).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

PLANTS = {
    "2link": ("NLinkPendulum-v0", {"n": 2}),
    "3link": ("NLinkPendulum-v0", {"n": 3}),
    "cartpole": ("CartPole-NI4C-v0", {}),
    "vehicle": ("VehiclePath-v0", {}),
    "track": ("NLinkPendulumTrack-v0", {}),
}
OUT = Path(__file__).resolve().parents[1] / "results" / "certified"


def _controller(method: str, env: Any, tag: str, args: argparse.Namespace) -> Any:
    if method.startswith("lqr") and not args.model_dir:
        from baselines.lqr import LQR

        if args.lqr_r is not None:  # a fixed R = r I instead of the ROA-selected one
            return LQR(env, seed=args.seed, R=args.lqr_r).fit()
        return LQR(env, seed=args.seed, n_select=args.n_select).fit()
    if not args.model_dir:
        raise SystemExit(f"--method {method} needs --model-dir")
    from ni4c_learn.judge.certify_cli import load_model

    d = Path(args.model_dir)
    return load_model(method, str(d / tag if (d / tag).is_dir() else d), env, args.trust_pickle)


def run_one(tag: str, method: str, args: argparse.Namespace) -> dict[str, Any]:
    import gymnasium as gym

    import ni4c_envs  # noqa: F401
    from ni4c_learn.judge.certify import certify_roa, classify
    from ni4c_learn.judge.roa import estimate_roa
    from ni4c_learn.judge.rollout import rollout

    env_id, kw = PLANTS[tag]
    env = gym.make(env_id, **kw)
    t0 = time.perf_counter()
    ctrl = _controller(method, env, tag, args)
    t_fit = time.perf_counter() - t0
    roa = estimate_roa(env, ctrl.policy, n=args.n_roa, seed=0, horizon=args.horizon)
    t1 = time.perf_counter()
    cert = certify_roa(env, ctrl, mode="sampled", n=args.n, beta=args.beta, gamma=args.gamma,
                       n_search=args.n_search, seed=args.seed)
    t_cert = time.perf_counter() - t1
    cls = classify(cert, roa)
    xs = cert.sample(args.n_sim, seed=args.seed + 7)
    sim_ok = None
    if len(xs):
        steps = int(round(args.horizon / env.unwrapped.system.dt))
        sim_ok = int(rollout(env.unwrapped.system, ctrl.policy, xs, steps).success.sum())
    d = cert.to_dict()  # before the recheck: plant_queries are the certificate's own
    d.pop("counterexamples", None)
    q0 = cert.plant_queries
    n_re, bad_re = cert.recheck(args.n_recheck, seed=args.seed + 11)
    return {
        "plant": tag, "env_id": env_id, "env_kwargs": kw, "method": method,
        "model_dir": args.model_dir, "simulated": roa.to_dict(), "certified": d,
        "classifier": cls,
        "recheck": {"n": n_re, "violations": bad_re, "plant_queries": cert.plant_queries - q0},
        "certified_samples_simulated": len(xs),
        "certified_samples_converged": sim_ok, "fit_seconds": t_fit, "certify_seconds": t_cert,
        "lqr_R": np.diag(ctrl.R).tolist() if method.startswith("lqr") else None,
    }


def _pct(v: Any) -> str:
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.2f}%"


def write_table(rows: list[dict[str, Any]], path: Path) -> None:
    lines = [
        "# Certified vs simulated ROA",
        "",
        "Simulated: fraction of uniform ROA-box starts (seed 0) that converge under the ROA rule "
        "(Wilson 95%). Certified: Monte-Carlo volume of {V <= c} in the same box (Wilson 95%). "
        "The certificate's statement (sampled mode): zero violations of the one-step decrease "
        "V(x+) <= (1 - γ·dt)·V(x) at N i.i.d. uniform points of {ρ_in <= V <= c} bound the "
        "violating fraction of that set by ln(1/β)/N with confidence 1 − β; the inner ball "
        "{V < ρ_in} rests on the linearisation with a sampled second-order remainder bound. "
        "'contained (failed)': shared starts inside {V <= c} and how many of them fail in "
        "simulation (0 = sound); 'sim. of cert.': states drawn uniformly from {V <= c} that "
        "converge in simulation; 'recheck': violations among fresh uniform points of the "
        "annulus (an independent sample, after the certificate).",
        "",
        "| plant | method | V | c | certified (95% CI) | simulated (95% CI) | contained (failed) "
        "| accuracy | N, bound, conf. | recheck | sim. of cert. | plant queries | s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        c, s, k = r["certified"], r["simulated"], r["classifier"]
        bound = (f"{c['n_checked']}, {c['violation_bound']:.2g}, {c['confidence']}"
                 if c.get("violation_bound") is not None else "—")
        re = r.get("recheck") or {}
        rec = f"{re['violations']}/{re['n']}" if re.get("n") else "—"
        sim = (f"{r['certified_samples_converged']}/{r['certified_samples_simulated']}"
               if r["certified_samples_simulated"] else "—")
        lines.append(
            f"| {r['plant']} | {r['method']} | {c['v_source']} | {c['c']:.4g} | "
            f"{_pct(c['fraction'])} ({_pct(c['fraction_ci95'][0])}–{_pct(c['fraction_ci95'][1])})"
            f" | {_pct(s['fraction'])} ({_pct(s['ci95'][0])}–{_pct(s['ci95'][1])}) | "
            f"{k['contained']} ({k['contained_failed']}) | {_pct(k['accuracy'])} | {bound} | "
            f"{rec} | {sim} | {c['plant_queries']:,} | {r['certify_seconds']:.1f} |")
    notes = [f"- {r['plant']}/{r['method']}: {n}" for r in rows for n in r["certified"]["notes"]]
    if notes:
        lines += ["", "Notes:", ""] + notes
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plant", action="append", choices=sorted(PLANTS),
                   help="repeatable; default: all")
    p.add_argument("--method", default="lqr", help="lqr (fitted here), ni4c or ppo (loaded)")
    p.add_argument("--model-dir", default=None)
    p.add_argument("--trust-pickle", action="store_true")
    p.add_argument("--lqr-r", type=float, default=None,
                   help="fixed LQR R = r I (rows labelled lqr(R=r)); default: ROA-selected")
    p.add_argument("--n", type=int, default=20_000, help="final-check points")
    p.add_argument("--beta", type=float, default=1e-3)
    p.add_argument("--gamma", type=float, default=0.01)
    p.add_argument("--n-search", type=int, default=20_000)
    p.add_argument("--n-roa", type=int, default=2000, help="shared simulated starts")
    p.add_argument("--n-recheck", type=int, default=100_000, help="independent recheck points")
    p.add_argument("--n-sim", type=int, default=1000, help="certified-set states simulated")
    p.add_argument("--n-select", type=int, default=500, help="LQR's R-selection starts")
    p.add_argument("--horizon", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(OUT))
    a = p.parse_args(argv)
    from ni4c_learn.io import atomic_write_json

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    rows = json.loads(path.read_text())["rows"] if path.exists() else []
    if a.lqr_r is not None and a.method == "lqr":
        a.method = f"lqr(R={a.lqr_r:g})"
    for tag in a.plant or list(PLANTS):
        t = time.perf_counter()
        row = run_one(tag, a.method, a)
        row["wall_seconds"] = time.perf_counter() - t
        rows = [r for r in rows if (r["plant"], r["method"]) != (tag, a.method)] + [row]
        rows.sort(key=lambda r: (list(PLANTS).index(r["plant"]), r["method"]))
        meta = {"python": platform.python_version(), "numpy": np.__version__,
                "threads": os.environ.get("OMP_NUM_THREADS"), "settings": vars(a)}
        atomic_write_json(path, {"meta": meta, "rows": rows})
        write_table(rows, out / "table.md")
        c, s, k = row["certified"], row["simulated"], row["classifier"]
        print(f"{tag}/{a.method}: c={c['c']:.4g} certified={_pct(c['fraction'])} "
              f"simulated={_pct(s['fraction'])} failed-in-set={k['contained_failed']}"
              f" ({row['wall_seconds']:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
