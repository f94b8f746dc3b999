"""The PPO baseline's model files: JSON settings and tensor state dicts, loaded without unpickling.

A folder written by `write_ppo` (``PPO.save``) holds

``ppo.json``
    Format version, env id and kwargs, dimensions, the plant's signature (``plant``:
    `ni4c_learn.persist.system_signature`), the observation and action spaces (Box ``shape``,
    ``dtype``, ``low``, ``high``; infinite bounds as null), the run options, the
    hyper-parameters, counts, learning curves and the sha256 of the two ``.pt`` files
    (``files``).
``ppo.pt``
    The SB3 policy's ``state_dict()`` (tensors only).
``ppo_optimizer.pt``
    The policy optimizer's ``state_dict()`` (for continued training).

The folder is written as one unit (`baselines.model_files.write_model_folder`): an interrupted
save leaves the old folder as it was. `read_ppo` (``PPO.load``) checks, before the SB3 model is
built: every field of the JSON (types and ranges; the hyper-parameters by name, ``net_arch``'s
widths against the saved tensors' own shapes), the plant (a model made for another plant is
refused, one whose plant differs only in constants, dt, regions, Q or alpha loads with a
`~ni4c_learn.persist.PlantMismatchWarning`; `baselines.model_files.check_plant`), the spaces,
the weights (read with ``torch.load(..., weights_only=True)``, so no code in the files can run;
finite floating-point tensors of the shapes the settings give) and that the ``.pt`` files are
those recorded in the JSON. Folders written before the plant's signature and the hashes were
stored load wherever their spaces and shapes fit. Format 1 folders (SB3's own ``ppo.zip``,
whose ``data`` entry holds cloudpickled objects: a crafted one runs arbitrary code when loaded)
are read only with ``trust_pickle=True``. Every unreadable, truncated, mismatched or ill-typed
file raises ValueError.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from baselines.model_files import (
    Fields,
    FileDigests,
    check_plant,
    plant_signature,
    read_json,
    write_model_folder,
)
from baselines.ppo_settings import ACTIVATIONS, hyperparameter_names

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
# Bounds on settings that size what SB3 allocates when the model is built.
MAX_N_STEPS = 1 << 20  # rollout buffer rows
MAX_WIDTH = 1 << 16  # hidden units per layer (the saved tensors must match them besides)
MAX_LAYERS = 64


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


def _load_tensors(data: bytes, path: Path, what: str) -> Any:
    """``torch.load(data, weights_only=True)`` with every failure as a ValueError."""
    import torch

    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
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
        "plant": plant_signature(m.system),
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
    """Write a fitted `baselines.ppo.PPO` ``m`` to the folder ``path`` as one unit (the weights,
    then the JSON with their sha256, in a folder beside ``path`` that replaces it when complete:
    an interrupted save leaves the old folder).

    Raises
    ------
    RuntimeError
        ``m`` has no model (call ``fit`` first).
    ValueError
        A hyper-parameter is not a plain JSON value; ``path`` is a file, or a folder holding
        files that are not a PPO model's.
    """
    import torch

    if m.model is None:
        raise RuntimeError("call fit() before save()")
    meta = _meta(m)
    files = {}
    for name, state in (
        (WEIGHTS_FILE, m.model.policy.state_dict()),
        (OPTIMIZER_FILE, m.model.policy.optimizer.state_dict()),
    ):
        buf = io.BytesIO()
        torch.save(state, buf)
        files[name] = buf.getvalue()
    write_model_folder(path, files, META_FILE, meta, {SB3_ZIP})


# ------------------------------------------------------------------------------ reading settings
def _net_arch(f: Fields, key: str) -> Any:
    v = f.obj[key]

    def layers(x: Any) -> bool:
        return isinstance(x, list) and len(x) <= MAX_LAYERS and all(
            isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= MAX_WIDTH for h in x)

    if layers(v) or (isinstance(v, dict) and set(v) == {"pi", "vf"}
                     and layers(v["pi"]) and layers(v["vf"])):
        return v
    raise f.bad(key, f'a list of layer widths (integers in [1, {MAX_WIDTH}]) or an object '
                     '{"pi": [...], "vf": [...]} of two such lists', v)


def _scalar(f: Fields, key: str) -> Any:
    v = f.obj[key]
    if v is None or isinstance(v, (bool, str)) or (
            isinstance(v, (int, float)) and math.isfinite(v)):
        return v
    raise f.bad(key, "a plain value (a finite number, true/false, a string or null)", v)


_Reader = Callable[[Fields, str], Any]
_HYPERPARAMETERS: dict[str, _Reader] = {
    "learning_rate": lambda f, k: f.number(k, above=0.0),
    "n_steps": lambda f, k: f.integer(k, lo=2, hi=MAX_N_STEPS),
    "batch_size": lambda f, k: f.integer(k, lo=1),
    "n_epochs": lambda f, k: f.integer(k, lo=1),
    "gamma": lambda f, k: f.number(k, lo=0.0, hi=1.0),
    "gae_lambda": lambda f, k: f.number(k, lo=0.0, hi=1.0),
    "clip_range": lambda f, k: f.number(k, above=0.0),
    "clip_range_vf": lambda f, k: f.number(k, above=0.0, none=True),
    "normalize_advantage": lambda f, k: f.flag(k),
    "ent_coef": lambda f, k: f.number(k),
    "vf_coef": lambda f, k: f.number(k),
    "max_grad_norm": lambda f, k: f.number(k, above=0.0),
    "use_sde": lambda f, k: f.flag(k),
    "sde_sample_freq": lambda f, k: f.integer(k, lo=-1),
    "target_kl": lambda f, k: f.number(k, above=0.0, none=True),
    "stats_window_size": lambda f, k: f.integer(k, lo=1, hi=MAX_N_STEPS),
    "net_arch": _net_arch,
    "activation_fn": lambda f, k: f.choice(k, ACTIVATIONS),
    "log_std_init": lambda f, k: f.number(k),
    "ortho_init": lambda f, k: f.flag(k),
    "lr_schedule": lambda f, k: f.choice(k, ["constant", "linear"]),
}


def _hyperparameters(f: Fields) -> dict[str, Any]:
    if "hyperparameters" not in f.obj or f.obj["hyperparameters"] is None:
        return {}
    h = f.sub("hyperparameters")
    known = hyperparameter_names()
    unknown = sorted(set(h.obj) - known)
    if unknown:
        raise ValueError(
            f"{f.file}: field 'hyperparameters' names unknown hyper-parameters {unknown}; "
            f"expected some of {sorted(known)}"
        )
    for k in h.obj:
        _HYPERPARAMETERS.get(k, _scalar)(h, k)
    if h.obj.get("batch_size") == 1 and h.obj.get("normalize_advantage", True):
        raise h.bad("batch_size", "an integer >= 2 (SB3 normalises advantages)", 1)
    return dict(h.obj)  # the JSON values as saved (ints stay ints)


def _settings(meta: dict[str, Any], path: Path) -> tuple[int, dict[str, Any], dict[str, Any],
                                                          dict[str, Any]]:
    """``(seed, options, hyper-parameters, counts)`` of ``ppo.json``, every field checked."""
    f = Fields(meta, path)
    seed = f.integer("seed", lo=0, hi=2**32 - 1, default=0)
    readers = {
        "total_timesteps": lambda k: f.integer(k, lo=1),
        "max_episodes": lambda k: f.integer(k, lo=0, none=True),
        "verbose": lambda k: f.integer(k, lo=0, hi=2),
        "torch_threads": lambda k: f.integer(k, lo=1, hi=4096, none=True),
        "select_every": lambda k: f.integer(k, lo=1, none=True),
        "n_select": lambda k: f.integer(k, lo=1),
        "select_horizon": lambda k: f.number(k, above=0.0),
    }
    opts = {k: read(k) for k, read in readers.items() if k in meta}
    env_kwargs = f.mapping("env_kwargs", none=True, default=None)
    if env_kwargs:
        opts["env_kwargs"] = env_kwargs
    f.text("env_id", none=True, default=None)
    hp = _hyperparameters(f)
    counts: dict[str, Any] = {
        k: f.integer(k, lo=0, default=0)
        for k in ("samples_used", "queries_used", "episodes", "tuning_steps", "n_updates")
    }
    counts["num_timesteps"] = f.integer("num_timesteps", lo=0, default=counts["samples_used"])
    counts["selected_timesteps"] = f.integer("selected_timesteps", lo=0, none=True, default=None)
    counts["fit_seconds"] = f.number("fit_seconds", lo=0.0, default=0.0)
    counts["learning_curves"] = f.curves("learning_curves")
    counts["dims"] = tuple(f.integer(k, lo=1, default=None) for k in ("state_dim", "action_dim"))
    return seed, opts, hp, counts


def _from_meta(cls: type, meta: dict[str, Any], env: Any, d: Path) -> tuple[Any, dict[str, Any]]:
    """The unbuilt ``cls`` of the checked settings, its plant checked; and the counts."""
    meta_path = d / META_FILE
    seed, opts, hp, counts = _settings(meta, meta_path)
    saved_id = meta.get("env_id")
    if isinstance(env, str):
        if saved_id is not None and saved_id != env:
            raise ValueError(f"{d}: the model was made for env id {saved_id!r}, not {env!r}")
    else:
        opts.pop("env_kwargs", None)
    try:
        obj = cls(env, seed=seed, **opts, **hp)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{meta_path}: bad settings ({exc})") from exc
    dims = counts.pop("dims")
    if None not in dims and (obj.system.state_dim, obj.system.action_dim) != dims:
        raise ValueError(
            f"{d}: model is for state/action dims {dims[0]}/{dims[1]}, env has "
            f"{obj.system.state_dim}/{obj.system.action_dim}"
        )
    check_plant(meta, obj.system, d, meta_path)
    return obj, counts


def _restore_counts(obj: Any, counts: dict[str, Any]) -> None:
    for k in ("samples_used", "queries_used", "episodes", "tuning_steps", "selected_timesteps",
              "fit_seconds", "learning_curves"):
        setattr(obj, k, counts[k])


# ------------------------------------------------------------------------------ reading tensors
def _policy_shapes(net_arch: Any, nx: int, nu: int, use_sde: bool) -> dict[str, tuple[int, ...]]:
    """The state dict's tensor shapes of SB3's ``MlpPolicy`` (separate actor and critic MLPs)
    for ``net_arch`` on ``nx`` observations and ``nu`` actions."""
    pi, vf = (net_arch["pi"], net_arch["vf"]) if isinstance(net_arch, dict) else (net_arch,) * 2
    last_pi, last_vf = (pi[-1] if pi else nx), (vf[-1] if vf else nx)
    shapes: dict[str, tuple[int, ...]] = {"log_std": (last_pi, nu) if use_sde else (nu,)}
    for name, layers in (("policy_net", pi), ("value_net", vf)):
        prev = nx
        for i, h in enumerate(layers):
            shapes[f"mlp_extractor.{name}.{2 * i}.weight"] = (h, prev)
            shapes[f"mlp_extractor.{name}.{2 * i}.bias"] = (h,)
            prev = h
    shapes.update({"action_net.weight": (nu, last_pi), "action_net.bias": (nu,),
                   "value_net.weight": (1, last_vf), "value_net.bias": (1,)})
    return shapes


def _check_weights(state: Any, hp: dict[str, Any], nx: int, nu: int, path: Path) -> None:
    """Raise ValueError unless ``state`` is a dict of finite floating-point tensors with the
    shapes the settings give."""
    import torch

    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: expected a state dict of tensors")
    arch = hp["net_arch"]
    want = _policy_shapes(arch, nx, nu, bool(hp.get("use_sde", False)))
    got = {k: tuple(v.shape) for k, v in state.items()}
    if got != want:
        diff = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
        detail = ", ".join(f"{k}: file {got.get(k)}, settings {want.get(k)}" for k in diff[:4])
        raise ValueError(
            f"{path}: weights do not match the saved settings (net_arch {arch} on {nx} "
            f"observations and {nu} actions): {detail}{' ...' if len(diff) > 4 else ''}"
        )
    bad = sorted(k for k, v in state.items() if not v.is_floating_point())
    if bad:
        raise ValueError(f"{path}: tensors {bad} are not floating-point")
    bad = sorted(k for k, v in state.items() if not bool(torch.isfinite(v).all()))
    if bad:
        raise ValueError(f"{path}: tensors {bad} hold NaN or inf")


def _check_optimizer_values(opt_state: Any, path: Path) -> None:
    """Raise ValueError unless ``opt_state`` is an optimizer state dict (``state`` and
    ``param_groups``) of finite values."""
    import torch

    if not (isinstance(opt_state, dict) and isinstance(opt_state.get("state"), dict)
            and isinstance(opt_state.get("param_groups"), list)
            and all(isinstance(g, dict) and isinstance(g.get("params"), list)
                    for g in opt_state["param_groups"])
            and all(isinstance(v, dict) for v in opt_state["state"].values())):
        raise ValueError(f"{path}: expected an optimizer state dict (state and param_groups)")
    for group in opt_state["param_groups"]:
        for key, v in group.items():
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"{path}: optimizer setting {key!r} is {v}")
    for pid, entry in opt_state["state"].items():
        for name, v in entry.items():
            if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(
                    torch.isfinite(v).all()):
                raise ValueError(
                    f"{path}: optimizer state {name} of parameter {pid} holds NaN or inf")


def _check_optimizer_shapes(opt_state: Any, optimizer: Any, path: Path) -> None:
    """Raise ValueError unless ``opt_state`` (checked by `_check_optimizer_values`) has
    ``optimizer``'s parameter groups and each state tensor is shaped as its parameter."""
    import torch

    groups = optimizer.param_groups
    saved_groups = opt_state["param_groups"]
    if len(saved_groups) != len(groups) or any(
            len(s["params"]) != len(g["params"]) for s, g in zip(saved_groups, groups,
                                                                  strict=True)):
        raise ValueError(f"{path}: optimizer state does not match the policy (parameter groups)")
    for saved, group in zip(saved_groups, groups, strict=True):
        for pid, param in zip(saved["params"], group["params"], strict=True):
            for name, v in (opt_state["state"].get(pid) or {}).items():
                if (isinstance(v, torch.Tensor) and v.dim() > 0
                        and tuple(v.shape) != tuple(param.shape)):
                    raise ValueError(
                        f"{path}: optimizer state does not match the policy ({name} of "
                        f"parameter {pid} has shape {tuple(v.shape)}, the parameter "
                        f"{tuple(param.shape)})"
                    )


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
        Missing, corrupt or truncated files; a field of ``ppo.json`` of the wrong type or out of
        range (the message names the file and the field); a model made for another plant
        (structural differences, see `baselines.model_files.check_plant`); spaces or weights
        that do not match ``env`` or the settings; non-finite weights; ``.pt`` files that are
        not those recorded in ``ppo.json``; a format-1 folder without ``trust_pickle=True``.

    Warns
    -----
    ni4c_learn.persist.PlantMismatchWarning
        The plant differs from the model's only in constants, dt, regions, Q or alpha.
    """
    d = Path(path)
    meta_path = d / META_FILE
    meta = read_json(meta_path, "PPO metadata")
    if not isinstance(meta, dict) or meta.get("method") != "ppo":
        got = meta.get("method") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f"{d} does not hold a PPO model (method={got!r})")
    version = meta.get("format_version")
    if version == 1 and not isinstance(version, bool):
        return _read_sb3_zip(cls, d, meta, env, trust_pickle)
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise ValueError(
            f"{meta_path}: unknown PPO format_version {version!r} (expected 1 or {FORMAT_VERSION})"
        )
    obj, counts = _from_meta(cls, meta, env, d)
    train_env = obj._train_env()
    _check_box(meta.get("observation_space"), train_env.observation_space, "observation", d)
    _check_box(meta.get("action_space"), train_env.action_space, "action", d)
    digests = FileDigests(meta, d, meta_path)
    state = _load_tensors(digests.read(WEIGHTS_FILE, "policy weights"), d / WEIGHTS_FILE,
                          "policy weights")
    _check_weights(state, obj.hyperparameters, obj.system.state_dim, obj.system.action_dim,
                   d / WEIGHTS_FILE)
    opt_state = None
    if (d / OPTIMIZER_FILE).exists() or (digests.record or {}).get(OPTIMIZER_FILE):
        opt_state = _load_tensors(digests.read(OPTIMIZER_FILE, "optimizer state"),
                                  d / OPTIMIZER_FILE, "optimizer state")
        _check_optimizer_values(opt_state, d / OPTIMIZER_FILE)
    digests.check()

    obj.model = obj._build()
    try:
        obj.model.policy.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(
            f"{d / WEIGHTS_FILE}: weights do not match the saved settings ({exc})"
        ) from exc
    if opt_state is not None:
        _check_optimizer_shapes(opt_state, obj.model.policy.optimizer, d / OPTIMIZER_FILE)
        try:
            obj.model.policy.optimizer.load_state_dict(opt_state)
        except (ValueError, KeyError, TypeError, RuntimeError) as exc:
            raise ValueError(
                f"{d / OPTIMIZER_FILE}: optimizer state does not match the policy ({exc})"
            ) from exc
    obj.model.num_timesteps = counts["num_timesteps"]
    obj.model._n_updates = counts["n_updates"]
    _restore_counts(obj, counts)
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

    obj, counts = _from_meta(cls, meta, env, d)
    try:
        obj.model = SB3PPO.load(zip_path, device="cpu")
    except Exception as exc:  # noqa: BLE001  (SB3 raises many kinds on a bad zip)
        raise ValueError(f"cannot load the SB3 model {zip_path}: {exc}") from exc
    if obj.model.observation_space.shape != (obj.system.state_dim,):
        raise ValueError(f"{d}: observation space {obj.model.observation_space} != env's")
    _restore_counts(obj, counts)
    return obj
