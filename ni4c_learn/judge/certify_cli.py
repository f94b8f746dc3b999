"""``ni4c-certify``: certify the region of attraction of a saved model (prints and writes JSON).

Example::

    ni4c-certify --model runs/lqr --method lqr --env VehiclePath-v0 --mode sampled --n 20000
"""

from __future__ import annotations

import argparse
import json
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ni4c-certify", description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, help="folder a method's save() wrote")
    p.add_argument("--method", required=True, help="lqr, ppo, ni4c (or a registered method)")
    p.add_argument("--env", required=True, help="gym id, e.g. NLinkPendulum-v0")
    p.add_argument("--env-kwargs", nargs="*", default=[], help="k=v pairs (JSON values)")
    p.add_argument("--mode", choices=("sampled", "grid"), default="sampled")
    p.add_argument("--condition", choices=("discrete", "continuous"), default="discrete")
    p.add_argument("--n", type=int, default=20_000, help="final-check points (sampled)")
    p.add_argument("--beta", type=float, default=1e-3, help="1 - confidence (sampled)")
    p.add_argument("--gamma", type=float, default=0.01, help="decrease margin per second")
    p.add_argument("--lipschitz", type=float, default=None, help="L of the decrease (grid)")
    p.add_argument("--grid-spacing", type=float, default=None, help="cell spacing (grid)")
    p.add_argument("--avoid-saturation", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trust-pickle", action="store_true", help="allow PPO's pickled zip")
    p.add_argument("--out", default=None, help="JSON path (default MODEL/certificate.json)")
    a = p.parse_args(argv)

    import gymnasium as gym

    import ni4c_envs  # noqa: F401  (registers the plants)
    from ni4c_learn.io import atomic_write_json
    from ni4c_learn.judge.certify import certify_roa

    env = gym.make(a.env, **parse_kwargs(a.env_kwargs))
    model = load_model(a.method, a.model, env, a.trust_pickle)
    try:
        cert = certify_roa(env, model, mode=a.mode, condition=a.condition, n=a.n, beta=a.beta,
                           gamma=a.gamma, lipschitz=a.lipschitz, grid_spacing=a.grid_spacing,
                           avoid_saturation=a.avoid_saturation, seed=a.seed)
    except ValueError as exc:
        print(f"ni4c-certify: {exc}", file=sys.stderr)
        return 2
    out = cert.to_dict()
    out.update(env=a.env, env_kwargs=parse_kwargs(a.env_kwargs), method=a.method, model=a.model)
    path = Path(a.out) if a.out else Path(a.model) / "certificate.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, out)
    print(json.dumps({k: out[k] for k in ("c", "fraction", "fraction_ci95", "mode",
                                          "statement", "plant_queries")}, indent=2))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
