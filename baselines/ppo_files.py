"""The PPO baseline's model files: JSON settings and tensor state dicts, loaded without unpickling.

A folder written by `write_ppo` (``PPO.save``) holds

``ppo.json``
    Format version, env id and kwargs, dimensions, the observation and action spaces (Box
    ``shape``, ``dtype``, ``low``, ``high``; infinite bounds as null), the run options, the
    hyper-parameters, counts and learning curves.
``ppo.pt``
    The SB3 policy's ``state_dict()`` (tensors only).
``ppo_optimizer.pt``
    The policy optimizer's ``state_dict()`` (for continued training).

`read_ppo` (``PPO.load``) rebuilds the SB3 model from the JSON and loads the ``.pt`` files with
``torch.load(..., weights_only=True)`` (strict), so no code in the files can run. Format 1
folders (SB3's own ``ppo.zip``, whose ``data`` entry holds cloudpickled objects: a crafted one
runs arbitrary code when loaded) are read only with ``trust_pickle=True``. Every unreadable,
truncated or mismatched file raises ValueError.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from ni4c_learn.io import atomic_write_bytes, atomic_write_json

__all__ = ["FORMAT_VERSION", "write_ppo", "read_ppo", "box_to_json"]

FORMAT_VERSION = 2  # 1: SB3 zip (pickled); 2: JSON + tensor state dicts
META_FILE = "ppo.json"
WEIGHTS_FILE = "ppo.pt"
OPTIMIZER_FILE = "ppo_optimizer.pt"
SB3_ZIP = "ppo.zip"
# Constructor options stored in the JSON (env_kwargs apply only when loading for an env id).
_SAVED_OPTIONS = (
    "total_timesteps", "max_episodes", "verbose", "torch_threads", "select_every", "n_select",
    "select_horizon",
)


def box_to_json(space: Any) -> dict[str, Any]:
    """A `gymnasium.spaces.Box` as JSON (infinite bounds as null: -inf in ``low``, +inf in
    ``high``)."""
    if not isinstance(space, gym.spaces.Box):
        raise ValueError(f"PPO files store Box spaces only, got {space}")
    return {
        "type": "Box",
        "shape": list(space.shape),
        "dtype": str(space.dtype),
        "low": [None if not np.isfinite(v) else float(v) for v in space.low.reshape(-1)],
        "high": [None if not np.isfinite(v) else float(v) for v in space.high.reshape(-1)],
    }


def _check_box(saved: Any, space: Any, what: str, where: Path) -> None:
    """Raise ValueError unless the stored Box description equals ``space``."""
    if not isinstance(saved, dict) or saved.get("type") != "Box":
        raise ValueError(f"{where}: {what} space missing or not a Box description")
    want = box_to_json(space)
    if saved != want:
        diff = sorted(k for k in want if saved.get(k) != want[k])
        raise ValueError(
            f"{where}: the model's {what} space differs from the env's in {diff} "
            f"(model {saved.get('shape')} {saved.get('dtype')}, "
            f"env {want['shape']} {want['dtype']})"
        )


def _load_tensor_file(path: Path, what: str) -> Any:
    """``torch.load(path, weights_only=True)`` with every failure as a ValueError."""
    import torch

    if not path.is_file():
        raise ValueError(f"{path}: {what} file missing")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001  (zip, unpickling and torch errors alike)
        raise ValueError(
            f"{path}: corrupt or unreadable {what} (expected tensors loadable with "
            f"torch.load(weights_only=True)): {type(exc).__name__}: {exc}"
        ) from exc


def _plain(value: Any) -> bool:
    """Whether ``value`` survives a JSON round trip unchanged."""
    try:
        return json.loads(json.dumps(value)) == value
    except (TypeError, ValueError):
        return False


def _meta(m: Any) -> dict[str, Any]:
    bad = sorted(k for k, v in m.hyperparameters.items() if not _plain(v))
    if bad:
        raise ValueError(f"hyper-parameters {bad} are not plain JSON values; cannot save them")
    return {
        "method": "ppo",
        "format_version": FORMAT_VERSION,
        "env_id": m.env_id,
        "env_kwargs": m.env_kwargs,
        "system": m.system.name,
        "state_dim": m.system.state_dim,
        "action_dim": m.system.action_dim,
        "observation_space": box_to_json(m.model.observation_space),
        "action_space": box_to_json(m.model.action_space),
        "seed": m.seed,
        **{k: getattr(m, k) for k in _SAVED_OPTIONS},
        "hyperparameters": m.hyperparameters,
        "num_timesteps": int(m.model.num_timesteps),
        "n_updates": int(getattr(m.model, "_n_updates", 0)),
        "samples_used": int(m.samples_used),
        "plant_samples": int(m.plant_samples),
        "queries_used": int(m.queries_used),
        "episodes": int(m.episodes),
        "tuning_steps": int(m.tuning_steps),
        "selected_timesteps": m.selected_timesteps,
        "fit_seconds": float(m.fit_seconds),
        "learning_curves": m.learning_curves,
    }


def write_ppo(m: Any, path: str | os.PathLike) -> None:
    """Write a fitted `baselines.ppo.PPO` ``m`` to the folder ``path`` (each file atomically:
    the weights first, the JSON last)."""
    import torch

    if m.model is None:
        raise RuntimeError("call fit() before save()")
    meta = _meta(m)
    d = Path(path)
    d.mkdir(parents=True, exist_ok=True)
    for name, state in (
        (WEIGHTS_FILE, m.model.policy.state_dict()),
        (OPTIMIZER_FILE, m.model.policy.optimizer.state_dict()),
    ):
        buf = io.BytesIO()
        torch.save(state, buf)
        atomic_write_bytes(d / name, buf.getvalue())
    atomic_write_json(d / META_FILE, meta, sort_keys=False)


def _from_meta(cls: type, meta: dict[str, Any], env: Any, where: Path) -> Any:
    hp = meta.get("hyperparameters") or {}
    if not isinstance(hp, dict):
        raise ValueError(f"{where}: hyperparameters must be a JSON object")
    opts = {k: meta[k] for k in _SAVED_OPTIONS if k in meta}
    if isinstance(env, str) and meta.get("env_kwargs"):
        opts["env_kwargs"] = meta["env_kwargs"]
    try:
        obj = cls(env, seed=meta.get("seed", 0), **opts, **hp)
    except TypeError as exc:
        raise ValueError(f"{where}: bad settings ({exc})") from exc
    dims = (meta.get("state_dim"), meta.get("action_dim"))
    if (obj.system.state_dim, obj.system.action_dim) != dims:
        raise ValueError(
            f"{where}: model is for state/action dims {dims[0]}/{dims[1]}, env has "
            f"{obj.system.state_dim}/{obj.system.action_dim}"
        )
    return obj


def _restore_counts(obj: Any, meta: dict[str, Any]) -> None:
    obj.samples_used = int(meta.get("samples_used", 0))
    obj.queries_used = int(meta.get("queries_used", 0))
    obj.episodes = int(meta.get("episodes", 0))
    obj.tuning_steps = int(meta.get("tuning_steps", 0))
    sel = meta.get("selected_timesteps")
    obj.selected_timesteps = None if sel is None else int(sel)
    obj.fit_seconds = float(meta.get("fit_seconds", 0.0))
    curves = meta.get("learning_curves") or {}
    obj.learning_curves = {str(k): list(v) for k, v in curves.items()}


def read_ppo(cls: type, path: str | os.PathLike, env: Any, trust_pickle: bool = False) -> Any:
    """Rebuild a ``cls`` (`baselines.ppo.PPO`) saved by `write_ppo` for ``env``.

    Parameters
    ----------
    cls : type
        The PPO class (called as ``cls(env, seed=..., **options)``).
    path : path-like
        The folder.
    env : gymnasium.Env or str
    trust_pickle : bool
        Also read format-1 folders (SB3's zip, unpickled).

    Raises
    ------
    ValueError
        Missing, corrupt or truncated files, a format-1 folder without ``trust_pickle=True``,
        or spaces/weights that do not match ``env``.
    """
    import torch

    d = Path(path)
    meta_path = d / META_FILE
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read PPO metadata {meta_path}: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("method") != "ppo":
        got = meta.get("method") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f"{d} does not hold a PPO model (method={got!r})")
    version = meta.get("format_version")
    if version == 1:
        return _read_sb3_zip(cls, d, meta, env, trust_pickle)
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{meta_path}: unknown PPO format_version {version!r} (expected 1 or {FORMAT_VERSION})"
        )
    state = _load_tensor_file(d / WEIGHTS_FILE, "policy weights")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{d / WEIGHTS_FILE}: expected a state dict of tensors")
    obj = _from_meta(cls, meta, env, d)
    obj.model = obj._build()
    _check_box(meta.get("observation_space"), obj.model.observation_space, "observation", d)
    _check_box(meta.get("action_space"), obj.model.action_space, "action", d)
    try:
        obj.model.policy.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(
            f"{d / WEIGHTS_FILE}: weights do not match the saved settings ({exc})"
        ) from exc
    if (d / OPTIMIZER_FILE).exists():
        opt_state = _load_tensor_file(d / OPTIMIZER_FILE, "optimizer state")
        try:
            obj.model.policy.optimizer.load_state_dict(opt_state)
        except (ValueError, KeyError, TypeError, RuntimeError) as exc:
            raise ValueError(
                f"{d / OPTIMIZER_FILE}: optimizer state does not match the policy ({exc})"
            ) from exc
    obj.model.num_timesteps = int(meta.get("num_timesteps", meta.get("samples_used", 0)))
    obj.model._n_updates = int(meta.get("n_updates", 0))
    _restore_counts(obj, meta)
    return obj


def _read_sb3_zip(cls: type, d: Path, meta: dict[str, Any], env: Any, trust_pickle: bool) -> Any:
    """Format 1: SB3's own zip (unpickles its ``data`` entry), only with ``trust_pickle``."""
    zip_path = d / SB3_ZIP
    if not trust_pickle:
        raise ValueError(
            f"{zip_path} is an old-format PPO model (a stable-baselines3 zip whose 'data' entry "
            "is cloudpickled: loading it can run arbitrary code). Pass "
            "PPO.load(path, env, trust_pickle=True) only if you trust the file's source, then "
            "save it again to get the pickle-free format."
        )
    from stable_baselines3 import PPO as SB3PPO

    obj = _from_meta(cls, meta, env, d)
    try:
        obj.model = SB3PPO.load(zip_path, device="cpu")
    except Exception as exc:  # noqa: BLE001  (SB3 raises many kinds on a bad zip)
        raise ValueError(f"cannot load the SB3 model {zip_path}: {exc}") from exc
    if obj.model.observation_space.shape != (obj.system.state_dim,):
        raise ValueError(f"{d}: observation space {obj.model.observation_space} != env's")
    _restore_counts(obj, meta)
    return obj
