"""The LQR baseline's model files: JSON settings and numeric arrays, loaded without unpickling.

A folder written by `write_lqr` (``LQR.save``) holds

``lqr.json``
    Format version, env id, system name and dimensions, the plant's signature (``plant``:
    `ni4c_learn.persist.system_signature`), the constructor options, the feed-forward
    coordinate, whether R was given, counts, the R search's learning curves (NaN as null) and
    the sha256 of ``lqr.npz`` (``files``).
``lqr.npz``
    ``A``, ``B``, ``K``, ``R``, ``eigenvalues`` and, with a tracking feed-forward, ``ff_u``.

The folder is written as one unit (`baselines.model_files.write_model_folder`): an interrupted
save leaves the old folder as it was. `read_lqr` (``LQR.load``) checks, before it builds
anything: the JSON's fields (types and ranges), the plant (a model made for another plant is
refused, one whose plant differs only in constants, dt, regions, Q or alpha loads with a
`~ni4c_learn.persist.PlantMismatchWarning`; `baselines.model_files.check_plant`), the arrays'
names, dtypes and shapes against the env (from the ``.npy`` headers, before the data are read),
that they are finite, and that ``lqr.npz`` is the file recorded in the JSON. Arrays are read with
``np.load(..., allow_pickle=False)``, real or complex numbers only. Folders written before the
plant's signature and the hash were stored load wherever their shapes fit. Every missing,
truncated, corrupt, mismatched or ill-typed file raises ValueError.
"""

from __future__ import annotations

import io
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from baselines.model_files import (
    Fields,
    FileDigests,
    check_plant,
    plant_signature,
    read_json,
    write_model_folder,
)

__all__ = ["FORMAT_VERSION", "write_lqr", "read_lqr"]

FORMAT_VERSION = 1
META_FILE = "lqr.json"
ARRAYS_FILE = "lqr.npz"
_ARRAYS = ("A", "B", "K", "R", "eigenvalues", "ff_u")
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
        "plant": plant_signature(m.system),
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
    """Write a fitted `baselines.lqr.LQR` ``m`` to the folder ``path``, as one unit.

    The folder is written beside ``path`` and replaces it when complete
    (`baselines.model_files.write_model_folder`): an interrupted save leaves the old folder.

    Raises
    ------
    RuntimeError
        ``m`` is not fitted.
    ValueError
        ``path`` is a file, or a folder holding files that are not an LQR model's.
    """
    if m.K is None:
        raise RuntimeError("call fit() before save()")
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
    write_model_folder(path, {ARRAYS_FILE: buf.getvalue()}, META_FILE, _meta(m), ())


def _cannot_read(d: Path, exc: BaseException | str) -> ValueError:
    why = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"
    return ValueError(
        f"cannot read an LQR model from {d} (expected {META_FILE} and a pickle-free "
        f"{ARRAYS_FILE} written by LQR.save): {why}"
    )


def _headers(d: Path, data: bytes) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """``{name: (shape, dtype)}`` of the ``.npy`` members of an npz, from their headers only."""
    out = {}
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            for info in z.infolist():
                name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                with z.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                            else np.lib.format.read_array_header_2_0)
                    shape, _, dtype = read(f)
                out[name] = (tuple(shape), dtype)
    except Exception as exc:  # noqa: BLE001  (BadZipFile, header and format errors alike)
        raise _cannot_read(d, exc) from exc
    return out


def _options(f: Fields) -> tuple[int, dict[str, Any]]:
    """The seed and constructor options of ``lqr.json``, each checked."""
    seed = f.integer("seed", default=0)
    opts: dict[str, Any] = {}
    if "r_grid" in f.obj:
        grid = f.obj["r_grid"]
        if grid is not None and not (
            isinstance(grid, list)
            and all(isinstance(r, (int, float)) and not isinstance(r, bool)
                    and np.isfinite(r) and r > 0 for r in grid)
        ):
            raise f.bad("r_grid", "a list of positive finite numbers or null", grid)
        opts["r_grid"] = grid or None
    readers = {
        "n_select": lambda k: f.integer(k, lo=1),
        "horizon": lambda k: f.number(k, above=0.0),
        "fd_step": lambda k: f.number(k, above=0.0),
        "feedforward": f.flag,
        "n_phase": lambda k: f.integer(k, lo=4),
    }
    for key, read in readers.items():
        if key in f.obj:
            opts[key] = read(key)
    return seed, opts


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
        Missing, corrupt or truncated files; a field of ``lqr.json`` of the wrong type or out of
        range (the message names the file and the field); a model made for another plant
        (structural differences, see `baselines.model_files.check_plant`); non-numeric,
        non-finite or unexpected arrays, or shapes that do not match ``env``; an ``lqr.npz``
        that is not the one recorded in ``lqr.json``.

    Warns
    -----
    ni4c_learn.persist.PlantMismatchWarning
        The plant differs from the model's only in constants, dt, regions, Q or alpha.
    """
    d = Path(path)
    meta_path = d / META_FILE
    try:
        meta = read_json(meta_path, "LQR settings")
    except ValueError as exc:
        raise _cannot_read(d, exc.__cause__ or exc) from exc
    if not isinstance(meta, dict) or meta.get("method") != "lqr":
        got = meta.get("method") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f"{d} does not hold an LQR model (method={got!r})")
    f = Fields(meta, meta_path)
    f.choice("format_version", [FORMAT_VERSION])
    seed, options = _options(f)
    ff_index = f.integer("ff_index", lo=0, none=True, default=None)
    R_given = f.flag("R_given", default=False)
    counts = {k: f.integer(k, lo=0, default=0) for k in ("samples_used", "tuning_steps")}
    fit_seconds = f.number("fit_seconds", lo=0.0, default=0.0)
    curves = f.curves("learning_curves")
    dims = tuple(f.integer(k, lo=1, default=None) for k in ("state_dim", "action_dim"))

    obj = cls(env, seed=seed, **options)
    sysm = obj.system
    nx, nu = sysm.state_dim, sysm.action_dim
    if None not in dims and dims != (nx, nu):
        raise ValueError(
            f"{d}: model is for state/action dims {dims[0]}/{dims[1]}, env has {nx}/{nu}"
        )
    check_plant(meta, sysm, d, meta_path)
    if ff_index is not None and ff_index >= nx:
        raise f.bad("ff_index", f"null or a state index in [0, {nx - 1}]", ff_index)

    digests = FileDigests(meta, d, meta_path)
    try:
        data = digests.read(ARRAYS_FILE, "LQR arrays")
    except ValueError as exc:
        raise _cannot_read(d, exc) from exc
    headers = _headers(d, data)
    unknown = sorted(set(headers) - set(_ARRAYS))
    if unknown:
        raise ValueError(f"{d / ARRAYS_FILE}: unexpected arrays {unknown}; expected {_ARRAYS}")
    if any(dt.hasobject for _, dt in headers.values()):
        raise _cannot_read(d, "object arrays cannot be loaded without unpickling")
    bad = sorted(k for k, (_, dt) in headers.items() if dt.kind not in "fc")
    if bad:
        raise ValueError(f"{d / ARRAYS_FILE}: arrays {bad} are not real/complex numbers")
    need = {"A": (nx, nx), "B": (nx, nu), "K": (nu, nx), "R": (nu, nu),
            "eigenvalues": (len(sysm.error_indices),)}
    if ff_index is not None:
        need["ff_u"] = (obj.n_phase, nu)
    for k, shape in need.items():
        got = headers.get(k, (None,))[0]
        if got != shape and not (k == "eigenvalues" and k not in headers):
            what = "feed-forward table" if k == "ff_u" else k
            raise ValueError(f"{d}: {what} has shape {got}, expected {shape} for this env")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in need if k in z.files}
    except Exception as exc:  # noqa: BLE001  (BadZipFile, zlib/format errors alike)
        raise _cannot_read(d, exc) from exc
    nonfinite = sorted(k for k, a in arrays.items() if not np.isfinite(a).all())
    if nonfinite:
        raise ValueError(f"{d / ARRAYS_FILE}: arrays {nonfinite} hold NaN or inf")
    if any(np.iscomplexobj(arrays[k]) and np.any(arrays[k].imag) for k in ("A", "B", "K", "R")):
        raise ValueError(f"{d / ARRAYS_FILE}: A, B, K and R must be real")
    R = arrays["R"].real
    if not np.allclose(R, R.T) or np.linalg.eigvalsh(R).min() <= 0:
        raise ValueError(f"{d / ARRAYS_FILE}: R is not symmetric positive definite")
    digests.check()

    obj.A, obj.B, obj.K, obj.R = (arrays[k].real.astype(np.float64) for k in ("A", "B", "K", "R"))
    eig = arrays.get("eigenvalues")
    obj.eigenvalues = eig if eig is None or np.any(eig.imag) else eig.real
    if ff_index is not None:
        obj.ff_index, obj.ff_u = ff_index, arrays["ff_u"].real.astype(np.float64)
    if R_given:
        obj._R_given = obj.R
    obj.samples_used, obj.tuning_steps = counts["samples_used"], counts["tuning_steps"]
    obj.fit_seconds = fit_seconds
    obj.learning_curves = {
        k: [float("nan") if v is None else float(v) for v in vals] for k, vals in curves.items()
    }
    return obj
