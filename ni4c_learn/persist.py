"""NI4C model files: ``model.pt`` (a state dict of tensors) and ``config.json``.

Loading uses ``torch.load(..., weights_only=True)``, so a file cannot run code. The JSON holds
the options as given (``options``, restored; files of format 2 held the structural ones only,
``model``), what the fit decided (``fitted``, restored), the last fit's own options (``fit``, a
record), counts, curves and the plant's signature:
a model is refused for a plant with other dimensions, indices, equilibrium or bounds, and loaded
with a warning when only the plant's constants, dt, regions, Q or α differ.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ni4c_learn.io import atomic_write_bytes, atomic_write_json, to_jsonable

__all__ = ["save", "load", "system_signature", "check_plant", "PlantMismatchWarning"]

MODEL_FILE = "model.pt"
CONFIG_FILE = "config.json"
FORMAT_VERSION = 3

# signature entries a model cannot be used without (network shapes, what π(x_eq) is, the bound)
_STRUCTURAL = ("name", "state_dim", "action_dim", "error_indices", "angle_indices", "x_eq",
               "u_eq", "u_low", "u_high")


class PlantMismatchWarning(UserWarning):
    """A model is loaded for a plant whose constants, dt, regions, Q or α differ from its own."""


def _rounded(a: Any) -> Any:
    return np.round(np.asarray(a, dtype=np.float64), 12).tolist()


def system_signature(system) -> dict[str, Any]:
    """Everything about a plant a model depends on, JSON-able (floats rounded to 1e-12)."""
    return to_jsonable({
        "name": system.name,
        "state_dim": system.state_dim,
        "action_dim": system.action_dim,
        "error_indices": list(system.error_indices),
        "angle_indices": list(system.angle_indices),
        "x_eq": _rounded(system.x_eq),
        "u_eq": _rounded(system.u_eq),
        "u_low": _rounded(system.u_low),
        "u_high": _rounded(system.u_high),
        "dt": float(system.dt),
        "state_bounds": _rounded(np.nan_to_num(system.state_bounds, posinf=1e300, neginf=-1e300)),
        "train_region": _rounded(system.train_region),
        "roa_region": _rounded(system.roa_region),
        "Q": _rounded(system.Q),
        "alpha": None if system.alpha is None else float(system.alpha),
        "params": {str(k): to_jsonable(v) for k, v in sorted(system.params.items())},
    })


def check_plant(got: dict[str, Any], system, folder, stacklevel: int = 3) -> None:
    """Refuse a model whose saved plant signature ``got`` differs from ``system``'s in a
    structural entry (ValueError naming ``folder``, both plants and each difference: a model
    made for a different system); warn (`PlantMismatchWarning`) where only the plant's
    constants, dt, regions, Q or α differ. Used by every method's model files."""
    want = json.loads(json.dumps(system_signature(system)))  # as read back from a file
    hard = [k for k in _STRUCTURAL if want.get(k) != got.get(k)]
    if hard:
        detail = "; ".join(f"{k}: model {_short(got.get(k))}, env {_short(want.get(k))}"
                           for k in hard)
        raise ValueError(
            f"{folder}: the model was made for another plant, a different system "
            f"({_short(got.get('name'))}, state/action dims {got.get('state_dim')}/"
            f"{got.get('action_dim')}), not this env's ({want['name']!r}, dims "
            f"{want['state_dim']}/{want['action_dim']}): differs in {hard} ({detail})")
    soft = sorted(k for k in want if k not in _STRUCTURAL and want[k] != got.get(k))
    if soft:
        warnings.warn(f"{folder}: the plant differs from the one the model was made for in "
                      f"{soft}", PlantMismatchWarning, stacklevel=stacklevel)


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def save(path: str | os.PathLike, state: dict[str, torch.Tensor], meta: dict[str, Any]) -> Path:
    """Write ``path/model.pt`` (the state dict ``state``), then ``path/config.json`` (``meta``
    with the format version and the weights' sha256): each file atomic, and the folder one unit
    (`load` refuses weights whose hash is not the one their config names, as an overwrite
    interrupted between the two files leaves them)."""
    path = Path(path)
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise ValueError(f"{path}: expected a folder for the model files, found a file or link")
    path.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save({k: v.detach().clone() for k, v in state.items()}, buf)
    weights = buf.getvalue()
    atomic_write_bytes(path / MODEL_FILE, weights)
    atomic_write_json(path / CONFIG_FILE, {
        "format_version": FORMAT_VERSION, "method": "ni4c", **to_jsonable(meta),
        "files": {MODEL_FILE: hashlib.sha256(weights).hexdigest()}})
    return path


# options newer than some saved files, with the behaviour those files were made with
_BEFORE_FIELDS = {"gain_choice": "region", "lyapunov_trained": False}
# options no longer offered, with the value that kept them off (a file made with that loads)
_REMOVED_FIELDS = {"boundary_steps": 0, "boundary_horizon": None, "boundary_weight": None,
                   "select_race": 0}


def load(path: str | os.PathLike, system) -> tuple[dict[str, Any], dict[str, Any],
                                                    dict[str, torch.Tensor]]:
    """``(meta, model options, state)`` of a folder written by `save`, checked against
    ``system`` (see the module docstring); raises FileNotFoundError or ValueError."""
    path = Path(path)
    cfg_path, model_path = path / CONFIG_FILE, path / MODEL_FILE
    if not cfg_path.exists() or not model_path.exists():
        raise FileNotFoundError(f"{path}: expected {CONFIG_FILE} and {MODEL_FILE}")
    try:
        meta = json.loads(cfg_path.read_text())
        model_cfg = dict(meta["options"] if "options" in meta else meta["model"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{cfg_path}: corrupt NI4C config ({exc})") from exc
    if meta.get("method") != "ni4c" or meta.get("format_version") not in (2, FORMAT_VERSION):
        raise ValueError(f"{cfg_path}: not an NI4C model of format {FORMAT_VERSION}")
    got = meta.get("system") or {}
    if not isinstance(got, dict):
        raise ValueError(f"{cfg_path}: 'system' must be a JSON object (the plant's signature)")
    check_plant(got, system, path, stacklevel=4)
    weights = model_path.read_bytes()
    files = meta.get("files")
    if files is not None:
        want_hash = files.get(MODEL_FILE) if isinstance(files, dict) else None
        if want_hash != hashlib.sha256(weights).hexdigest():
            raise ValueError(f"{model_path}: the weights are not the ones {cfg_path.name} was "
                             "written with (an overwrite interrupted between the two files?)")
    try:
        state = torch.load(io.BytesIO(weights), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{model_path}: corrupt or unreadable weights ({exc})") from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{model_path}: expected a state dict of tensors")
    # every weight finite (π's reach may be +inf: no limit where no data set one)
    bad = sorted(k for k, v in state.items() if v.is_floating_point() and not bool(
        (~torch.isnan(v) if k == "pi.reach" else torch.isfinite(v)).all()))
    if bad:
        raise ValueError(f"{model_path}: non-finite weights in {bad[:5]}")
    if "fs.Q" in state:  # files written before V became a module of its own
        state["fs.V.Q"] = state.pop("fs.Q")
    for name, off in _REMOVED_FIELDS.items():
        value = model_cfg.pop(name, off)
        if off is not None and value not in (off, None):
            raise ValueError(f"{cfg_path}: made with {name}={value!r}, an option no longer "
                             "offered")
    # fields added since a file was written take the behaviour it was made with
    model_cfg = {**_BEFORE_FIELDS, "feedforward": "pi.ff_table" in state, **model_cfg}
    _check_sizes(cfg_path, model_cfg, state)
    return meta, model_cfg, state


def _check_sizes(cfg_path: Path, options: dict[str, Any], state: dict[str, torch.Tensor]) -> None:
    """Refuse options whose network sizes are not the weights' own (before anything is built
    from them: a crafted ``hidden`` would allocate gigabytes)."""
    layers = sorted(int(k.split(".")[3]) for k in state
                    if k.startswith("pi.m.hidden.") and k.endswith(".weight"))
    if not layers:
        raise ValueError(f"{cfg_path.parent / MODEL_FILE}: no policy network in the weights")
    have = {"depth": len(layers), "hidden": int(state["pi.m.hidden.0.weight"].shape[0])}
    for name, size in have.items():
        given = options.get(name, size)
        if not isinstance(given, int) or isinstance(given, bool) or given != size:
            raise ValueError(f"{cfg_path}: {name}={given!r}, but the weights have {name} {size}")
