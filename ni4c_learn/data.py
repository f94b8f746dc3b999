"""NI4C datasets from the black-box API (paper sec. III-A, IV-A), with npz + JSON storage.

Two sources:

* ``"derivatives"`` (the paper): states x uniform in the sampling box and inputs u uniform in the
  action box; the black box is queried for ``f(x, u)`` (``env.unwrapped.f``) and ``f(x, 0)``
  (`ZeroInputQuery.f0`). Two queries per sample.
* ``"transitions"``: derivatives are never queried. From each x the plant is reset to x and
  stepped twice with u held (and twice with u = 0); the derivative is estimated by the one-sided
  second-order difference ``f̂ = (−3x₀ + 4x₁ − x₂) / (2 dt)`` (angle differences wrapped). For an
  RK4-integrated (or real, smooth) plant its error is ``O(dt²)``: ``f̂ − f = −(dt²/3) d³x/dt³ + …``.
  With observation noise σ on the next states the noise in ``f̂`` has std ``σ·√17/(2 dt)``.
  Steps go through a `ControlVectorEnv` of the same system (``env.reset(options={"state": X})``
  and ``env.step(U)`` for all samples at once); samples whose trajectory leaves X are dropped.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ni4c_envs.env import control_env
from ni4c_envs.system import wrap_angles
from ni4c_learn.io import atomic_write_bytes, atomic_write_json, to_jsonable

__all__ = [
    "Dataset",
    "collect",
    "sample_states",
    "full_state_box",
    "near_eq_box",
    "check_finite_answers",
]


@dataclass
class Dataset:
    """Samples ``x`` (N, nx), ``u`` (N, nu), ``fu = f(x, u)`` and ``f0 = f(x, 0)`` (N, nx).

    ``meta`` holds JSON-able metadata (env id, kwargs, seed, region, counts, source).
    """

    x: np.ndarray
    u: np.ndarray
    fu: np.ndarray
    f0: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.x)
        for name in ("u", "fu", "f0"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"dataset arrays differ in length: x {n}, {name} {len(getattr(self, name))}"
                )
        if self.fu.shape != self.x.shape or self.f0.shape != self.x.shape:
            raise ValueError("fu and f0 must have the shape of x")

    def __len__(self) -> int:
        return len(self.x)

    def subset(self, idx: np.ndarray) -> Dataset:
        return Dataset(self.x[idx], self.u[idx], self.fu[idx], self.f0[idx], dict(self.meta))

    def save(self, path: str | os.PathLike) -> Path:
        """Save ``path`` (``.npz``, arrays) and its ``.json`` sibling (metadata); atomic."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        import io

        buf = io.BytesIO()
        np.savez(buf, x=self.x, u=self.u, fu=self.fu, f0=self.f0)
        atomic_write_bytes(path, buf.getvalue())
        atomic_write_json(path.with_suffix(".json"), {**self.meta, "n": len(self)})
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> Dataset:
        """Load a dataset written by `save`; a corrupt or incomplete file raises ValueError."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: np.asarray(z[k], dtype=np.float64) for k in ("x", "u", "fu", "f0")}
        except FileNotFoundError:
            raise
        except Exception as exc:  # zipfile / KeyError / ValueError
            raise ValueError(f"{path}: not a valid NI4C dataset ({exc})") from exc
        meta_path = path.with_suffix(".json")
        meta = {}
        if meta_path.exists():
            try:
                meta = json.loads(meta_path.read_text())
            except json.JSONDecodeError as exc:
                raise ValueError(f"{meta_path}: corrupt dataset metadata ({exc})") from exc
        return cls(meta=meta, **arrays)


def near_eq_box(
    system, region: str = "train", scale: float = 0.1, shape: str = "lyapunov", Q=None
) -> np.ndarray:
    """The box that the near-x_eq samples are drawn from, as (2, nx) ``[low, high]`` rows.

    ``shape="scaled"``: the sampling box shrunk around x_eq by ``scale``. ``shape="lyapunov"``:
    the *V-balanced* box: half-widths ``h'_i = scale · s / sqrt(Q_ii)`` with ``s`` the largest
    value keeping it inside the sampling box (``s = min_i h_i sqrt(Q_ii)``), so every error
    coordinate contributes equally to V at its corner. With Q weights spanning 1e-4..1 (cart
    position vs pendulum angle) this is where the lightly weighted coordinates dominate V;
    uniform samples of the training box almost never are. Exogenous coordinates keep their range.
    """
    box = system.region(region).copy()
    err = list(system.error_indices)
    x_eq = system.x_eq
    half = np.minimum(box[1] - x_eq, x_eq - box[0])  # symmetric around x_eq, inside the box
    half = np.maximum(half, 0.0)
    if shape == "scaled":
        h = scale * half
    elif shape == "lyapunov":
        Q = system.Q if Q is None else np.asarray(Q, dtype=np.float64)
        if np.ndim(Q) == 1:
            Q = np.diag(Q)
        q = np.sqrt(np.diag(Q))
        s = float(np.min(half[err] * q))
        h = half.copy()
        h[err] = scale * s / q
    else:
        raise ValueError(f"near_eq_box must be 'lyapunov' or 'scaled', got {shape!r}")
    out = np.stack([x_eq - h, x_eq + h])
    exo = [i for i in range(system.state_dim) if i not in set(err)]
    out[:, exo] = box[:, exo]
    return out


def full_state_box(system) -> np.ndarray:
    """X as a (2, nx) box a learner can sample: angle coordinates over a whole turn around
    x_eq, any other unbounded coordinate over the ROA box's range."""
    box = np.array(system.region("X"), dtype=np.float64)
    for i in system.angle_indices:
        box[:, i] = system.x_eq[i] - np.pi, system.x_eq[i] + np.pi
    roa = system.region("roa")
    unbounded = ~np.isfinite(box)
    box[unbounded] = roa[unbounded]
    return box


def sample_states(
    system,
    rng: np.random.Generator,
    n: int,
    region: str = "train",
    near_eq_fraction: float = 0.0,
    near_eq_scale: float = 0.1,
    near_eq_shape: str = "scaled",
    Q=None,
    roa_box_fraction: float = 0.0,
    x_box_fraction: float = 0.0,
) -> np.ndarray:
    """``n`` states uniform in the region, a fraction of them from `near_eq_box`, a fraction
    ``roa_box_fraction`` uniform in the ROA box (``system.roa_region``) and a fraction
    ``x_box_fraction`` uniform in `full_state_box` (X, angles over a whole turn)."""
    n_near = int(round(near_eq_fraction * n))
    n_roa = min(n - n_near, int(round(roa_box_fraction * n)))
    n_x = min(n - n_near - n_roa, int(round(x_box_fraction * n)))
    parts = [system.sample(rng, n - n_near - n_roa - n_x, region)]
    if n_near:
        box = near_eq_box(system, region, near_eq_scale, near_eq_shape, Q)
        parts.append(rng.uniform(box[0], box[1], size=(n_near, system.state_dim)))
    if n_roa:
        parts.append(system.sample(rng, n_roa, "roa"))
    if n_x:
        box = full_state_box(system)
        parts.append(rng.uniform(box[0], box[1], size=(n_x, system.state_dim)))
    x = np.concatenate(parts)
    return x[rng.permutation(n)] if len(parts) > 1 else x


def check_finite_answers(values: np.ndarray, x: np.ndarray, u: np.ndarray, query: str) -> None:
    """Raise if a black-box answer is not a finite (B, nx) array.

    Parameters
    ----------
    values : numpy.ndarray
        The answers, one row per queried state, expected shape ``x.shape``.
    x, u : numpy.ndarray
        The queried states (B, nx) and inputs (B, nu).
    query : str
        What was asked (``"f(x, u)"``, ``"f(x, 0)"``, ...), named in the error.

    Raises
    ------
    ValueError
        Naming the query, the expected shape or the first bad sample (index, x, u, answer).
    """
    values = np.asarray(values)
    if values.shape != x.shape:
        raise ValueError(
            f"black-box query {query} returned shape {values.shape}, expected {x.shape}"
        )
    nonfinite = ~np.isfinite(values).all(axis=1)
    if nonfinite.any():
        i = int(np.flatnonzero(nonfinite)[0])
        raise ValueError(
            f"the plant returned a non-finite answer to {query} for {int(nonfinite.sum())} of "
            f"{len(x)} samples; first at sample {i}: x={x[i].tolist()}, u={u[i].tolist()}, "
            f"answer={values[i].tolist()}. Check the plant's vector field on the sampling region"
        )


# `ControlEnv.step` replaces a non-finite state by +-1e300 before reporting it
_NONFINITE_SENTINEL = 1e300


def transition_derivatives(
    env, x: np.ndarray, u: np.ndarray, rng, obs_noise: float, query: str = "f(x, u)"
):
    """Estimate f(x, u) from two held-input steps; returns (f_hat, ok mask, env steps used).

    A step whose next state is non-finite (the plant answered NaN/inf) raises ValueError;
    a step that merely leaves X drops the sample.
    """
    from ni4c_envs.env import ControlVectorEnv

    system = env.unwrapped.system
    n = len(x)
    venv = ControlVectorEnv(system, num_envs=n, max_episode_steps=10**9)
    _, info = venv.reset(seed=int(rng.integers(2**31)), options={"state": x})
    x0 = info["state"]
    states, ok = [x0], np.ones(n, dtype=bool)
    nonfinite = np.zeros(n, dtype=bool)
    for _ in range(2):
        _, _, term, trunc, info = venv.step(u)
        s = info["state"].copy()
        # only a live sample's step is the plant's answer (a done one is reset next step)
        nonfinite |= ok & ~(np.isfinite(s) & (np.abs(s) < _NONFINITE_SENTINEL)).all(axis=1)
        ok &= ~(term | trunc)
        states.append(s)
        if nonfinite.any():
            break
    venv.close()
    if nonfinite.any():
        answers = np.where(nonfinite[:, None], np.nan, 0.0) * np.ones_like(x)
        check_finite_answers(answers, x, u, f"{query} (transition estimate: next state)")
    box = system.region("train")
    noise_scale = obs_noise * 0.5 * (box[1] - box[0])
    x1, x2 = (s + noise_scale * rng.standard_normal(s.shape) for s in states[1:])
    ai = system.angle_indices
    d1 = wrap_angles(x1 - x0, ai)
    d2 = wrap_angles(x2 - x0, ai)
    f_hat = (4.0 * d1 - d2) / (2.0 * system.dt)
    check_finite_answers(f_hat, x, u, f"{query} (transition estimate)")
    return f_hat, ok, 2 * n


def collect(
    env,
    n: int,
    seed: int = 0,
    source: str = "derivatives",
    region: str = "train",
    near_eq_fraction: float = 0.0,
    near_eq_scale: float = 0.1,
    near_eq_shape: str = "scaled",
    Q=None,
    roa_box_fraction: float = 0.0,
    x_box_fraction: float = 0.0,
    obs_noise: float = 0.0,
    x: np.ndarray | None = None,
    u: np.ndarray | None = None,
    meta: dict | None = None,
) -> Dataset:
    """Collect ``n`` samples from the black-box plant ``env``.

    Parameters
    ----------
    env : gymnasium.Env
        An ni4c env (``env.unwrapped.system`` and ``env.unwrapped.f``).
    n : int
        Number of samples (>= 1).
    seed : int
        Seed of the state/input sampling (and transition noise).
    source : {"derivatives", "transitions"}
        See the module docstring.
    region : str
        Sampling box name of the system ("train", "roa", "X").
    near_eq_fraction, near_eq_scale : float
        Fraction of states drawn from the box shrunk around x_eq (see `sample_states`).
    roa_box_fraction, x_box_fraction : float
        Fractions of states drawn uniform in the ROA box and in X with whole turns of the
        angles (see `sample_states`).
    obs_noise : float
        Relative observation noise for ``source="transitions"``.
    x, u : array, optional
        Use these states / inputs instead of sampling (Algorithm 2).

    Returns
    -------
    Dataset
        With ``meta["queries"]`` (black-box f evaluations) or ``meta["env_steps"]``.
    """
    from ni4c_envs.wrappers import ZeroInputQuery

    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    base, system = control_env(env)
    rng = np.random.default_rng(seed)
    if x is None:
        x = sample_states(system, rng, n, region, near_eq_fraction, near_eq_scale, near_eq_shape, Q,
                          roa_box_fraction, x_box_fraction)
    if u is None:
        u = rng.uniform(system.u_low, system.u_high, size=(len(x), system.action_dim))
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    info: dict[str, Any] = {
        "source": source,
        "seed": int(seed),
        "region": region,
        "near_eq_fraction": near_eq_fraction,
        "near_eq_scale": near_eq_scale,
        "near_eq_shape": near_eq_shape,
        "roa_box_fraction": roa_box_fraction,
        "x_box_fraction": x_box_fraction,
    }
    if source == "derivatives":
        q0 = base.query_count
        fu = np.asarray(base.f(x, u), dtype=np.float64)
        check_finite_answers(fu, x, u, "f(x, u) (env.unwrapped.f)")
        f0 = np.asarray(ZeroInputQuery(env).f0(x), dtype=np.float64)
        check_finite_answers(f0, x, np.zeros_like(u), "f(x, 0) (ZeroInputQuery.f0)")
        info["queries"] = int(base.query_count - q0)
        info["env_steps"] = 0
    elif source == "transitions":
        fu, ok_u, steps_u = transition_derivatives(env, x, u, rng, obs_noise)
        f0, ok_0, steps_0 = transition_derivatives(
            env, x, np.zeros_like(u), rng, obs_noise, "f(x, 0)"
        )
        ok = ok_u & ok_0
        x, u, fu, f0 = x[ok], u[ok], fu[ok], f0[ok]
        info.update(
            queries=0,
            env_steps=int(steps_u + steps_0),
            dropped=int((~ok).sum()),
            obs_noise=obs_noise,
        )
        if len(x) == 0:
            raise ValueError("every transition sample left X; use a smaller sampling region")
    else:
        raise ValueError(f"source must be 'derivatives' or 'transitions', got {source!r}")
    info.update(meta or {})
    return Dataset(x, u, np.asarray(fu, dtype=np.float64), np.asarray(f0, dtype=np.float64), info)


def sampling_options(d, Q) -> dict[str, Any]:
    """The `collect` options of `DataOptions` ``d``: where states are drawn (the region, the
    near-x_eq, ROA-box and whole-X fractions) and the V weight ``Q`` of the near-x_eq box."""
    return {"region": d.region, "near_eq_fraction": d.near_eq_fraction,
            "near_eq_scale": d.near_eq_scale, "near_eq_shape": d.near_eq_shape,
            "roa_box_fraction": d.roa_box_fraction, "x_box_fraction": d.x_box_fraction,
            "Q": Q}


def env_meta(env, system) -> dict[str, Any]:
    """A dataset's record of its plant: the env's registered id and kwargs and the system name."""
    spec = getattr(getattr(env, "unwrapped", env), "spec", None)
    return to_jsonable({
        "env_id": getattr(spec, "id", None) if spec else None,
        "env_kwargs": dict(getattr(spec, "kwargs", {}) or {}) if spec else {},
        "system": system.name,
    })
