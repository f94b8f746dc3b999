"""``ni4c-certify``: certify the region of attraction of a saved model (prints and writes JSON).

Example::

    ni4c-certify --model runs/lqr --method lqr --env VehiclePath-v0 --mode sampled --n 20000
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

__all__ = ["main", "load_model", "parse_kwargs"]


def parse_kwargs(items: list[str]) -> dict[str, Any]:
    """``["n=3", "damping=0.1"]`` -> ``{"n": 3, "damping": 0.1}`` (JSON values, else strings)."""
    out: dict[str, Any] = {}
    for item in items:
        for part in item.split(","):
            if not part:
                continue
            if "=" not in part:
                raise SystemExit(f"--env-kwargs expects k=v, got {part!r}")
            k, v = part.split("=", 1)
            try:
                out[k.strip()] = json.loads(v)
            except json.JSONDecodeError:
                out[k.strip()] = v
    return out


def load_model(method: str, model_dir: str, env: Any, trust_pickle: bool = False) -> Any:
    """Load a saved ``lqr``/``ppo``/``ni4c`` (or registered) model for ``env``."""
    from ni4c_learn.judge.methods import get_method

    cls = get_method(method)
    if method.lower() == "ppo":
        return cls.load(model_dir, env, trust_pickle=trust_pickle)
    return cls.load(model_dir, env)


def _int_at_least(low: int) -> Any:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}")
        return value
    return parse


def _real(text: str, what: str, ok: Any) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and ok(value)):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def _probability(text: str) -> float:
    return _real(text, "a number in (0, 1)", lambda v: 0 < v < 1)


def _nonnegative(text: str) -> float:
    return _real(text, "a finite number >= 0", lambda v: v >= 0)


def _positive(text: str) -> float:
    return _real(text, "a finite number > 0", lambda v: v > 0)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ni4c-certify", description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, help="folder a method's save() wrote")
    p.add_argument("--method", required=True, help="lqr, ppo, ni4c (or a registered method)")
    p.add_argument("--env", required=True, help="gym id, e.g. NLinkPendulum-v0")
    p.add_argument("--env-kwargs", nargs="*", default=[], help="k=v pairs (JSON values)")
    p.add_argument("--mode", choices=("sampled", "grid"), default="sampled")
    p.add_argument("--condition", choices=("discrete", "continuous"), default="discrete")
    p.add_argument("--n", type=_int_at_least(1), default=20_000,
                   help="final-check points (sampled), >= 1")
    p.add_argument("--beta", type=_probability, default=1e-3, help="1 - confidence (sampled)")
    p.add_argument("--gamma", type=_nonnegative, default=0.01, help="decrease margin per second")
    p.add_argument("--lipschitz", type=_positive, default=None, help="L of the decrease (grid)")
    p.add_argument("--grid-spacing", type=_positive, default=None, help="cell spacing (grid)")
    p.add_argument("--avoid-saturation", action="store_true")
    p.add_argument("--seed", type=_int_at_least(0), default=0)
    p.add_argument("--trust-pickle", action="store_true", help="allow PPO's pickled zip")
    p.add_argument("--out", default=None, help="JSON path (default MODEL/certificate.json)")
    return p


def _plant_of_folder(model_dir: Path, method: str) -> tuple[Path, str] | None:
    """``(file, system name)`` a saved model records its plant by (``lqr.json``/``ppo.json``'s
    ``system``, an NI4C ``config.json``'s ``system.name``), or None when it records none."""
    for path in (model_dir / f"{method.lower()}.json", model_dir / "config.json"):
        try:
            meta = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        rec = meta.get("system") if isinstance(meta, dict) else None
        name = rec.get("name") if isinstance(rec, dict) else rec
        if isinstance(name, str):
            return path, name
    return None


def _fail(text: str) -> int:
    """Print ``text`` as one line (a multi-line exception message joined) and return 2."""
    print("ni4c-certify: " + " ".join(s.strip() for s in str(text).splitlines()),
          file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ni4c-certify``; returns the exit status (2 for usage errors: bad
    arguments, a missing or foreign model folder, an unknown method or env)."""
    a = _parser().parse_args(argv)

    import gymnasium as gym

    import ni4c_envs  # noqa: F401  (registers the plants)
    from ni4c_envs.env import control_env
    from ni4c_learn.io import atomic_write_json
    from ni4c_learn.judge.certify import certify_roa
    from ni4c_learn.judge.methods import get_method

    try:
        get_method(a.method)
    except (ValueError, ImportError) as exc:
        return _fail(f"--method {a.method}: {exc}")
    try:
        env_kwargs = parse_kwargs(a.env_kwargs)
    except SystemExit as exc:  # a k=v pair without "="
        return _fail(str(exc))
    try:
        env = gym.make(a.env, **env_kwargs)
        system = control_env(env)[1]
    except Exception as exc:  # noqa: BLE001 - a bad id or env kwarg is a usage error
        return _fail(f"--env {a.env} {env_kwargs}: {type(exc).__name__}: {exc}")
    model_dir = Path(a.model)
    if not model_dir.is_dir():
        return _fail(f"--model {model_dir}: no such folder (expected the folder a method's "
                     "save() wrote)")
    recorded = _plant_of_folder(model_dir, a.method)
    if recorded is not None and recorded[1] != system.name:
        return _fail(f"--model {model_dir}: {recorded[0].name} records a model of "
                     f"{recorded[1]!r}, but --env {a.env} {env_kwargs} is {system.name!r}")
    try:
        model = load_model(a.method, a.model, env, a.trust_pickle)
    except Exception as exc:  # noqa: BLE001 - any unreadable or foreign folder is a usage error
        return _fail(f"--model {model_dir}: cannot load a {a.method} model for --env {a.env}: "
                     f"{type(exc).__name__}: {exc}")
    try:
        cert = certify_roa(env, model, mode=a.mode, condition=a.condition, n=a.n, beta=a.beta,
                           gamma=a.gamma, lipschitz=a.lipschitz, grid_spacing=a.grid_spacing,
                           avoid_saturation=a.avoid_saturation, seed=a.seed)
    except ValueError as exc:
        return _fail(str(exc))
    out = cert.to_dict()
    out.update(env=a.env, env_kwargs=env_kwargs, method=a.method, model=a.model)
    path = Path(a.out) if a.out else model_dir / "certificate.json"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, out)
    except OSError as exc:
        return _fail(f"--out {path}: cannot write the certificate: {exc}")
    print(json.dumps({k: out[k] for k in ("c", "fraction", "fraction_ci95", "mode",
                                          "statement", "plant_queries")}, indent=2))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
