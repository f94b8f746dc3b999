"""Throughput of the plants' batched vector fields (not a test; numbers for the docs).

For every registered id (``ni4c_envs.ENV_IDS``; ``NLinkPendulum-v0`` at n = 2 and n = 3) this
measures ``system.f`` in states per second at batch 1, 1e3 and 1e5, one RK4 step
(``system.step``) of 1e4 states, and a per-state Python loop over the same ``f``. For the
2-link pendulum it also times a plain batched ``np.linalg.solve`` implementation of the same
equations (the simple baseline, written out below) and checks that it agrees with ``f``.
Ids whose module is not importable yet are skipped with a message.

Usage::

    python -m benchmarks.experiments.bench_dynamics [--out benchmarks/results/dynamics.json] \
        [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ni4c_learn.io import atomic_write_json

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "results" / "dynamics.json"
BATCHES = (1, 1_000, 100_000)
STEP_BATCH = 10_000
LOOP_STATES = 2_000


def time_per_call(fn: Callable[[], Any], min_time: float, repeats: int) -> float:
    """Best-of-``repeats`` seconds per call, each repeat running for at least ``min_time``."""
    fn()  # warm-up (allocations, caches)
    t0 = time.perf_counter()
    fn()
    once = max(time.perf_counter() - t0, 1e-7)
    number = max(1, int(min_time / once))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return float(best)


def two_link_linalg_baseline(
    x: np.ndarray, u: np.ndarray, m=(1.0, 1.0), lengths=(0.5, 0.5), g: float = 9.81
) -> np.ndarray:
    """The 2-link equations (settings.md) assembled per batch and solved with np.linalg.solve.

    ``(m1+m2) l1^2 q0'' + m2 l1 l2 c q1'' = u0 - m2 l1 l2 s q1'^2 - (m1+m2) g l1 sin q0``,
    ``m2 l1 l2 c q0'' + m2 l2^2 q1'' = u1 + m2 l1 l2 s q0'^2 - m2 g l2 sin q1``,
    ``c, s = cos, sin(q0 - q1)``, ``q = theta + pi``.
    """
    m1, m2 = m
    l1, l2 = lengths
    q0, q1 = x[:, 0] + np.pi, x[:, 1] + np.pi
    w0, w1 = x[:, 2], x[:, 3]
    d = q0 - q1
    c, s = np.cos(d), np.sin(d)
    B = x.shape[0]
    M = np.empty((B, 2, 2))
    M[:, 0, 0] = (m1 + m2) * l1**2
    M[:, 0, 1] = M[:, 1, 0] = m2 * l1 * l2 * c
    M[:, 1, 1] = m2 * l2**2
    F = np.empty((B, 2))
    F[:, 0] = u[:, 0] - m2 * l1 * l2 * s * w1**2 - (m1 + m2) * g * l1 * np.sin(q0)
    F[:, 1] = u[:, 1] + m2 * l1 * l2 * s * w0**2 - m2 * g * l2 * np.sin(q1)
    acc = np.linalg.solve(M, F[:, :, None])[:, :, 0]
    return np.hstack([x[:, 2:], acc])


def systems() -> list[tuple[str, Any]]:
    """(label, ControlSystem) for every registered id whose module imports."""
    import gymnasium as gym

    import ni4c_envs

    out = []
    for env_id in ni4c_envs.ENV_IDS:
        variants = [{"n": 2}, {"n": 3}] if env_id == "NLinkPendulum-v0" else [{}]
        for kw in variants:
            label = env_id + "".join(f" {k}={v}" for k, v in kw.items())
            try:
                env = gym.make(env_id, **kw)
            except (ImportError, AttributeError) as exc:  # module not written yet
                print(f"skipping {label}: {type(exc).__name__}: {exc}", file=sys.stderr)
                continue
            out.append((label, env.unwrapped.system))
    return out


def bench_system(system: Any, rng: np.random.Generator, min_time: float, repeats: int) -> dict:
    f = system.f
    nmax = max(BATCHES)
    X = system.sample(rng, nmax, "train")
    U = rng.uniform(system.u_low, system.u_high, (nmax, system.action_dim))
    res: dict[str, Any] = {"state_dim": system.state_dim, "action_dim": system.action_dim}
    for B in BATCHES:
        x, u = np.ascontiguousarray(X[:B]), np.ascontiguousarray(U[:B])
        t = time_per_call(lambda x=x, u=u: f(x, u), min_time, repeats)
        res[f"f_batch_{B}"] = B / t
    x, u = X[:STEP_BATCH].copy(), U[:STEP_BATCH].copy()
    t = time_per_call(lambda: system.step(x, u), min_time, repeats)
    res[f"rk4_step_batch_{STEP_BATCH}"] = STEP_BATCH / t
    xl, ul = X[:LOOP_STATES], U[:LOOP_STATES]

    def loop() -> None:
        for k in range(LOOP_STATES):
            f(xl[k : k + 1], ul[k : k + 1])

    t = time_per_call(loop, min_time, max(1, repeats // 2))
    res["python_loop"] = LOOP_STATES / t
    res["speedup_batch_1e5_vs_loop"] = res["f_batch_100000"] / res["python_loop"]
    return res


def bench_linalg_baseline(
    system: Any, rng: np.random.Generator, min_time: float, repeats: int
) -> dict:
    """The plain np.linalg.solve 2-link implementation: agreement with f and throughput."""
    p = system.params
    X = system.sample(rng, max(BATCHES), "train")
    U = rng.uniform(system.u_low, system.u_high, (X.shape[0], system.action_dim))

    def base(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return two_link_linalg_baseline(x, u, p["masses"], p["lengths"], p["g"])

    err = float(np.abs(base(X[:1000], U[:1000]) - system.f(X[:1000], U[:1000])).max())
    res: dict[str, Any] = {"max_abs_diff_vs_f": err}
    for B in BATCHES[1:]:
        x, u = X[:B], U[:B]
        res[f"f_batch_{B}"] = B / time_per_call(lambda x=x, u=u: base(x, u), min_time, repeats)
    return res


def derivation_seconds(ns: tuple[int, ...] = (1, 2, 3, 4)) -> dict[str, float]:
    """Wall time of Kane's derivation plus code generation per n, from a cleared cache."""
    from ni4c_envs import _codegen, _kane

    out = {}
    for n in ns:
        _kane.derive.cache_clear()
        _codegen.compile_dynamics.cache_clear()
        t0 = time.perf_counter()
        _codegen.compile_dynamics(n)
        out[f"n={n}"] = time.perf_counter() - t0
    return out


def _fmt(v: float) -> str:
    return f"{v:10.3g}"


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, print a table and write the JSON; returns the results dict."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output path")
    ap.add_argument("--quick", action="store_true", help="shorter timing runs (noisier)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    min_time, repeats = (0.05, 2) if args.quick else (0.3, 5)
    rng = np.random.default_rng(args.seed)

    results: dict[str, Any] = {}
    for label, system in systems():
        print(f"benchmarking {label} ...", file=sys.stderr, flush=True)
        results[label] = bench_system(system, rng, min_time, repeats)
        if label == "NLinkPendulum-v0 n=2":
            results[label]["linalg_solve_baseline"] = bench_linalg_baseline(
                system, rng, min_time, repeats
            )

    cols = [f"f_batch_{b}" for b in BATCHES] + [f"rk4_step_batch_{STEP_BATCH}", "python_loop"]
    heads = ["f B=1", "f B=1e3", "f B=1e5", "RK4 B=1e4", "loop"]
    print("\nstates per second (best of repeats)")
    print(f"{'system':<28}" + "".join(f"{h:>11}" for h in heads) + f"{'B=1e5/loop':>12}")
    for label, r in results.items():
        row = f"{label:<28}" + "".join(" " + _fmt(r[c]) for c in cols)
        print(row + f"{r['speedup_batch_1e5_vs_loop']:>12.0f}")
        base = r.get("linalg_solve_baseline")
        if base:
            print(
                f"{'  np.linalg.solve baseline':<28}{'':>11} {_fmt(base['f_batch_1000'])} "
                f"{_fmt(base['f_batch_100000'])}   (max |diff| vs f "
                f"{base['max_abs_diff_vs_f']:.1e}; f is "
                f"{r['f_batch_100000'] / base['f_batch_100000']:.1f}x faster at B=1e5)"
            )

    deriv = derivation_seconds()
    print(
        "\nKane derivation + code generation (s): "
        + ", ".join(f"{k}: {v:.2f}" for k, v in deriv.items())
    )

    import numpy

    payload = {
        "derivation_seconds": deriv,
        "units": "states per second",
        "batches": list(BATCHES),
        "rk4_step_batch": STEP_BATCH,
        "loop_states": LOOP_STATES,
        "quick": args.quick,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "numpy": numpy.__version__,
        },
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "results": results,
    }
    atomic_write_json(args.out, payload)
    print(f"\nwrote {args.out}")
    return payload


if __name__ == "__main__":
    main()
