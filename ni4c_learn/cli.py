"""``ni4c-train``: train NI4C on a registered ni4c environment from the command line.

Example::

    ni4c-train --env NLinkPendulum-v0 --env-kwargs n=3 --epochs 300 --seed 0 --out runs/3link

writes ``OUT/model/`` (``model.pt`` + ``config.json``), ``OUT/config.json`` (the resolved
configuration), ``OUT/dataset/train.npz|json`` and ``val.npz|json``, ``OUT/tb/`` (TensorBoard),
``OUT/checkpoints/`` (best weights during training) and prints where they are. ``--resume`` reuses
the saved dataset and, when stage 1 finished earlier, its weights (stage 2 is retrained).
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path
from typing import Any

__all__ = ["main", "parse_kwargs"]


def parse_kwargs(items: list[str] | None) -> dict[str, Any]:
    """``["n=3", "name=x"]`` -> ``{"n": 3, "name": "x"}`` (values parsed as Python literals)."""
    out: dict[str, Any] = {}
    for item in items or []:
        for part in item.split(","):
            if not part:
                continue
            if "=" not in part:
                raise ValueError(f"expected KEY=VALUE, got {part!r}")
            key, val = part.split("=", 1)
            try:
                out[key.strip()] = ast.literal_eval(val)
            except (ValueError, SyntaxError):
                out[key.strip()] = val
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ni4c-train", description=__doc__.split("\n")[0])
    p.add_argument("--env", required=True, help="registered env id, e.g. NLinkPendulum-v0")
    p.add_argument(
        "--env-kwargs",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="keyword arguments of the env, e.g. n=3",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-train", type=int, default=10_000)
    p.add_argument("--n-val", type=int, default=5_000)
    p.add_argument("--epochs", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--lr-decay", type=float, default=0.99)
    p.add_argument("--data", choices=["derivatives", "transitions"], default="derivatives")
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="other NI4CConfig fields, e.g. dropout=0.2 weighting='none'",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="reuse OUT's dataset and finished stage 1 instead of starting over",
    )
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="tqdm progress bars (default: only on a terminal)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ni4c-train``; returns the exit status."""
    args = _parser().parse_args(argv)
    import gymnasium as gym
    import torch

    import ni4c_envs  # noqa: F401  (registers the ids)
    from ni4c_learn.data import Dataset
    from ni4c_learn.io import atomic_write_json
    from ni4c_learn.trainer import NI4C

    try:
        env_kwargs = parse_kwargs(args.env_kwargs)
        overrides = parse_kwargs(args.set)
    except ValueError as exc:
        print(f"ni4c-train: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    dirs = {k: out / k for k in ("model", "dataset", "tb", "checkpoints")}
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    env = gym.make(args.env, **env_kwargs)
    overrides.update(
        data=args.data,
        tensorboard=str(dirs["tb"]),
        checkpoint_dir=str(dirs["checkpoints"]),
        progress=args.progress,
        extra={"env_id": args.env, "env_kwargs": env_kwargs},
    )
    agent = NI4C(env, seed=args.seed, **overrides)
    train_p, val_p = dirs["dataset"] / "train.npz", dirs["dataset"] / "val.npz"
    data = val = None
    skip_stage1 = False
    if args.resume and train_p.exists() and val_p.exists():
        data, val = Dataset.load(train_p), Dataset.load(val_p)
        print(f"resumed dataset from {dirs['dataset']}")
        ck = dirs["checkpoints"] / "stage1_done.pt"
        if ck.exists():
            from ni4c_learn.trainer import NI4CModel, compute_scales

            agent.model = NI4CModel(
                agent.system, agent.config, compute_scales(agent.system, data, agent.config)
            )
            state = torch.load(ck, map_location="cpu", weights_only=True)
            agent.model.load_state_dict(state, strict=True)
            skip_stage1 = True
            print(f"resumed stage 1 from {ck}")
    if data is None:
        import numpy as np

        ss = np.random.SeedSequence(args.seed).spawn(2)
        data = agent.collect_data(args.n_train, int(ss[0].generate_state(1)[0]))
        val = agent.collect_data(args.n_val, int(ss[1].generate_state(1)[0]))
        data.save(train_p)
        val.save(val_p)
    fit_kw = dict(
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, lr_decay=args.lr_decay
    )
    atomic_write_json(
        out / "config.json",
        {
            "env": args.env,
            "env_kwargs": env_kwargs,
            "seed": args.seed,
            "n_train": len(data),
            "n_val": len(val),
            "config": {**agent.config.to_dict(), **fit_kw},
        },
    )
    _fit_with_stage1_marker(agent, data, val, skip_stage1, dirs, fit_kw)
    agent.save(dirs["model"])
    curves = agent.learning_curves
    print(json.dumps({k: c[-1] for k, c in curves.items() if c}, indent=None))
    print(f"model:       {dirs['model']}")
    print(f"config:      {out / 'config.json'}")
    print(f"dataset:     {dirs['dataset']}")
    print(f"tensorboard: {dirs['tb']}  (tensorboard --logdir {dirs['tb']})")
    print(f"samples used {agent.samples_used}, fit {agent.fit_seconds:.1f} s")
    return 0


def _fit_with_stage1_marker(agent, data, val, skip_stage1, dirs, fit_kw) -> None:
    """Fit, saving the stage-1 weights once stage 1 finished (what ``--resume`` picks up)."""
    import io

    import torch

    from ni4c_learn.io import atomic_write_bytes

    orig = agent._stage1

    def stage1_and_mark(*a, **k):
        best = orig(*a, **k)
        buf = io.BytesIO()
        torch.save({n: t.detach().clone() for n, t in agent.model.state_dict().items()}, buf)
        atomic_write_bytes(dirs["checkpoints"] / "stage1_done.pt", buf.getvalue())
        return best

    agent._stage1 = stage1_and_mark
    try:
        agent.fit(dataset=data, val_dataset=val, skip_stage1=skip_stage1, **fit_kw)
    finally:
        del agent._stage1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
