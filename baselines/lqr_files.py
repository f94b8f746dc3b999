"""The LQR baseline's model files: JSON settings and numeric arrays, loaded without unpickling.

A folder written by `write_lqr` (``LQR.save``) holds

``lqr.json``
    Format version, env id, system name and dimensions, the constructor options, the feed-forward
    coordinate, whether R was given, counts and the R search's learning curves (NaN as null).
``lqr.npz``
    ``A``, ``B``, ``K``, ``R``, ``eigenvalues`` and, with a tracking feed-forward, ``ff_u``.

`read_lqr` (``LQR.load``) reads the arrays with ``np.load(..., allow_pickle=False)`` and accepts
real or complex numbers only. Every missing, truncated, corrupt or mismatched file raises
ValueError.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ni4c_learn.io import atomic_write_bytes, atomic_write_json

__all__ = ["FORMAT_VERSION", "write_lqr", "read_lqr"]

FORMAT_VERSION = 1
META_FILE = "lqr.json"
ARRAYS_FILE = "lqr.npz"
# Constructor options stored in the JSON.
_SAVED_OPTIONS = ("r_grid", "n_select", "horizon", "fd_step", "feedforward", "n_phase")


def _meta(m: Any) -> dict[str, Any]:
    spec = getattr(m.env, "spec", None)
    return {
        "method": "lqr",
        "format_version": FORMAT_VERSION,
        "env_id": getattr(spec, "id", None),
        "system": m.system.name,
        "state_dim": m.system.state_dim,
        "action_dim": m.system.action_dim,
        "seed": m.seed,
        "r_grid": list(m.r_grid),
        "n_select": m.n_select,
        "horizon": m.horizon,
        "fd_step": m.fd_step,
        "feedforward": m.feedforward,
        "n_phase": m.n_phase,
        "ff_index": m.ff_index,
        "R_given": m._R_given is not None,
        "samples_used": int(m.samples_used),
        "tuning_steps": int(m.tuning_steps),
        "plant_samples": int(m.plant_samples),
        "fit_seconds": float(m.fit_seconds),
        "learning_curves": {
            k: [None if not np.isfinite(v) else float(v) for v in vals]
            for k, vals in m.learning_curves.items()
        },
    }


def write_lqr(m: Any, path: str | os.PathLike) -> None:
    """Write a fitted `baselines.lqr.LQR` ``m`` to the folder ``path``.

    Each file is written atomically (temporary file + ``os.replace``), the arrays first.

    Raises
    ------
    RuntimeError
        ``m`` is not fitted.
    """
    if m.K is None:
        raise RuntimeError("call fit() before save()")
    d = Path(path)
    d.mkdir(parents=True, exist_ok=True)
    arrays = {
        "A": m.A,
        "B": m.B,
        "K": m.K,
        "R": m.R,
        "eigenvalues": np.asarray(m.eigenvalues, dtype=np.complex128),
    }
    if m.ff_u is not None:
        arrays["ff_u"] = m.ff_u
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(d / ARRAYS_FILE, buf.getvalue())
    atomic_write_json(d / META_FILE, _meta(m), sort_keys=False)


def read_lqr(cls: type, path: str | os.PathLike, env: Any) -> Any:
    """Rebuild a ``cls`` (`baselines.lqr.LQR`) saved by `write_lqr` for ``env``.

    Parameters
    ----------
    cls : type
        The LQR class (called as ``cls(env, seed=..., **options)``).
    path : path-like
        The folder.
    env : gymnasium.Env

    Returns
    -------
    LQR
        Fitted: gains, linearisation, feed-forward table, counts and curves as saved.

    Raises
    ------
    ValueError
        Missing, corrupt or truncated files, non-numeric arrays, or dimensions that do not
        match ``env``.
    """
    d = Path(path)
    try:
        meta = json.loads((d / META_FILE).read_text())
        with np.load(d / ARRAYS_FILE, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except Exception as exc:  # noqa: BLE001  (OSError, BadZipFile, zlib/format errors alike)
        raise ValueError(
            f"cannot read an LQR model from {d} (expected {META_FILE} and a pickle-free "
            f"{ARRAYS_FILE} written by LQR.save): {type(exc).__name__}: {exc}"
        ) from exc
    if not isinstance(meta, dict) or meta.get("method") != "lqr":
        got = meta.get("method") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f"{d} does not hold an LQR model (method={got!r})")
    bad = sorted(k for k, a in arrays.items() if a.dtype.kind not in "fc")
    if bad:
        raise ValueError(f"{d / ARRAYS_FILE}: arrays {bad} are not real/complex numbers")
    options = {k: meta[k] for k in _SAVED_OPTIONS if k in meta}
    options["r_grid"] = options.get("r_grid") or None
    obj = cls(env, seed=meta.get("seed", 0), **options)
    nx, nu = obj.system.state_dim, obj.system.action_dim
    need = {"A": (nx, nx), "B": (nx, nu), "K": (nu, nx), "R": (nu, nu)}
    for k, shape in need.items():
        if k not in arrays or arrays[k].shape != shape:
            got = None if k not in arrays else arrays[k].shape
            raise ValueError(f"{d}: {k} has shape {got}, expected {shape} for this env")
    obj.A, obj.B, obj.K, obj.R = (arrays[k].astype(np.float64) for k in ("A", "B", "K", "R"))
    eig = arrays.get("eigenvalues")
    obj.eigenvalues = eig if eig is None or np.any(eig.imag) else eig.real
    if meta.get("ff_index") is not None:
        ff = arrays.get("ff_u")
        if ff is None or ff.ndim != 2 or ff.shape[1] != nu:
            raise ValueError(f"{d}: feed-forward table missing or of the wrong shape")
        obj.ff_index, obj.ff_u = int(meta["ff_index"]), ff.astype(np.float64)
    if meta.get("R_given"):
        obj._R_given = obj.R
    obj.samples_used = int(meta.get("samples_used", 0))
    obj.tuning_steps = int(meta.get("tuning_steps", 0))
    obj.fit_seconds = float(meta.get("fit_seconds", 0.0))
    obj.learning_curves = {
        k: [float("nan") if v is None else float(v) for v in vals]
        for k, vals in (meta.get("learning_curves") or {}).items()
    }
    return obj
