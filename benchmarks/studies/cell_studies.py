"""Studies made of bench cells: sample efficiency, the α sweep and the depth ablation.

Each builds its cells from the head-to-head task of the same plant and method (the same ROA
starts, horizon and versions) with another budget or option; a cell equal to a head-to-head
cell is that cell. Plant samples are every method's own ``plant_samples`` (NI4C: its black-box
queries; PPO: env steps plus its checkpoint-selection rollouts; LQR: its finite differences plus
the closed-loop simulation of its R search).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from benchmarks.cells import Task
from benchmarks.scale import sweep_label
from benchmarks.studies.common import (
    ROA_COLUMNS,
    Study,
    load_arrays,
    plant_label,
    rec_row,
    save_figure,
    spec_of,
    variant,
    write_table,
)

__all__ = ["SampleEfficiency", "AlphaSweep", "DepthAblation"]


def _plants(ctx: Any, which: Any) -> list[tuple[str, dict[str, Any]]]:
    if which == "all":
        out: list[tuple[str, dict[str, Any]]] = []
        for t in ctx.head:
            p = (t.env_id, dict(t.env_kwargs))
            if p not in out:
                out.append(p)
        return out
    return [(e, dict(k)) for e, k in which]


class SampleEfficiency(Study):
    """ROA against plant samples: NI4C at several data sizes, PPO at several step budgets, LQR."""

    name = "sample_efficiency"

    def _points(self, ctx: Any) -> list[tuple[Task, dict[str, Any]]]:
        s = self.settings(ctx)
        folder = ctx.out / "studies" / self.name
        pts: list[tuple[Task, dict[str, Any]]] = []
        for env_id, kw in _plants(ctx, s["plants"]):
            for m in s["ni4c_methods"]:
                base = ctx.head_task(env_id, kw, m)
                if base is None:
                    continue
                for n in s["ni4c_n_train"]:
                    t = variant(base, folder, sweep_label(m, {"n_train": n}),
                                budget={"n_train": int(n), "n_val": max(1, int(n) // 2)})
                    pts.append((t, {"method": m, "budget": f"n_train={n}"}))
            base = ctx.head_task(env_id, kw, "ppo")
            if base is not None:
                for steps in s["ppo_steps"]:
                    t = variant(base, folder, sweep_label("ppo", {"steps": steps}),
                                budget={"total_timesteps": int(steps)})
                    pts.append((t, {"method": "ppo", "budget": f"env steps={steps}"}))
            base = ctx.head_task(env_id, kw, "lqr")
            if base is not None:
                pts.append((base, {"method": "lqr", "budget": "head-to-head"}))
        return pts

    def tasks(self, ctx: Any) -> list[Task]:
        return [t for t, _ in self._points(ctx)]

    def run(self, ctx: Any, folder: Path, records: list) -> dict:
        rows = []
        for (task, info), (_, rec) in zip(self._points(ctx), records, strict=True):
            rows.append({"plant": plant_label(task.env_id, dict(task.env_kwargs)), **info,
                         **rec_row(rec)})
        cols = [("plant", "plant"), ("method", "method"), ("budget", "budget"), *ROA_COLUMNS]
        write_table(folder, "Sample efficiency: ROA against plant samples", cols, rows, notes=[
            "plant samples: each method's own count of true-plant samples (data queries or env "
            "steps, plus any simulation it used to tune or select itself).",
            "NI4C: n_train black-box samples plus n_val = n_train/2 (two queries each).",
            f"level `{ctx.level}`, seed {ctx.seed}; ROA on the head-to-head's shared starts."])
        plants = list(dict.fromkeys(r["plant"] for r in rows))
        fig = Figure(figsize=(5.2 * max(1, len(plants)), 4.2), layout="constrained")
        axes = np.atleast_1d(fig.subplots(1, max(1, len(plants))))
        for ax, plant in zip(axes, plants, strict=False):
            for m in dict.fromkeys(r["method"] for r in rows if r["plant"] == plant):
                pts = [r for r in rows if r["plant"] == plant and r["method"] == m
                       and r.get("roa") is not None and r.get("plant_samples")]
                if not pts:
                    continue
                pts.sort(key=lambda r: r["plant_samples"])
                x = np.array([r["plant_samples"] for r in pts], dtype=float)
                y = np.array([r["roa"] for r in pts])
                err = np.clip(np.array([[r["roa"] - (r["roa_ci_lo"] or r["roa"]) for r in pts],
                                        [(r["roa_ci_hi"] or r["roa"]) - r["roa"] for r in pts]]),
                              0.0, None)
                ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=m)
            ax.set_xscale("log")
            ax.set_ylim(-0.02, 1.02)
            ax.set_xlabel("plant samples")
            ax.set_ylabel("ROA fraction")
            ax.set_title(plant, fontsize=9)
            ax.legend(fontsize=8)
        save_figure(fig, folder / self.figure)
        return {"rows": len(rows)}


def _settle(t: np.ndarray, y: np.ndarray, band: float = 0.05) -> tuple[float | None, float | None]:
    """Overshoot (fraction of the initial deviation beyond 0 on the other side) and 5% settling
    time of a scalar response ``y`` towards 0 (None where it never settles or diverged)."""
    if y.size == 0 or not np.isfinite(y[0]) or y[0] == 0:
        return None, None
    y0 = abs(float(y[0]))
    if not np.all(np.isfinite(y)):
        return None, None
    over = float(max(0.0, np.max(-np.sign(y[0]) * y) / y0))
    outside = np.nonzero(np.abs(y) > band * y0)[0]
    if outside.size == 0:
        return over, 0.0
    k = int(outside[-1]) + 1
    return over, (float(t[k]) if k < t.size else None)


def _response_rows(task: Task, x_eq: np.ndarray) -> dict[str, Any]:
    arr = load_arrays(task)
    if "resp_x" not in arr or task.eval.slice is None:
        return {}
    i = task.eval.slice[0]
    over, ts = _settle(arr["resp_t"], arr["resp_x"][:, i] - float(x_eq[i]))
    return {"overshoot": over, "settling_s": ts}


class _OptionSweep(Study):
    """A sweep of one NI4C option over plants (the values per plant from `values`)."""

    option = ""

    def values(self, ctx: Any, spec: dict[str, Any]) -> list[tuple[Any, str, bool]]:
        """``[(value, label, is_default)]`` for one plant."""
        raise NotImplementedError

    def _points(self, ctx: Any) -> list[tuple[Task, dict[str, Any]]]:
        s = self.settings(ctx)
        folder = ctx.out / "studies" / self.name
        pts = []
        for env_id, kw in _plants(ctx, s["plants"]):
            base = ctx.head_task(env_id, kw, s["method"])
            spec = spec_of(ctx, env_id, kw)
            if base is None or spec is None:
                continue
            for value, label, default in self.values(ctx, spec):
                opts = {} if default else {self.option: value}
                t = variant(base, folder, sweep_label(s["method"], {self.option: value}),
                            options=opts)
                pts.append((t, {"method": s["method"], self.option: value, "setting": label}))
        return pts

    def tasks(self, ctx: Any) -> list[Task]:
        return [t for t, _ in self._points(ctx)]

    def _rows(self, ctx: Any, records: list) -> list[tuple[Task, dict[str, Any]]]:
        out = []
        for (task, info), (_, rec) in zip(self._points(ctx), records, strict=True):
            row = {"plant": plant_label(task.env_id, dict(task.env_kwargs)), **info,
                   **rec_row(rec)}
            spec = spec_of(ctx, task.env_id, dict(task.env_kwargs))
            if row["status"] == "ok" and spec is not None:
                row.update(_response_rows(task, spec["system"].x_eq))
            out.append((task, row))
        return out


class AlphaSweep(_OptionSweep):
    """ROA and closed-loop response of the paper's method for α at multiples of the plant's."""

    name = "alpha"
    option = "alpha"

    def values(self, ctx: Any, spec: dict[str, Any]) -> list[tuple[Any, str, bool]]:
        a0 = spec["system"].alpha
        if a0 is None:
            return []
        return [(round(float(a0) * f, 6), f"{f:g} × α_plant", f == 1.0)
                for f in self.settings(ctx)["factors"]]

    def run(self, ctx: Any, folder: Path, records: list) -> dict:
        pairs = self._rows(ctx, records)
        rows = [r for _, r in pairs]
        cols = [("plant", "plant"), ("alpha", "α"), ("setting", "setting"), *ROA_COLUMNS[:4],
                ("overshoot", "overshoot"), ("settling_s", "5% settling [s]")]
        write_table(folder, f"α sweep ({self.settings(ctx)['method']})", cols, rows, notes=[
            "response: the head-to-head's common start (60% of the training box in the slice's "
            "first coordinate); overshoot and settling time of that coordinate.",
            f"level `{ctx.level}`, seed {ctx.seed}; 1 × α_plant is the head-to-head cell."])
        plants = list(dict.fromkeys(r["plant"] for r in rows))
        ncol = min(3, max(1, len(plants)))
        nrow = int(np.ceil(max(1, len(plants)) / ncol))
        fig = Figure(figsize=(4.6 * ncol, 3.4 * nrow), layout="constrained")
        axes = np.atleast_1d(fig.subplots(nrow, ncol)).ravel()
        for ax, plant in zip(axes, plants, strict=False):
            for task, row in pairs:
                if row["plant"] != plant or row["status"] != "ok":
                    continue
                arr = load_arrays(task)
                if "resp_x" in arr and task.eval.slice is not None:
                    i = task.eval.slice[0]
                    ax.plot(arr["resp_t"], arr["resp_x"][:, i],
                            label=f"α={row['alpha']:g} (ROA {row['roa']:.2f})")
            ax.set_title(plant, fontsize=9)
            ax.set_xlabel("t [s]")
            ax.legend(fontsize=7)
        for ax in axes[len(plants):]:
            ax.set_visible(False)
        save_figure(fig, folder / self.figure)
        return {"rows": len(rows)}


class DepthAblation(_OptionSweep):
    """ROA with 2 against 3 hidden layers in every network."""

    name = "depth"
    option = "depth"

    def values(self, ctx: Any, spec: dict[str, Any]) -> list[tuple[Any, str, bool]]:
        from benchmarks.cells import make_env
        from ni4c_learn.judge.methods import get_method

        s = self.settings(ctx)
        env = make_env(spec["id"], spec["kwargs"])
        default = get_method(s["method"])(env, seed=0).config.networks.depth
        env.close()
        return [(int(d), f"{d} hidden layers", int(d) == int(default)) for d in s["depths"]]

    def run(self, ctx: Any, folder: Path, records: list) -> dict:
        rows = [r for _, r in self._rows(ctx, records)]
        cols = [("plant", "plant"), ("depth", "hidden layers"), *ROA_COLUMNS[:4]]
        write_table(folder, f"Depth ablation ({self.settings(ctx)['method']})", cols, rows,
                    notes=[f"level `{ctx.level}`, seed {ctx.seed}; the default depth is the "
                           "head-to-head cell."])
        plants = list(dict.fromkeys(r["plant"] for r in rows))
        fig = Figure(figsize=(max(4.0, 2.6 * len(plants)), 3.6), layout="constrained")
        ax = fig.subplots()
        depths = sorted({r["depth"] for r in rows})
        w = 0.8 / max(1, len(depths))
        for k, d in enumerate(depths):
            ys = [next((r.get("roa") for r in rows if r["plant"] == p and r["depth"] == d), None)
                  for p in plants]
            ax.bar(np.arange(len(plants)) + k * w, [np.nan if y is None else y for y in ys], w,
                   label=f"{d} hidden layers")
        ax.set_xticks(np.arange(len(plants)) + w * (len(depths) - 1) / 2, plants, fontsize=8)
        ax.set_ylabel("ROA fraction")
        ax.set_ylim(0, 1.02)
        ax.legend(fontsize=8)
        save_figure(fig, folder / self.figure)
        return {"rows": len(rows)}
