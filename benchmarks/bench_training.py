"""Training-speed benchmark of NI4C (issue 3): the paper config vs a plain DataLoader loop.

Paper config: 2-link pendulum, 10K train / 5K validation samples, 300 epochs per stage, batch 32,
Adam lr 1e-3 × 0.99 per epoch. Measures, in the same process and on the same data:

* ``ni4c``: `NI4C.fit` (pre-built tensors, randperm + contiguous slicing, hand-written
  backward in TorchScript with NN_P and π as one batched MLP, one fused Adam call on a flat
  parameter buffer, subnormals flushed, ``torch.set_num_threads(1)``), both stages, wall and
  process-CPU time and µs per optimiser step (CPU time is what other jobs on a shared machine
  cannot inflate);
* ``dataloader``: the same model, losses and schedule driven by a plain
  ``torch.utils.data.DataLoader(TensorDataset(...), batch_size=32, shuffle=True)`` loop with the
  default (for-each) Adam, at ``--baseline-threads`` torch threads (default 1, the fair
  comparison; 0 = torch's default thread count).

Prints a table and writes ``benchmarks/results/training.json`` (atomic). Not a test.

Usage::

    python -m benchmarks.bench_training [--epochs 300] [--n-train 10000] [--n-val 5000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results" / "training.json"


def _dataloader_fit(agent, data, val, epochs: int, batch_size: int, lr: float, decay: float):
    """Reference loop: DataLoader over a TensorDataset, default Adam, same losses/schedule."""
    from torch.utils.data import DataLoader, TensorDataset

    from ni4c_learn.trainer import NI4CModel, _tensors, compute_scales

    cfg = agent.config
    torch.manual_seed(agent.seed + 1)
    agent.model = NI4CModel(agent.system, cfg, compute_scales(agent.system, data, cfg))
    m = agent.model
    t, v = _tensors(data, m), _tensors(val, m)
    c = float(cfg.weight_c)

    def loss1(x, u, gn, f0e):
        return ((m.g.normalised(x, u) - gn) ** 2).sum(-1).mean()

    def loss2(x, u, gn, f0e):
        r2 = (m.closed_loop_residual(x, f0e) ** 2).sum(-1)
        if cfg.weighting == "none":
            return r2.mean()
        return (r2 * ((1.0 + c) / (m.weight_distance(x, cfg.weighting) + c))).mean()

    out = {}
    steps = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for name, params, loss_fn in (
        ("stage1", list(m.g.parameters()), loss1),
        ("stage2", list(m.p.parameters()) + list(m.pi.parameters()), loss2),
    ):
        if name == "stage2":
            for p in m.g.parameters():
                p.requires_grad_(False)
        opt = torch.optim.Adam(params, lr=lr)
        loader = DataLoader(TensorDataset(*t), batch_size=batch_size, shuffle=True, drop_last=True)
        best = float("inf")
        for epoch in range(epochs):
            for g in opt.param_groups:
                g["lr"] = max(lr * decay**epoch, cfg.lr_min)
            for batch in loader:
                loss = loss_fn(*batch)
                opt.zero_grad()
                loss.backward()
                opt.step()
                steps += 1
            with torch.no_grad():
                best = min(best, float(loss_fn(*v)))
        out[f"{name}_best_val"] = best
    out["seconds"] = time.perf_counter() - t0
    out["cpu_seconds"] = time.process_time() - c0
    out["steps"] = steps
    out["us_per_step"] = out["seconds"] / steps * 1e6
    out["cpu_us_per_step"] = out["cpu_seconds"] / steps * 1e6
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--epochs", type=int, default=300)
    p.add_argument("--n-train", type=int, default=10_000)
    p.add_argument("--n-val", type=int, default=5_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-baseline", action="store_true")
    p.add_argument(
        "--baseline-threads",
        type=int,
        default=1,
        help="torch threads of the DataLoader loop (0: torch's default, the cores; "
        "on a busy 2-core machine that is 20x slower, so the default is the fair 1)",
    )
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)

    import gymnasium as gym

    import ni4c_envs  # noqa: F401
    from ni4c_learn import NI4C
    from ni4c_learn.data import atomic_write_json

    env = gym.make("NLinkPendulum-v0", n=2)
    agent = NI4C(env, seed=args.seed, progress=False)
    ss = np.random.SeedSequence(args.seed).spawn(2)
    t0 = time.perf_counter()
    data = agent.collect_data(args.n_train, int(ss[0].generate_state(1)[0]))
    val = agent.collect_data(args.n_val, int(ss[1].generate_state(1)[0]))
    t_data = time.perf_counter() - t0

    threads_default = torch.get_num_threads()
    t0, c0 = time.perf_counter(), time.process_time()
    agent.fit(dataset=data, val_dataset=val, epochs=args.epochs)
    t_fit, c_fit = time.perf_counter() - t0, time.process_time() - c0
    steps = 2 * args.epochs * (len(data) // agent.config.batch_size)
    res = {
        "config": {
            "env": "NLinkPendulum-v0",
            "n": 2,
            "n_train": args.n_train,
            "n_val": args.n_val,
            "epochs": args.epochs,
            "batch_size": 32,
            "seed": args.seed,
        },
        "machine": {
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "load_avg": os.getloadavg(),
        },
        "data_seconds": t_data,
        "ni4c": {
            "seconds": t_fit,
            "steps": steps,
            "us_per_step": t_fit / steps * 1e6,
            "cpu_seconds": c_fit,
            "cpu_us_per_step": c_fit / steps * 1e6,
            "stage1_best_val": min(agent.learning_curves["stage1/val_loss"]),
            "stage2_best_val": min(agent.learning_curves["stage2/val_loss"]),
            "threads": agent.config.threads,
        },
    }
    if not args.skip_baseline:
        bt = args.baseline_threads or threads_default
        torch.set_num_threads(bt)
        base_agent = NI4C(env, seed=args.seed, progress=False)
        res["dataloader"] = _dataloader_fit(base_agent, data, val, args.epochs, 32, 1e-3, 0.99)
        res["dataloader"]["threads"] = bt
        torch.set_num_threads(threads_default)
        b, n = res["dataloader"], res["ni4c"]
        res["speedup"] = b["seconds"] / n["seconds"]
        res["speedup_cpu"] = b["cpu_seconds"] / n["cpu_seconds"]
        res["val_ratio_stage1"] = n["stage1_best_val"] / b["stage1_best_val"]
        res["val_ratio_stage2"] = n["stage2_best_val"] / b["stage2_best_val"]
    res["machine"]["load_avg_end"] = os.getloadavg()
    atomic_write_json(args.out, res)
    print(json.dumps(res, indent=2))
    print(f"wrote {args.out}")
    return res


if __name__ == "__main__":
    main()
