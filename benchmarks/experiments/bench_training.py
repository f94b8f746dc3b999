"""Training speed of NI4C: hand-written gradients vs autograd vs autograd on stacked seeds.

Paper config by default: 2-link pendulum, 10K train / 5K validation samples, 300 epochs per
stage, batch 32, Adam lr 1e-3 × 0.99 per epoch, one torch thread. Three paths, in one run, on the
same data (seed 0's), each in its own fresh process so they do not share warm caches or threads:

* ``hand-written``: the trainer as it was before the autograd refactor (commit ``LEGACY_REV``:
  hand-derived backward passes in TorchScript, a fused flat Adam through a private torch API),
  extracted from git into a temporary folder and imported from there;
* ``autograd``: today's `NI4C.fit` (losses written once, ``loss.backward()``,
  ``torch.optim.Adam(fused=True)``);
* ``autograd-stacked``: the same two losses for ``--stack`` seeds (default 3) at once, the
  models stacked with ``torch.func.stack_module_state`` and the per-seed losses mapped with
  ``torch.func.vmap`` (per seed = total / K).

A fourth path, ``default``, times what a user runs: the shipped default learner
(``NI4C(env)``, preset ``"seeded"``) fitting at the paper budget (10K / 5K samples it collects
itself, its own epochs and batches) on each plant of ``--default-envs``, split into data +
stage 1, the design choice on the learned model, stage 2, the final policy comparison, the
swing stage (if on) and the safety filter's choice (`ni4c_learn.shield`); the
issue's aim is ≤ 120 s per fit on one core. ``--epochs`` does not apply to it.

Reports wall and process-CPU seconds per seed, µs per optimiser step and the best validation
losses; writes ``benchmarks/results/training.json`` (atomic). Not a test; ``--epochs`` shortens
the run (the per-step figures are what compare).

Usage::

    python -m benchmarks.experiments.bench_training [--epochs 300] [--n-train 10000] [--n-val 5000]
                                        [--stack 3] [--paths hand-written,autograd,...]
                                        [--default-envs NLinkPendulum-v0:n=2,CartPole-NI4C-v0]
                                        [--default-options swing_steps=0 ...]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "results" / "training.json"
REPO = Path(__file__).resolve().parents[2]
LEGACY_REV = "0300ddc"  # the last commit with the hand-written training steps
PATHS = ("hand-written", "autograd", "autograd-stacked")
ALL_PATHS = (*PATHS, "default")
DEFAULT_ENVS = ("NLinkPendulum-v0:n=2,NLinkPendulum-v0:n=3,CartPole-NI4C-v0,VehiclePath-v0,"
                "NLinkPendulumTrack-v0")
# the configuration the legacy trainer ran by default: the near-x_eq preset, paper batches
SAME_AS_LEGACY = {"preset": "near-eq", "batch_size": 32}


def _data(n_train: int, n_val: int, seed: int):
    import gymnasium as gym

    import ni4c_envs  # noqa: F401
    from ni4c_learn.data import collect

    env = gym.make("NLinkPendulum-v0", n=2)
    return env, collect(env, n_train, seed=seed), collect(env, n_val, seed=seed + 1)


def _timed(fn) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    extra = fn() or {}
    return {"seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0, **extra}


def run_hand_written(args) -> dict:
    """The legacy trainer (manual backward) from git, in this process."""
    import ni4c_learn
    from ni4c_learn import NI4C  # the legacy package: PYTHONPATH points at its extraction

    if not hasattr(ni4c_learn, "NI4CConfig"):
        raise RuntimeError(f"expected the legacy ni4c_learn, imported {ni4c_learn.__file__}")
    env, data, val = _data(args.n_train, args.n_val, 0)
    agent = NI4C(env, seed=0, progress=False)
    out = _timed(lambda: agent.fit(dataset=data, val_dataset=val, epochs=args.epochs) and None)
    c = agent.learning_curves
    return {**out, "stage1_best_val": min(c["stage1/val_loss"]),
            "stage2_best_val": min(c["stage2/val_loss"])}


def run_autograd(args) -> dict:
    from ni4c_learn import NI4C

    env, data, val = _data(args.n_train, args.n_val, 0)
    agent = NI4C(env, seed=0, **SAME_AS_LEGACY)
    out = _timed(lambda: agent.fit(dataset=data, val_dataset=val, epochs=args.epochs,
                                   quiet=True) and None)
    c = agent.learning_curves
    return {**out, "stage1_best_val": min(c["stage1/val_loss"]),
            "stage2_best_val": min(c["stage2/val_loss"])}


def run_stacked(args) -> dict:
    """K seeds' models trained as one: stacked parameters, vmapped losses, one Adam."""
    import copy

    import torch
    from torch.func import functional_call, stack_module_state, vmap

    from ni4c_learn import NI4C
    from ni4c_learn.model import (
        NI4CModel,
        compute_scales,
        stage1_loss,
        stage1_tensors,
        stage2_loss,
        stage2_tensors,
    )

    class LossOf(torch.nn.Module):
        """A module whose forward is a stage loss of its model (for `functional_call`)."""

        def __init__(self, model, make_loss):
            super().__init__()
            self.model, self.make_loss = model, make_loss

        def forward(self, *batch):
            return self.make_loss(self.model)(*batch)

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    k = int(args.stack)
    models, datas = [], []
    for s in range(k):
        env, data, val = _data(args.n_train, args.n_val, 2 * s)
        agent = NI4C(env, seed=s, **SAME_AS_LEGACY)
        cfg = agent.config
        opt_cfg = cfg.optim
        torch.manual_seed(s + 1)
        models.append(NI4CModel(agent.system, cfg, compute_scales(agent.system, data, cfg)))
        datas.append((data, val))
    best = {}

    def stage(name, make_loss, tensors, trained):
        wrapped = [LossOf(m, make_loss) for m in models]
        params, buffers = stack_module_state(wrapped)
        state = {**params, **buffers}
        train_names = [n for n in params if n.split(".")[1] in trained]
        for n in params:
            state[n] = params[n].detach().requires_grad_(n in train_names)
        template = copy.deepcopy(wrapped[0]).to("meta")
        pairs = list(zip(models, datas, strict=True))
        tr = [torch.stack(t) for t in zip(*[tensors(m, d) for m, (d, _) in pairs], strict=True)]
        va = [torch.stack(t) for t in zip(*[tensors(m, v) for m, (_, v) in pairs], strict=True)]
        vloss = vmap(lambda st, *batch: functional_call(template, st, batch))
        opt = torch.optim.Adam([state[n] for n in train_names], lr=opt_cfg.lr, fused=True)
        n_rows, bs = tr[0].shape[1], opt_cfg.batch_size
        gen = torch.Generator().manual_seed(0)
        best[name] = [float("inf")] * k
        for epoch in range(args.epochs):
            lr = max(opt_cfg.lr * opt_cfg.lr_decay**epoch, min(opt_cfg.lr_min, opt_cfg.lr))
            for group in opt.param_groups:
                group["lr"] = lr
            perm = torch.randperm(n_rows, generator=gen)
            for i in range(0, n_rows - bs + 1, bs):
                rows = perm[i:i + bs]
                loss = vloss(state, *(t[:, rows] for t in tr)).sum()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            with torch.no_grad():
                v = vloss(state, *va)
            best[name] = [min(a, float(b)) for a, b in zip(best[name], v, strict=True)]
        for i, m in enumerate(models):  # back into the per-seed models for stage 2
            with torch.no_grad():
                for n in train_names:
                    m.get_parameter(n.removeprefix("model.")).copy_(state[n][i])

    def run():
        stage("stage1", stage1_loss, stage1_tensors, {"g"})
        stage("stage2", stage2_loss, lambda m, d: stage2_tensors(m, d, cfg), {"p", "pi"})

    out = _timed(run)
    out["seconds"] /= k
    out["cpu_seconds"] /= k
    return {**out, "seeds": k, "stage1_best_val": best["stage1"][0],
            "stage2_best_val": best["stage2"][0]}


def _parse_env(spec: str) -> tuple[str, dict]:
    """``"Id:k=v:k=v"`` -> (id, kwargs); values as ``ni4c-train --env-kwargs`` reads them."""
    from benchmarks.cli_args import parse_kwargs

    env_id, *pairs = spec.split(":")
    try:
        return env_id, parse_kwargs(pairs, "--default-envs")
    except ValueError as err:
        raise ValueError(f"expected Id:key=value[:key=value...], got {spec!r}") from err


def run_default(args) -> dict:
    """The shipped default learner's whole paper-budget fit, per plant, split into phases."""
    return {spec: _fit_default(spec, args) for spec in args.default_envs.split(",")}


def _fit_default(spec: str, args) -> dict:
    import gymnasium as gym

    import ni4c_envs  # noqa: F401
    from benchmarks.cli_args import parse_kwargs
    from ni4c_learn import NI4C

    env_id, kwargs = _parse_env(spec)
    agent = NI4C(gym.make(env_id, **kwargs), seed=0,
                 **parse_kwargs(args.default_options, "--default-options"))
    ends: dict[str, float] = {}

    def mark(stage: str, _agent) -> None:
        ends[stage] = time.perf_counter()

    t0 = time.perf_counter()
    timed = _timed(lambda: agent.fit(args.n_train, args.n_val, quiet=True,
                                     on_stage_end=mark) and None)
    choice = agent.design_choice or {}
    search = float(choice.get("seconds", 0.0))
    final = float((choice.get("final") or {}).get("seconds", 0.0))
    swing = float((choice.get("swing") or {}).get("seconds", 0.0))
    shield = float((choice.get("safety_filter") or {}).get("seconds", 0.0))
    stage1 = ends["stage1"] - t0
    return {**timed, "plant_samples": agent.plant_samples, "phases": {
        "data_and_stage1": stage1 - search, "design_choice": search,
        "stage2": ends["stage2"] - t0 - stage1 - final - swing - shield,
        "final_comparison": final,
        **({"swing_stage": swing} if swing else {}),
        **({"safety_filter_choice": shield} if shield else {})}}


def _child(path: str, args: argparse.Namespace) -> dict:
    """Run one path in a fresh interpreter (the legacy one from a git extraction)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as tmp:
        if path == "hand-written":
            archive = subprocess.run(["git", "-C", str(REPO), "archive", LEGACY_REV, "ni4c_learn",
                                      "ni4c_envs"], check=True, capture_output=True).stdout
            subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
            env["PYTHONPATH"] = tmp
        argv = [sys.executable, "-m", "benchmarks.experiments.bench_training", "--child", path,
                "--epochs", str(args.epochs), "--n-train", str(args.n_train),
                "--n-val", str(args.n_val), "--stack", str(args.stack),
                "--default-envs", args.default_envs, "--default-options",
                *args.default_options]
        cwd = tmp if path == "hand-written" else str(REPO)
        if path == "hand-written":  # import `benchmarks` from the repo, the rest from tmp
            os.symlink(REPO / "benchmarks", Path(tmp) / "benchmarks")
        res = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{path} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--epochs", type=int, default=300)
    p.add_argument("--n-train", type=int, default=10_000)
    p.add_argument("--n-val", type=int, default=5_000)
    p.add_argument("--stack", type=int, default=3)
    p.add_argument("--paths", default=",".join(ALL_PATHS))
    p.add_argument("--default-envs", default=DEFAULT_ENVS,
                   help="plants of the default path: Id[:key=value...], comma-separated")
    p.add_argument("--default-options", nargs="*", default=[], metavar="KEY=VALUE",
                   help="NI4C options of the default path's fits (e.g. swing_steps=0)")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    if args.child:
        import torch

        torch.set_num_threads(1)
        fn = {"hand-written": run_hand_written, "autograd": run_autograd,
              "autograd-stacked": run_stacked, "default": run_default}[args.child]
        print(json.dumps(fn(args)))
        return 0
    from benchmarks import store
    from ni4c_learn.io import atomic_write_json

    steps = 2 * args.epochs * (args.n_train // 32)
    results = {"config": {"env": "NLinkPendulum-v0", "n": 2, "n_train": args.n_train,
                          "n_val": args.n_val, "epochs": args.epochs, "batch_size": 32,
                          "legacy_rev": LEGACY_REV, "steps_per_seed": steps},
               "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                           "load_avg": os.getloadavg()}}
    paths = args.paths.split(",")
    unknown = sorted(set(paths) - set(ALL_PATHS))
    if unknown:
        p.error(f"unknown --paths {unknown}; expected some of {list(ALL_PATHS)}")
    for path in paths:
        r = _child(path, args)
        if path == "default":
            results[path] = r
            for spec, fit in r.items():
                phases = "  ".join(f"{k} {v:.1f}" for k, v in fit["phases"].items())
                print(f"default {spec:28s} {fit['seconds']:7.1f} s wall {fit['cpu_seconds']:7.1f}"
                      f" s CPU  ({phases})", flush=True)
            continue
        r["us_per_step"] = 1e6 * r["seconds"] / steps
        r["cpu_us_per_step"] = 1e6 * r["cpu_seconds"] / steps
        results[path] = r
        print(f"{path:17s} {r['seconds']:8.1f} s/seed wall {r['cpu_seconds']:8.1f} s/seed CPU "
              f"{r['cpu_us_per_step']:7.0f} µs/step  best val {r['stage1_best_val']:.3g} / "
              f"{r['stage2_best_val']:.3g}", flush=True)
    legacy = [q for q in PATHS if q in results]
    fastest = min((results[q]["cpu_seconds"] for q in legacy), default=None)
    for q in legacy:
        results[q]["cpu_ratio_to_fastest"] = results[q]["cpu_seconds"] / fastest
    results["machine"]["load_avg_end"] = os.getloadavg()
    new = {q: results[q] for q in paths}
    out = Path(args.out)
    earlier = store.read_record(out) or {}
    if "default" in new:
        config = {"n_train": args.n_train, "n_val": args.n_val, "preset": "default", "threads": 1,
                  **({"options": args.default_options} if args.default_options else {})}
        fits = new["default"]
        if earlier.get("default", {}).get("config") == config:  # plants not rerun are kept
            fits = {**earlier["default"].get("fits", {}), **fits}
        new["default"] = {"config": config, "machine": results["machine"], "fits": fits}
    if legacy:  # the shared config and machine describe the three training paths
        new["config"], new["machine"] = results["config"], results["machine"]
    atomic_write_json(out, {**earlier, **new})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
