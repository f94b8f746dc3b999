"""``ni4c-train``: train NI4C on a registered ni4c environment from the command line.

Example::

    ni4c-train --env NLinkPendulum-v0 --env-kwargs n=3 --epochs 300 --seed 0 --out runs/3link

writes ``OUT/model/`` (``model.pt`` + ``config.json``), ``OUT/config.json`` (the resolved
configuration), ``OUT/dataset/train.npz|json`` and ``val.npz|json``, ``OUT/tb/`` (TensorBoard),
``OUT/checkpoints/`` (best weights during training) and prints where they are.

``--resume`` reuses OUT's dataset and, when stage 1 finished earlier, its weights, counts and
curves (stage 2 is retrained); it first compares OUT's resolved configuration with the request
and refuses, naming the differences, when they disagree. A resumed run ends with the same weights
as an uninterrupted one.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import sys
from pathlib import Path
from typing import Any

__all__ = ["main", "parse_kwargs", "parse_value", "split_top_level"]


def split_top_level(text: str) -> list[str]:
    """Split ``a=1,b=(1, 2)`` on the commas outside brackets and quotes."""
    parts, depth, cur, quote = [], 0, [], None
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "'\"":
            quote = ch
        elif ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    if cur:
        parts.append("".join(cur))
    return [p for p in (s.strip() for s in parts) if p]


def parse_value(text: str) -> Any:
    """A Python literal (nested ones included), or the text itself when it is none."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_kwargs(items: list[str] | None, what: str = "KEY=VALUE") -> dict[str, Any]:
    """``["n=3", "x0=(1, 2),name=a"]`` -> ``{"n": 3, "x0": (1, 2), "name": "a"}``.

    Values are Python literals (nested ones included), anything else is a string; keys must be
    identifiers."""
    out: dict[str, Any] = {}
    for item in items or []:
        for part in split_top_level(item):
            if "=" not in part:
                raise ValueError(f"{what} expects KEY=VALUE, got {part!r}")
            key, val = (s.strip() for s in part.split("=", 1))
            if not key.isidentifier():
                raise ValueError(f"{what} key must be an identifier, got {key!r}")
            out[key] = parse_value(val)
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ni4c-train", description=__doc__.split("\n")[0])
    p.add_argument("--env", required=True, help="registered env id, e.g. NLinkPendulum-v0")
    p.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY=VALUE",
                   help="keyword arguments of the env, e.g. n=3")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=_nonnegative_int, default=0)
    p.add_argument("--preset", default=None, help="NI4C preset (default: NI4C's default)")
    p.add_argument("--n-train", type=_positive_int, default=10_000)
    p.add_argument("--n-val", type=_positive_int, default=5_000)
    p.add_argument("--epochs", type=_positive_int, default=300)
    p.add_argument("--batch-size", type=_positive_int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--lr-decay", type=float, default=0.99)
    p.add_argument("--data", choices=["derivatives", "transitions"], default="derivatives")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="other NI4C options, e.g. dropout=0.2 weighting='none'")
    p.add_argument("--resume", action="store_true",
                   help="reuse OUT's dataset and finished stage 1 instead of starting over")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="tqdm progress bars (default: only on a terminal)")
    return p


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text}")
    return v


def _nonnegative_int(text: str) -> int:
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text}")
    return v


def _resolved(args: argparse.Namespace, env_kwargs: dict, options: dict) -> dict[str, Any]:
    return {"env": args.env, "env_kwargs": env_kwargs, "seed": args.seed, "preset": args.preset,
            "n_train": args.n_train, "n_val": args.n_val, "options": options}


def _differences(saved: dict[str, Any], want: dict[str, Any]) -> list[str]:
    return [f"{k}: saved {saved.get(k)!r}, requested {want[k]!r}"
            for k in want if saved.get(k) != want[k]]


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ni4c-train``; returns the exit status (2 for usage errors)."""
    args = _parser().parse_args(argv)
    try:
        env_kwargs = parse_kwargs(args.env_kwargs, "--env-kwargs")
        options = parse_kwargs(args.set, "--set")
    except ValueError as exc:
        print(f"ni4c-train: {exc}", file=sys.stderr)
        return 2
    options.update(data=args.data, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                   lr_decay=args.lr_decay)
    import gymnasium as gym

    import ni4c_envs  # noqa: F401  (registers the ids)
    from ni4c_learn.agent import NI4C
    from ni4c_learn.data import Dataset
    from ni4c_learn.io import atomic_write_json, to_jsonable
    from ni4c_learn.training import save_state

    try:
        env = gym.make(args.env, **env_kwargs)
        agent = NI4C(env, seed=args.seed, preset=args.preset, **options)
    except Exception as exc:  # noqa: BLE001 - a bad id, env kwarg or option is a usage error
        print(f"ni4c-train: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    dirs = {k: out / k for k in ("model", "dataset", "tb", "checkpoints")}
    resolved = to_jsonable(_resolved(args, env_kwargs, options))
    train_p, val_p = dirs["dataset"] / "train.npz", dirs["dataset"] / "val.npz"
    marker = dirs["checkpoints"] / "stage1_done.pt"
    data = val = None
    skip_stage1 = False
    if args.resume and (out / "config.json").exists():
        saved = json.loads((out / "config.json").read_text()).get("resolved", {})
        diff = _differences(saved, resolved)
        if diff:
            print(f"ni4c-train: cannot resume {out}: it was made with other settings ("
                  + "; ".join(diff) + "); use another --out or drop --resume", file=sys.stderr)
            return 2
        if train_p.exists() and val_p.exists():
            data, val = Dataset.load(train_p), Dataset.load(val_p)
            agent.samples_used = sum(int(d.meta.get("queries", 0)) + int(d.meta.get("env_steps", 0))
                                     for d in (data, val))
            print(f"resumed dataset from {dirs['dataset']}")
        if data is not None and marker.exists():
            _resume_stage1(agent, data, marker)
            skip_stage1 = True
            print(f"resumed stage 1 from {marker}")
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    if data is None:
        import numpy as np

        ss = np.random.SeedSequence(args.seed).spawn(2)
        data = agent.collect_data(args.n_train, int(ss[0].generate_state(1)[0]))
        val = agent.collect_data(args.n_val, int(ss[1].generate_state(1)[0]))
        data.save(train_p)
        val.save(val_p)
    atomic_write_json(out / "config.json", {
        "resolved": resolved,
        **resolved,
        "options": to_jsonable(agent.config.flat()),
    })

    def mark(stage: str, ag: NI4C) -> None:
        if stage == "stage1":  # what --resume picks up: weights, counts and curves
            save_state(ag.model, marker)
            atomic_write_json(marker.with_suffix(".json"), to_jsonable({
                "learning_curves": ag.learning_curves, "samples_used": int(ag.samples_used),
                "gain_r": ag.fitted_.gain_r, "gain_q": ag.fitted_.gain_q,
                "design_choice": ag.fitted_.design_choice}))

    try:
        agent.fit(dataset=data, val_dataset=val, skip_stage1=skip_stage1, log_dir=dirs["tb"],
                  checkpoint_dir=dirs["checkpoints"], progress=args.progress, on_stage_end=mark)
    except KeyboardInterrupt:
        done = "the dataset and stage 1" if marker.exists() else "the dataset"
        print(f"\nni4c-train: interrupted; {done} are kept in {out}: rerun the same command "
              "with --resume to continue", file=sys.stderr)
        return 130
    agent.save(dirs["model"])
    curves = agent.learning_curves
    print(json.dumps({k: c[-1] for k, c in curves.items() if c}, indent=None))
    print(f"model:       {dirs['model']}")
    print(f"config:      {out / 'config.json'}")
    print(f"dataset:     {dirs['dataset']}")
    print(f"tensorboard: {dirs['tb']}  (tensorboard --logdir {dirs['tb']})")
    print(f"samples used {agent.samples_used}, fit {agent.fit_seconds:.1f} s")
    return 0


def _resume_stage1(agent, data, marker: Path) -> None:
    """Rebuild the model as the interrupted run did and load its stage-1 weights and records."""
    import torch

    info = marker.with_suffix(".json")
    rec = json.loads(info.read_text()) if info.exists() else {}
    state = torch.load(marker, map_location="cpu", weights_only=True)
    agent.restore_stage1(data, state, rec)


def exit_with(status: int) -> None:
    """End a console script with ``status``. An interrupted run (130) leaves through
    ``os._exit`` after flushing: CPython marks a `KeyboardInterrupt` as unhandled when it passed
    through an ``exec`` of a string (scipy's imports run some) even if the script caught it, and
    would then end the process by SIGINT instead of the documented 130."""
    if status == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    sys.exit(status)


def cli() -> None:
    """The ``ni4c-train`` console script: exit with `main`'s status (`exit_with`)."""
    exit_with(main())


if __name__ == "__main__":  # pragma: no cover
    cli()
