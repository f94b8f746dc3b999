"""Figures of `ni4c-bench` (matplotlib, Agg, PNG), drawn from the cell records of one table.

- ``roa_maps.png``: the ROA of every method side by side on the run's 2-D slice (the other
  coordinates at x_eq), training region outlined, the certified set ``{V <= c}`` on the slice
  (the cell's ``map_certified``) drawn as a blue boundary (dotted in the overlay panel).
- ``responses.png``: closed-loop responses of every method from one common start (the slice's
  coordinates against time, and the actions).
- ``phase_portrait.png``: NI4C's ROA on the slice with streamlines of the *true* closed loop
  ``f(x, π(x))`` (the first method with a map if NI4C is not in the run).
- ``learning_curves.png``: every method's ``learning_curves``, one panel per method, all seeds.

Each method is shown with its first successfully finished seed (maps, responses, portrait).
No pyplot: figures are `matplotlib.figure.Figure` objects rendered by the Agg canvas, so importing
this module changes no global matplotlib state.
"""

from __future__ import annotations

import io
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from ni4c_learn.io import atomic_write_bytes

__all__ = [
    "make_figures",
    "plot_roa_maps",
    "plot_responses",
    "plot_phase_portrait",
    "plot_learning_curves",
]


def _save(fig: Figure, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())
    return path


def _arrays(env_dir: Path, rec: dict[str, Any]) -> dict[str, np.ndarray] | None:
    """The arrays of a finished cell record (``env_dir/cells/<rec["arrays"]>``), or None."""
    if rec.get("status") != "ok" or not rec.get("arrays"):
        return None
    try:
        with np.load(Path(env_dir) / "cells" / str(rec["arrays"])) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError):
        return None


def _representatives(env_dir: Path, recs: Sequence[dict[str, Any]]
                     ) -> dict[str, tuple[dict, dict, int]]:
    """First finished seed of every method: ``{method: (record, arrays, seed)}``."""
    out: dict[str, tuple[dict, dict, int]] = {}
    for rec in recs:
        method = str(rec.get("method"))
        if method in out:
            continue
        arrays = _arrays(env_dir, rec)
        if arrays is not None:
            out[method] = (rec, arrays, int(rec.get("seed") or 0))
    return out


def _grid_cols(n: int, max_cols: int = 4) -> tuple[int, int]:
    cols = min(n, max_cols)
    return int(math.ceil(n / cols)), cols


def _train_rect(system: Any, sl: tuple[int, int]) -> Rectangle:
    box = system.train_region
    i, j = sl
    return Rectangle((box[0, i], box[0, j]), box[1, i] - box[0, i], box[1, j] - box[0, j],
                     fill=False, edgecolor="white", linestyle="--", linewidth=1.5,
                     label="training region")


def _extent(arrays: dict[str, np.ndarray]) -> list[float]:
    xi, xj = arrays["map_xi"], arrays["map_xj"]
    di = (xi[1] - xi[0]) / 2 if xi.size > 1 else 0.5
    dj = (xj[1] - xj[0]) / 2 if xj.size > 1 else 0.5
    return [xi[0] - di, xi[-1] + di, xj[0] - dj, xj[-1] + dj]


def _names(system: Any, sl: tuple[int, int]) -> tuple[str, str]:
    return system.state_names[sl[0]], system.state_names[sl[1]]


def _draw_certified(ax: Any, arrays: dict[str, np.ndarray], color: str, style: str) -> bool:
    """The boundary of the certified set on the slice (``map_certified``); False if there is
    none to draw (no certificate, or empty on the slice)."""
    cert = arrays.get("map_certified")
    if cert is None or min(cert.shape) < 2 or not np.any(cert > 0.5):
        return False
    grid = np.nan_to_num(cert.astype(np.float64), nan=0.0)
    if grid.min() > 0.5:  # the whole slice is certified: outline it
        ext = _extent(arrays)
        ax.add_patch(Rectangle((ext[0], ext[2]), ext[1] - ext[0], ext[3] - ext[2], fill=False,
                               edgecolor=color, linestyle=style, linewidth=1.5))
        return True
    ax.contour(arrays["map_xi"], arrays["map_xj"], grid, levels=[0.5], colors=color,
               linestyles=style, linewidths=1.5)
    return True


def _cert_label(rec: dict[str, Any]) -> str:
    cert = rec.get("certified") or {}
    if not cert:
        return ""
    if cert.get("error"):
        return ", certificate failed"
    frac = cert.get("fraction")
    return "" if frac is None else f", certified {frac:.3f}"


def plot_roa_maps(reps: dict[str, tuple[dict, dict, int]], system: Any, sl: tuple[int, int],
                  title: str, path: Path) -> Path | None:
    """ROA maps of every method on the slice, side by side (green = stabilised)."""
    items = [(m, r) for m, r in reps.items() if "map_success" in r[1]]
    if not items:
        return None
    overlay = len(items) > 1
    rows, cols = _grid_cols(len(items) + int(overlay))
    fig = Figure(figsize=(3.6 * cols, 3.3 * rows + 0.4), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    ni, nj = _names(system, sl)
    for ax in axes.ravel()[len(items) + int(overlay):]:
        ax.set_visible(False)
    for ax, (method, (rec, arrays, seed)) in zip(axes.ravel(), items, strict=False):
        ax.imshow(arrays["map_success"], origin="lower", extent=_extent(arrays), aspect="auto",
                  cmap="RdYlGn", vmin=0.0, vmax=1.0, interpolation="nearest")
        ax.add_patch(_train_rect(system, sl))
        drawn = _draw_certified(ax, arrays, "blue", "-")
        frac = (rec.get("roa_slice") or {}).get("fraction")
        full = (rec.get("roa") or {}).get("fraction")
        sub = f"slice {frac:.3f}" if frac is not None else ""
        if full is not None:
            sub += f", full box {full:.3f}"
        sub += _cert_label(rec)
        if drawn:
            ax.legend(handles=[Line2D([], [], color="blue", label="certified {V ≤ c}")],
                      fontsize=7, loc="lower right")
        ax.set_title(f"{method} (seed {seed})\n{sub}", fontsize=9)
        ax.set_xlabel(ni)
        ax.set_ylabel(nj)
    if overlay:  # the paper's view: every method's ROA boundary in one panel
        ax = axes.ravel()[len(items)]
        handles = []
        for m_idx, (method, (_rec, arrays, _seed)) in enumerate(items):
            grid = np.nan_to_num(arrays["map_success"], nan=0.0)
            color = f"C{m_idx % 10}"
            if 0.0 < grid.mean() < 1.0 and min(grid.shape) > 1:
                ax.contour(arrays["map_xi"], arrays["map_xj"], grid, levels=[0.5], colors=color)
            handles.append(Line2D([], [], color=color,
                                  label=f"{method} ({100 * grid.mean():.1f}% of slice)"))
            if _draw_certified(ax, arrays, color, ":"):
                handles.append(Line2D([], [], color=color, linestyle=":",
                                      label=f"{method} certified"))
        ax.add_patch(_train_rect(system, sl))
        ax.patches[-1].set_edgecolor("k")
        ext = _extent(items[0][1][1])
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.legend(handles=handles, fontsize=7, loc="best")
        ax.set_title("ROA boundaries (all methods)", fontsize=9)
        ax.set_xlabel(ni)
        ax.set_ylabel(nj)
    fig.suptitle(f"{title}: ROA on the ({ni}, {nj}) slice", fontsize=10)
    return _save(fig, path)


def plot_responses(reps: dict[str, tuple[dict, dict, int]], system: Any, sl: tuple[int, int] | None,
                   title: str, path: Path) -> Path | None:
    """Closed-loop responses of every method from the common start."""
    items = [(m, r) for m, r in reps.items() if "resp_x" in r[1]]
    if not items:
        return None
    coords = list(sl) if sl is not None else [int(system.error_indices[0])]
    nrow = len(coords) + 1
    fig = Figure(figsize=(7.0, 2.2 * nrow + 0.4), layout="constrained")
    axes = fig.subplots(nrow, 1, sharex=True, squeeze=False)[:, 0]
    styles = ["-", "--", ":", "-."]
    for m_idx, (method, (_rec, arrays, seed)) in enumerate(items):
        color = f"C{m_idx % 10}"
        t, xs, us = arrays["resp_t"], arrays["resp_x"].copy(), arrays["resp_u"]
        ok = np.isfinite(xs).all(axis=1)
        for c in system.angle_indices:  # show angles continuous (no jumps at ±π)
            xs[ok, c] = np.unwrap(xs[ok, c])
        for ax, c in zip(axes[:-1], coords, strict=True):
            ax.plot(t, xs[:, c], color=color, label=f"{method} (seed {seed})")
        for k in range(us.shape[1]):
            axes[-1].plot(t[:-1], us[:, k], styles[k % len(styles)], color=color,
                          label=f"{method} {system.action_names[k]}" if us.shape[1] > 1 else method)
    for ax, c in zip(axes[:-1], coords, strict=True):
        ax.axhline(system.x_eq[c], color="k", linewidth=0.6, linestyle=":")
        ax.set_ylabel(system.state_names[c])
    axes[0].legend(fontsize=8, loc="best")
    axes[-1].set_ylabel("action")
    axes[-1].set_xlabel("time [s]")
    if items[0][1][1]["resp_u"].shape[1] > 1:
        axes[-1].legend(fontsize=7, loc="best", ncol=2)
    x0 = items[0][1][1]["resp_x"][0]
    start = ", ".join(f"{system.state_names[k]}={x0[k]:.2f}" for k in range(len(x0)))
    fig.suptitle(f"{title}: closed loop from {start}\n(angles unwrapped; curves end where a run "
                 "leaves X)",
                 fontsize=9)
    return _save(fig, path)


def plot_phase_portrait(reps: dict[str, tuple[dict, dict, int]], system: Any, sl: tuple[int, int],
                        title: str, path: Path, method: str = "ni4c") -> Path | None:
    """ROA of ``method`` with streamlines of the true closed loop f(x, π(x)) on the slice."""
    if method not in reps or "field_ui" not in reps[method][1]:
        method = next((m for m, r in reps.items() if "field_ui" in r[1]), "")
        if not method:
            return None
    rec, arrays, seed = reps[method]
    fig = Figure(figsize=(5.6, 4.8), layout="constrained")
    ax = fig.subplots()
    if "map_success" in arrays:
        ax.imshow(arrays["map_success"], origin="lower", extent=_extent(arrays), aspect="auto",
                  cmap="RdYlGn", vmin=0.0, vmax=1.0, alpha=0.45, interpolation="nearest")
    gi, gj = arrays["field_xi"], arrays["field_xj"]
    ui = np.nan_to_num(arrays["field_ui"], nan=0.0, posinf=0.0, neginf=0.0)
    uj = np.nan_to_num(arrays["field_uj"], nan=0.0, posinf=0.0, neginf=0.0)
    speed = np.hypot(ui, uj)
    if np.any(speed > 0):
        ax.streamplot(gi, gj, ui, uj, color="0.15", density=1.2, linewidth=0.7, arrowsize=0.8)
    rect = _train_rect(system, sl)
    rect.set_edgecolor("k")
    ax.add_patch(rect)
    ax.plot([system.x_eq[sl[0]]], [system.x_eq[sl[1]]], "k*", markersize=9)
    ni, nj = _names(system, sl)
    ax.set_xlim(gi[0], gi[-1])
    ax.set_ylim(gj[0], gj[-1])
    ax.set_xlabel(ni)
    ax.set_ylabel(nj)
    ax.set_title(f"{title}: {method} (seed {seed}), true closed loop f(x, π(x))\n"
                 "green: stabilised starts; dashed: training region", fontsize=9)
    return _save(fig, path)


X_SUFFIXES = ("/timesteps", "/r", "/steps", "/episodes")


def _curve_panels(per_seed: list[tuple[int, dict[str, list[float]]]]) -> dict[str, list[str]]:
    """Group a method's curve keys into panels: train/val variants of one quantity share a panel
    (``stage1/train_loss`` + ``stage1/val_loss`` -> ``stage1/loss``); x-axis keys are left out."""
    keys = sorted({k for _, c in per_seed for k in c})
    panels: dict[str, list[str]] = {}
    for k in keys:
        if k.endswith(X_SUFFIXES):
            continue
        group = k.replace("train_", "").replace("val_", "").replace("/train", "").replace(
            "/val", "")
        panels.setdefault(group, []).append(k)
    return panels


def _x_for(c: dict[str, list[float]], key: str, n: int) -> tuple[np.ndarray, str | None]:
    prefix = key.rsplit("/", 1)[0] + "/" if "/" in key else ""
    for suffix in X_SUFFIXES:
        xk = prefix + suffix.lstrip("/")
        if xk in c and len(c[xk]) == n:
            return np.asarray(c[xk], dtype=float), xk
    return np.arange(n, dtype=float), None


def plot_learning_curves(curves: dict[str, list[tuple[int, dict[str, list[float]]]]], title: str,
                         path: Path) -> Path | None:
    """One panel per (method, quantity): train and validation together, one line style per seed;
    curves are drawn against their own x-axis key (``*/timesteps``, LQR's ``select/r``) if any."""
    panels = [(m, g, ks, per_seed) for m, per_seed in curves.items()
              for g, ks in _curve_panels(per_seed).items()]
    if not panels:
        return None
    rows, cols = _grid_cols(len(panels), 3)
    fig = Figure(figsize=(4.4 * cols, 3.2 * rows + 0.4), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax in axes.ravel()[len(panels):]:
        ax.set_visible(False)
    styles = ["-", "--", ":", "-."]
    for ax, (method, group, keys, per_seed) in zip(axes.ravel(), panels, strict=False):
        positive, xlabel, logx = True, "epoch / update", False
        for s_idx, (seed, c) in enumerate(per_seed):
            for k_idx, k in enumerate(keys):
                vals = np.asarray([np.nan if v is None else v for v in c.get(k, [])], dtype=float)
                if vals.size == 0:
                    continue
                x, xk = _x_for(c, k, vals.size)
                if xk is not None:
                    xlabel = xk
                    logx = xk.endswith("/r") and bool(np.all(x > 0))
                finite = vals[np.isfinite(vals)]
                positive &= bool(finite.size and np.all(finite > 0))
                label = k if len(per_seed) == 1 else f"{k} (seed {seed})"
                ax.plot(x, vals, styles[s_idx % len(styles)], color=f"C{k_idx % 10}",
                        marker="o" if vals.size <= 20 else None, markersize=3, label=label)
        if positive and "loss" in group:
            ax.set_yscale("log")
        if logx:
            ax.set_xscale("log")
        ax.set_title(f"{method}: {group}", fontsize=9)
        ax.set_xlabel(xlabel)
        ax.legend(fontsize=6, loc="best")
    fig.suptitle(f"{title}: learning curves", fontsize=10)
    return _save(fig, path)


def make_figures(
    env_dir: Path, spec: dict[str, Any], recs: Sequence[dict[str, Any]]
) -> list[Path]:
    """Draw every figure of one env from its cell records (those of the table, arrays read from
    ``env_dir/cells``); returns the PNGs written. When a finished method has no arrays on disk
    (a record kept without them), only the learning curves (from the records) are drawn."""
    env_dir = Path(env_dir)
    system = spec["system"]
    sl = next(((r.get("eval") or {}).get("slice") for r in recs if r.get("eval")), None)
    sl = None if sl is None else (int(sl[0]), int(sl[1]))
    kw = ", ".join(f"{k}={v!r}" for k, v in sorted(spec["kwargs"].items()))
    title = spec["id"] + (f" ({kw})" if kw else "")
    reps = _representatives(env_dir, recs)
    written: list[Path | None] = []
    absent = sorted({str(r.get("method")) for r in recs if r.get("status") == "ok"} - set(reps))
    if absent:  # a record kept without its arrays: the earlier figures stay as they are
        print(f"note: {spec['tag']}: no arrays on disk for {', '.join(absent)}; the ROA maps, "
              "phase portrait and responses are not redrawn", file=sys.stderr)
    else:
        if sl is not None:
            written.append(plot_roa_maps(reps, system, sl, title, env_dir / "roa_maps.png"))
            written.append(plot_phase_portrait(reps, system, sl, title,
                                               env_dir / "phase_portrait.png"))
        written.append(plot_responses(reps, system, sl, title, env_dir / "responses.png"))
    curves: dict[str, list[tuple[int, dict[str, list[float]]]]] = {}
    for rec in recs:
        if rec.get("status") == "ok":
            curves.setdefault(str(rec.get("method")), []).append(
                (int(rec.get("seed") or 0), rec.get("learning_curves") or {}))
    written.append(plot_learning_curves(curves, title, env_dir / "learning_curves.png"))
    return [p for p in written if p is not None]
