"""ROA estimator throughput: batched RK4 (`ni4c_learn.judge.roa.estimate_roa`) vs a per-trajectory
`scipy.integrate.solve_ivp` loop (the original code's way), on the 2-link pendulum.

For each policy (the LQR baseline and a random-weight 3x64 ReLU MLP with a 10 tanh output):

* the reference integrates ``--n-ref`` starts one at a time, the input held over every 0.01 s
  step, with an adaptive RK45 (``rtol=1e-6, atol=1e-9``) over each step, angles wrapped, the same
  failure / running-average energy rule;
* the batched estimator runs on the same starts; the report gives both costs per start, the speed
  ratio, throughput in start-steps per second (steps actually simulated: failed starts stop) and
  the fraction of starts with the same success verdict;
* the batched estimator also runs on 10,000 uniform starts (``roa_region``) x 2,000 steps.

The target case of the issue (10,000 starts x 2,000 steps, MLP policy, <= 10 s on 2 cores) is
timed twice: with the random MLP on uniform starts (most starts fail early) and in the worst case
where no start fails (an MLP forward plus an LQR term, started near the upright).

Writes ``benchmarks/results/roa.json`` atomically::

    python -m benchmarks.experiments.bench_roa [--n-ref 100] [--n 10000] \
        [--out benchmarks/results/roa.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from ni4c_learn.io import atomic_write_json

OUT = Path(__file__).resolve().parents[1] / "results" / "roa.json"


def make_mlp_policy(nx: int, nu: int, u_max: float, seed: int = 0, scale: float = 1.0) -> Any:
    """A random-weight 3x64 ReLU MLP, ``u = u_max * tanh(net(x))`` (torch, float32)."""
    import torch

    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(nx, 64),
        torch.nn.ReLU(),
        torch.nn.Linear(64, 64),
        torch.nn.ReLU(),
        torch.nn.Linear(64, 64),
        torch.nn.ReLU(),
        torch.nn.Linear(64, nu),
    )
    net.eval()

    def policy(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = torch.tanh(net(torch.from_numpy(x).float())).numpy()
        return (scale * u_max) * out.astype(np.float64)

    return policy


def reference_roa(
    system: Any,
    policy: Any,
    x0: np.ndarray,
    horizon: float = 20.0,
    v_threshold: float = 1e-3,
    v_init: float = 100.0,
    smoothing: float = 0.9,
    rtol: float = 1e-6,
    atol: float = 1e-9,
) -> np.ndarray:
    """Per-trajectory loop with `solve_ivp` over each held-input step; returns success (N,)."""
    from scipy.integrate import solve_ivp

    n_steps = int(round(horizon / system.dt))
    out = np.zeros(len(x0), dtype=bool)
    angles = list(system.angle_indices)
    for i, start in enumerate(x0):
        x = start.copy()
        if not system.in_bounds(x[None])[0]:
            continue
        v_bar = v_init
        failed = False
        for _ in range(n_steps):
            u = np.clip(np.asarray(policy(x[None]), dtype=np.float64).reshape(-1),
                        system.u_low, system.u_high)
            sol = solve_ivp(
                lambda t, y, u=u: system.f(y[None], u[None])[0],
                (0.0, system.dt),
                x,
                method="RK45",
                rtol=rtol,
                atol=atol,
            )
            x = sol.y[:, -1].copy()
            if angles:
                x[angles] = (x[angles] + np.pi) % (2.0 * np.pi) - np.pi
            if not system.in_bounds(x[None])[0]:
                failed = True
                break
            v_bar = smoothing * v_bar + (1.0 - smoothing) * float(system.lyapunov(x[None])[0])
        out[i] = (not failed) and v_bar <= v_threshold
    return out


def _simulated_steps(res: Any) -> int:
    return int(np.where(res.steps_to_fail >= 0, res.steps_to_fail, res.n_steps).sum())


def compare(env: Any, name: str, policy: Any, x0: np.ndarray, horizon: float) -> dict[str, Any]:
    """Batched estimator vs reference loop on the same starts."""
    from ni4c_learn.judge.roa import estimate_roa

    system = env.unwrapped.system
    t = time.perf_counter()
    ref = reference_roa(system, policy, x0, horizon=horizon)
    t_ref = time.perf_counter() - t
    t = time.perf_counter()
    res = estimate_roa(env, policy, x0=x0, horizon=horizon)
    t_b = time.perf_counter() - t
    steps = _simulated_steps(res)
    n = len(x0)
    return {
        "policy": name,
        "n_starts": n,
        "horizon": horizon,
        "n_steps": res.n_steps,
        "simulated_start_steps": steps,
        "reference_seconds": t_ref,
        "reference_seconds_per_start": t_ref / n,
        "reference_start_steps_per_second": steps / t_ref,
        "batched_seconds": t_b,
        "batched_seconds_per_start": t_b / n,
        "batched_start_steps_per_second": steps / t_b,
        "speed_ratio": t_ref / t_b,
        "reference_fraction": float(ref.mean()),
        "batched_fraction": res.fraction,
        "verdict_agreement": float(np.mean(ref == res.success)),
        "disagreeing_starts": x0[ref != res.success].tolist(),
    }


def large(env: Any, name: str, policy: Any, n: int, horizon: float, x0: Any = None) -> dict:
    """Timing of the batched estimator on ``n`` starts."""
    from ni4c_learn.judge.roa import estimate_roa

    t = time.perf_counter()
    res = estimate_roa(env, policy, n=n, seed=0, horizon=horizon, x0=x0)
    wall = time.perf_counter() - t
    steps = _simulated_steps(res)
    return {
        "policy": name,
        "n_starts": res.n,
        "n_steps": res.n_steps,
        "starts": "uniform roa_region, seed 0" if x0 is None else "given (see policy name)",
        "seconds": wall,
        "simulated_start_steps": steps,
        "start_steps_per_second": steps / wall,
        "nominal_start_steps_per_second": res.n * res.n_steps / wall,
        "fraction": res.fraction,
        "fail_counts": res.fail_counts(),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description="ROA estimator throughput vs a solve_ivp loop")
    ap.add_argument("--n-ref", type=int, default=100, help="starts for the reference comparison")
    ap.add_argument("--n", type=int, default=10_000, help="starts for the large runs")
    ap.add_argument("--horizon", type=float, default=20.0)
    ap.add_argument(
        "--threads", type=int, default=1,
        help="torch threads for the MLP policy (2 is faster on an idle 2-core machine, but "
        "pathologically slow when the cores are shared: spinning intra-op threads)",
    )
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)

    import gymnasium as gym
    import torch

    import ni4c_envs  # noqa: F401
    from baselines.lqr import LQR

    torch.set_num_threads(args.threads)
    # no torch.set_flush_denormal: estimate_roa itself keeps denormal inputs away from the policy
    env = gym.make("NLinkPendulum-v0")
    system = env.unwrapped.system
    lqr = LQR(env, R=1e-3).fit()
    mlp = make_mlp_policy(system.state_dim, system.action_dim, float(system.u_high[0]), seed=0)
    small_mlp = make_mlp_policy(system.state_dim, system.action_dim, float(system.u_high[0]),
                                seed=0, scale=0.01)

    def lqr_plus_mlp(x: np.ndarray) -> np.ndarray:
        return lqr.policy(x) + small_mlp(x)

    x_ref = system.sample(np.random.default_rng(0), args.n_ref, "roa")
    report: dict[str, Any] = {
        "system": system.name,
        "dt": system.dt,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "numpy": np.__version__,
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
        },
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "lqr_R": float(lqr.R[0, 0]),
        "comparison": [],
        "large": [],
    }
    out = Path(args.out)
    for name, pol in (("lqr", lqr.policy), ("random_mlp", mlp)):
        rec = compare(env, name, pol, x_ref, args.horizon)
        report["comparison"].append(rec)
        print(f"[{name}] ref {rec['reference_seconds_per_start'] * 1e3:.1f} ms/start, batched "
              f"{rec['batched_seconds_per_start'] * 1e3:.2f} ms/start, ratio "
              f"{rec['speed_ratio']:.0f}x, agreement {rec['verdict_agreement']:.3f}", flush=True)
        atomic_write_json(out, report)
    x_small = system.sample(np.random.default_rng(1), args.n, "train") * 0.3
    for name, pol, x0 in (
        ("lqr", lqr.policy, None),
        ("random_mlp", mlp, None),
        ("lqr+mlp, all starts survive (0.3 x train_region)", lqr_plus_mlp, x_small),
    ):
        rec = large(env, name, pol, args.n, args.horizon, x0)
        report["large"].append(rec)
        print(f"[{name}] {rec['n_starts']} x {rec['n_steps']}: {rec['seconds']:.2f} s, "
              f"{rec['start_steps_per_second']:.3g} start-steps/s, ROA {rec['fraction']:.3f}",
              flush=True)
        atomic_write_json(out, report)
    return report


if __name__ == "__main__":
    main()
