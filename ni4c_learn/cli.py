"""``ni4c-train``: train NI4C on a registered ni4c environment from the command line.

Example::

    ni4c-train --env NLinkPendulum-v0 --env-kwargs n=3 --epochs 300 --seed 0 --out runs/3link

writes ``OUT/model/`` (``model.pt`` + ``config.json``), ``OUT/config.json`` (the resolved
configuration), ``OUT/dataset/train.npz|json`` and ``val.npz|json``, ``OUT/tb/`` (TensorBoard),
``OUT/checkpoints/`` (best weights during training) and prints where they are.

``--resume`` reuses OUT's dataset and, when stage 1 finished earlier, its weights, counts and
curves (stage 2 is retrained); it first compares OUT's resolved configuration with the request
and refuses, naming the differences, when they disagree. A resumed run ends with the same weights
as an uninterrupted one. OUT's files must be the ones the run wrote: ``OUT/config.json`` records
the dataset's plant, dimensions and sha256 and ``checkpoints/stage1_done.json`` the stage-1
weights' sha256; a file that is unreadable, of another plant or shape, or changed since is
refused with one line naming it (exit 2).
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any

__all__ = ["Refusal", "check_dataset", "dataset_record", "main", "parse_kwargs",
           "parse_value", "split_top_level"]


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
    p.add_argument("--epochs", type=_positive_int, default=None,
                   help="epochs per stage (default: the preset's)")
    p.add_argument("--batch-size", type=_positive_int, default=None,
                   help="mini-batch size (default: the preset's)")
    p.add_argument("--lr", type=float, default=None, help="Adam's rate (default: the preset's)")
    p.add_argument("--lr-decay", type=float, default=None,
                   help="per-epoch factor of the rate (default: the preset's)")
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


class Refusal(Exception):
    """``--resume`` (or ``--out``) cannot go on; the message names the file and what was wrong."""


def _sha256(path: Path) -> str:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        raise Refusal(f"{path}: cannot be read ({type(exc).__name__}: {exc})") from exc


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # UnicodeDecodeError and JSONDecodeError included
        raise Refusal(f"{path}: {what} is not readable JSON ({type(exc).__name__}: {exc})") from exc


def dataset_record(path: Path, data: Any, plant: dict[str, Any]) -> dict[str, Any]:
    """What a run records of a dataset file it wrote: its plant (env id, kwargs, system name),
    dimensions, size and the file's sha256; `check_dataset` compares a resumed file with it."""
    return {"file": path.name, "sha256": _sha256(path),
            "meta_sha256": _sha256(path.with_suffix(".json")), "n": len(data),
            "state_dim": int(data.x.shape[1]), "action_dim": int(data.u.shape[1]),
            "plant": plant}


def check_dataset(path: Path, record: Any, plant: dict[str, Any], system: Any) -> Any:
    """Load ``path`` for ``--resume`` and return it, or raise `Refusal`: an unreadable file, a
    dataset of another plant (its ``.json``) or of other dimensions, or a file that differs from
    the one the run wrote (its sha256 in ``record``)."""
    from ni4c_learn.data import Dataset

    if not isinstance(record, dict) or not isinstance(record.get("sha256"), str):
        raise Refusal(f"{path}: the run's config.json holds no record of this dataset (expected "
                      "one written by ni4c-train with its sha256)")
    try:
        data = Dataset.load(path)
    except (OSError, ValueError) as exc:
        raise Refusal(f"{path}: not a readable dataset ({type(exc).__name__}: {exc})") from exc
    meta = data.meta if isinstance(data.meta, dict) else {}
    got = {k: meta.get(k) for k in plant}
    if got != plant:
        raise Refusal(f"{path.with_suffix('.json')}: a dataset of the plant {got}, expected this "
                      f"run's {plant}")
    nx, nu = system.state_dim, system.action_dim
    if data.x.ndim != 2 or data.u.ndim != 2 or data.x.shape[1] != nx or data.u.shape[1] != nu:
        raise Refusal(f"{path}: x of shape {data.x.shape} and u of shape {data.u.shape}, expected "
                      f"(N, {nx}) and (N, {nu}) for {system.name}")
    if _sha256(path) != record["sha256"] or len(data) != record.get("n"):
        raise Refusal(f"{path}: differs from the dataset this run wrote ({len(data)} samples, "
                      f"expected {record.get('n')}; sha256 other than the one in config.json): it "
                      "was changed or replaced")
    if _sha256(path.with_suffix(".json")) != record.get("meta_sha256"):
        raise Refusal(f"{path.with_suffix('.json')}: differs from the dataset metadata this run "
                      "wrote (sha256 other than the one in config.json): it was changed")
    return data


def _check_stage1_record(info: Path, rec: Any, marker: Path) -> None:
    """``stage1_done.json`` must be the record ni4c-train wrote beside ``marker``."""
    if not isinstance(rec, dict) or not isinstance(rec.get("weights_sha256"), str):
        raise Refusal(f"{info}: expected a JSON object with the stage-1 weights' sha256 "
                      "(written by ni4c-train)")

    def number(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    curves = rec.get("learning_curves", {})
    if not (isinstance(curves, dict) and all(
            isinstance(c, list) and all(v is None or number(v) for v in c)
            for c in curves.values())):
        raise Refusal(f"{info}: learning_curves must be an object of lists of numbers, got "
                      f"{curves!r:.80}")
    for key in ("gain_r", "samples_used"):
        if rec.get(key) is not None and not number(rec[key]):
            raise Refusal(f"{info}: {key} must be a number, got {rec[key]!r:.80}")
    gq, dc = rec.get("gain_q"), rec.get("design_choice")
    if gq is not None and not (isinstance(gq, list) and all(number(w) for w in gq)):
        raise Refusal(f"{info}: gain_q must be a list of numbers, got {gq!r:.80}")
    if dc is not None and not isinstance(dc, dict):
        raise Refusal(f"{info}: design_choice must be an object, got {dc!r:.80}")
    if _sha256(marker) != rec["weights_sha256"]:
        raise Refusal(f"{marker}: differs from the stage-1 weights this run saved (sha256 in "
                      f"{info.name}): it was changed or replaced")


def _fail(text: str) -> int:
    """Print ``text`` as one line (a multi-line exception message joined) and return 2."""
    print("ni4c-train: " + " ".join(s.strip() for s in str(text).splitlines()), file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ni4c-train``; returns the exit status (2 for usage errors and refused
    resumes)."""
    args = _parser().parse_args(argv)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        return _fail(f"--out {out}: is a file, expected a folder (a new one, or a run's folder "
                     "with --resume)")
    try:
        env_kwargs = parse_kwargs(args.env_kwargs, "--env-kwargs")
        options = parse_kwargs(args.set, "--set")
    except ValueError as exc:
        return _fail(str(exc))
    flags = dict(data=args.data, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                 lr_decay=args.lr_decay)
    options.update({k: v for k, v in flags.items() if v is not None})  # else the preset's
    import gymnasium as gym

    import ni4c_envs  # noqa: F401  (registers the ids)
    from ni4c_learn.agent import NI4C
    from ni4c_learn.data import env_meta
    from ni4c_learn.io import atomic_write_json, to_jsonable
    from ni4c_learn.training import save_state

    try:
        env = gym.make(args.env, **env_kwargs)
        agent = NI4C(env, seed=args.seed, preset=args.preset, **options)
    except Exception as exc:  # noqa: BLE001 - a bad id, env kwarg or option is a usage error
        return _fail(f"{type(exc).__name__}: {exc}")
    dirs = {k: out / k for k in ("model", "dataset", "tb", "checkpoints")}
    resolved = to_jsonable(_resolved(args, env_kwargs, options))
    train_p, val_p = dirs["dataset"] / "train.npz", dirs["dataset"] / "val.npz"
    marker = dirs["checkpoints"] / "stage1_done.pt"
    info = marker.with_suffix(".json")
    plant = env_meta(env, agent.system)
    data = val = None
    records: dict[str, Any] = {}
    skip_stage1 = False
    if args.resume and (out / "config.json").exists():
        try:
            data, val, records, skip_stage1 = _resume(agent, out, resolved, plant,
                                                      (train_p, val_p, marker))
        except Refusal as exc:
            return _fail(f"cannot resume {out}: {exc}; use another --out or drop --resume")
    try:
        for d in dirs.values():
            d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _fail(f"--out {out}: cannot make the run's folders ({type(exc).__name__}: {exc})")
    if data is None:
        import numpy as np

        ss = np.random.SeedSequence(args.seed).spawn(2)
        data = agent.collect_data(args.n_train, int(ss[0].generate_state(1)[0]))
        val = agent.collect_data(args.n_val, int(ss[1].generate_state(1)[0]))
        data.save(train_p)
        val.save(val_p)
        records = {"train": dataset_record(train_p, data, plant),
                   "val": dataset_record(val_p, val, plant)}
    atomic_write_json(out / "config.json", {
        "resolved": resolved,
        **resolved,
        "options": to_jsonable(agent.config.flat()),
        "dataset": records,
    })

    def mark(stage: str, ag: NI4C) -> None:
        if stage == "stage1":  # what --resume picks up: weights, counts and curves
            save_state(ag.model, marker)
            atomic_write_json(info, to_jsonable({
                "learning_curves": ag.learning_curves, "samples_used": int(ag.samples_used),
                "gain_r": ag.fitted_.gain_r, "gain_q": ag.fitted_.gain_q,
                "design_choice": ag.fitted_.design_choice,
                "weights_sha256": _sha256(marker)}))

    try:
        agent.fit(dataset=data, val_dataset=val, skip_stage1=skip_stage1, log_dir=dirs["tb"],
                  checkpoint_dir=dirs["checkpoints"], progress=args.progress, on_stage_end=mark)
    except KeyboardInterrupt:
        done = "the dataset and stage 1" if info.exists() else "the dataset"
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


def _resume(agent, out: Path, resolved: dict[str, Any], plant: dict[str, Any],
            paths: tuple[Path, Path, Path]) -> tuple[Any, Any, dict[str, Any], bool]:
    """What ``--resume`` takes from OUT: ``(train, val, their records, stage 1 done)``; the
    datasets are None when OUT has none (the run collects them again). Raises `Refusal` for
    other settings, or a file that is unreadable, foreign or changed since the run wrote it."""
    cfg_path = out / "config.json"
    cfg = _read_json(cfg_path, "the run's configuration")
    if not isinstance(cfg, dict) or not isinstance(cfg.get("resolved"), dict):
        raise Refusal(f"{cfg_path}: expected a JSON object with a 'resolved' object (written by "
                      f"ni4c-train), got {type(cfg).__name__}")
    diff = _differences(cfg["resolved"], resolved)
    if diff:
        raise Refusal("it was made with other settings (" + "; ".join(diff) + ")")
    train_p, val_p, marker = paths
    if not (train_p.exists() and val_p.exists()):
        return None, None, {}, False
    records = cfg.get("dataset")
    if not isinstance(records, dict):
        raise Refusal(f"{cfg_path}: holds no record of the dataset (expected a 'dataset' object "
                      "written by ni4c-train)")
    system = agent.system
    data = check_dataset(train_p, records.get("train"), plant, system)
    val = check_dataset(val_p, records.get("val"), plant, system)
    agent.count_samples(data, val)
    print(f"resumed dataset from {train_p.parent}")
    info = marker.with_suffix(".json")
    if not (marker.exists() and info.exists()):  # stage 1 did not finish: it runs again
        return data, val, records, False
    _resume_stage1(agent, data, marker, info)
    print(f"resumed stage 1 from {marker}")
    return data, val, records, True


def _resume_stage1(agent, data, marker: Path, info: Path) -> None:
    """Rebuild the model as the interrupted run did and load its stage-1 weights and records
    (`Refusal` for a record or weights file that is not the run's own or does not fit)."""
    import torch

    rec = _read_json(info, "the stage-1 record")
    _check_stage1_record(info, rec, marker)
    try:
        state = torch.load(marker, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - pickle, zip and torch errors alike
        raise Refusal(f"{marker}: not a readable stage-1 checkpoint ({type(exc).__name__}: "
                      f"{str(exc)[:300]})") from exc
    try:
        agent.restore_stage1(data, state, rec)
    except (RuntimeError, ValueError, TypeError, KeyError, AttributeError) as exc:
        raise Refusal(f"{marker}: the stage-1 weights do not fit this run's model "
                      f"({type(exc).__name__}: {str(exc)[:300]})") from exc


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
