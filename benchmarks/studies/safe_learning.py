"""Studies that train in the driver: Algorithm 2 from a small safe region (paper Fig. 8) and the
MC-dropout failure-probability map (paper Fig. 9), both on the 2-link with the paper's method.

Every plant sample is counted by the learner (`NI4C.plant_samples`: data queries plus the
closed-loop steps of Algorithm 2's own ROA checks). The evaluation on the head-to-head's shared
starts and on the slice map is judging, not learning, and is not counted.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from benchmarks.cells import Task, make_env, paper_slice
from benchmarks.studies.common import ROA_COLUMNS, Study, rec_row, save_figure, write_table
from benchmarks.suite_def import TWO_LINK
from ni4c_learn.io import atomic_write_json

__all__ = ["Algorithm2", "MCDropout"]


def _slice_starts(system: Any, sl: tuple[int, int], grid: int) -> tuple[np.ndarray, np.ndarray,
                                                                        np.ndarray]:
    box = system.roa_region
    gi = np.linspace(box[0, sl[0]], box[1, sl[0]], grid)
    gj = np.linspace(box[0, sl[1]], box[1, sl[1]], grid)
    mi, mj = np.meshgrid(gi, gj)  # rows along x_j
    x = np.tile(system.x_eq, (mi.size, 1))
    x[:, sl[0]], x[:, sl[1]] = mi.ravel(), mj.ravel()
    return x, gi, gj


def _box(system: Any, sl: tuple[int, int], scale: float, **kw: Any) -> Rectangle:
    tr = system.train_region
    c = system.x_eq
    lo = [c[k] + scale * (tr[0, k] - c[k]) for k in sl]
    hi = [c[k] + scale * (tr[1, k] - c[k]) for k in sl]
    return Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False, **kw)


class Algorithm2(Study):
    """ROA and plant samples round by round of `ni4c_learn.algorithm2.fit_iterative`."""

    name = "algorithm2"

    def tasks(self, ctx: Any) -> list[Task]:
        t = ctx.head_task(*TWO_LINK, "ni4c-paper")  # Algorithm 1 on the full box, for reference
        return [] if t is None else [t]

    def run(self, ctx: Any, folder: Path, records: list) -> dict:
        from ni4c_learn.judge.methods import get_method
        from ni4c_learn.judge.roa import estimate_roa

        s = self.settings(ctx)
        args = ctx.args
        env = make_env(*TWO_LINK)
        system = env.unwrapped.system
        sl = paper_slice(TWO_LINK[0], system)
        agent = get_method("ni4c-paper")(env, seed=ctx.seed)
        judged: list[dict[str, Any]] = []

        def roa_fn(env_, policy, **kw):
            res = estimate_roa(env_, policy, **kw)  # the learner's own check (counted)
            shared = estimate_roa(env_, policy, n=int(args.n_eval), seed=int(args.eval_seed),
                                  horizon=float(args.horizon))
            grid = estimate_roa(env_, policy, slice=sl, grid=int(args.grid),
                                horizon=float(args.horizon))
            judged.append({"shared": shared, "map": grid})
            return res

        hist = agent.fit_iterative(rounds=int(s["rounds"]), n_per_round=int(s["n_per_round"]),
                                   n_val=int(s["n_val"]), epochs=int(s["epochs"]),
                                   initial_scale=float(s["initial_scale"]), roa_fn=roa_fn,
                                   roa_n=int(s["roa_n"]), roa_horizon=float(s["roa_horizon"]),
                                   quiet=True)
        rows = []
        for h, j in zip(hist, judged, strict=True):
            sh = j["shared"]
            rows.append({"round": h["round"], "n_samples": h["n_samples"],
                         "plant_samples": h["samples_used"], "roa_steps": h["roa_steps"],
                         "roa_own": h["roa_fraction"], "roa": float(sh.fraction),
                         "roa_ci_lo": float(sh.ci95[0]), "roa_ci_hi": float(sh.ci95[1]),
                         "roa_inside_train": float(sh.fraction_inside_train),
                         "roa_outside_train": float(sh.fraction_outside_train)})
        ref = rec_row(records[0][1]) if records else {"status": "missing"}
        if ref.get("status") == "ok":
            rows.append({"round": "Algorithm 1 (full box, head-to-head)",
                         "n_samples": None, **{k: ref.get(k) for k in (
                             "plant_samples", "roa", "roa_ci_lo", "roa_ci_hi",
                             "roa_inside_train", "roa_outside_train")}})
        cols = [("round", "round"), ("n_samples", "training samples"),
                ("roa_own", "ROA (its own check)"), *ROA_COLUMNS]
        write_table(folder, "Algorithm 2 on the 2-link from a small safe region", cols, rows,
                    notes=[f"round 1 samples the training box shrunk by {s['initial_scale']} "
                           "around x_eq; later rounds sample around the starts the previous "
                           "policy stabilised.",
                           "plant samples: cumulative, data queries plus the closed-loop steps "
                           "of Algorithm 2's own ROA checks; ROA on the head-to-head's shared "
                           "starts (not counted)."],
                    meta={"settings": s, "slice": list(sl)})
        nr = len(judged)
        fig = Figure(figsize=(3.6 * nr + 3.6, 3.6), layout="constrained")
        axes = np.atleast_1d(fig.subplots(1, nr + 1))
        for k, (ax, j) in enumerate(zip(axes, judged, strict=False)):
            m = j["map"]
            gi, gj = (int(v) for v in m.grid_shape)
            x0 = np.asarray(m.x0)
            ax.imshow(np.asarray(m.success).reshape(gi, gj).T, origin="lower", aspect="auto",
                      extent=[x0[:, sl[0]].min(), x0[:, sl[0]].max(), x0[:, sl[1]].min(),
                              x0[:, sl[1]].max()], cmap="RdYlGn", vmin=0, vmax=1)
            ax.add_patch(_box(system, sl, float(s["initial_scale"]), ec="b", ls="-"))
            ax.add_patch(_box(system, sl, 1.0, ec="k", ls="--"))
            ax.set_title(f"round {k + 1}: ROA {rows[k]['roa']:.3f}", fontsize=9)
            ax.set_xlabel(system.state_names[sl[0]])
        axes[0].set_ylabel(system.state_names[sl[1]])
        ax = axes[-1]
        ax.plot([r["plant_samples"] for r in rows[:nr]], [r["roa"] for r in rows[:nr]], "o-")
        ax.set_xlabel("plant samples (cumulative)")
        ax.set_ylabel("ROA fraction (shared starts)")
        ax.set_title("blue: initial safe box; dashed: training box", fontsize=8)
        save_figure(fig, folder / self.figure)
        env.close()
        return {"rounds": nr}


class MCDropout(Study):
    """Failure probability over a 2-D slice of the 2-link under MC dropout (p, n_mc masks)."""

    name = "mc_dropout"

    def run(self, ctx: Any, folder: Path, records: list) -> dict:
        from ni4c_learn.judge.methods import get_method

        s = self.settings(ctx)
        args = ctx.args
        env = make_env(*TWO_LINK)
        system = env.unwrapped.system
        sl = paper_slice(TWO_LINK[0], system)
        factory = get_method("ni4c-paper")
        work = folder / "work"
        stamp = {"settings": s, "seed": ctx.seed, "horizon": float(args.horizon)}
        model = work / "model"
        try:  # resume: the trained model of an interrupted study with the same settings
            import json

            old = json.loads((work / "stamp.json").read_text())
            same = {k: old.get(k) for k in stamp} == json.loads(json.dumps(stamp))
            agent = factory.load(str(model), env) if same else None
            samples = int(old["plant_samples"])
        except (OSError, ValueError, KeyError):
            agent = None
        if agent is None:
            agent = factory(env, seed=ctx.seed, dropout=float(s["p"]))
            agent.fit_iterative(rounds=1, n_per_round=int(s["n_train"]), n_val=int(s["n_val"]),
                                epochs=int(s["epochs"]), initial_scale=float(s["initial_scale"]),
                                roa_n=50, roa_horizon=2.0, quiet=True)
            agent.save(str(model))
            samples = int(agent.plant_samples)
            atomic_write_json(work / "stamp.json", {**stamp, "plant_samples": samples})
        x, gi, gj = _slice_starts(system, sl, int(s["grid"]))
        p = agent.failure_probability(x, n_mc=int(s["n_mc"]), horizon=float(args.horizon),
                                seed=ctx.seed)
        grid = p.reshape(len(gj), len(gi))
        tr = system.train_region
        inside = np.all((x >= tr[0]) & (x <= tr[1]), axis=1)
        c = system.x_eq
        sc = float(s["initial_scale"])
        safe = np.all((x >= c + sc * (tr[0] - c)) & (x <= c + sc * (tr[1] - c)), axis=1)
        rows = []
        for name, mask in (("whole slice", np.ones_like(inside)), ("initial safe box", safe),
                           ("training box", inside), ("outside training box", ~inside)):
            q = p[mask]
            rows.append({"region": name, "starts": int(mask.sum()),
                         "mean_p_fail": float(q.mean()) if q.size else None,
                         "never_fails": float(np.mean(q == 0)) if q.size else None,
                         "p_fail_le_0.1": float(np.mean(q <= 0.1)) if q.size else None,
                         "always_fails": float(np.mean(q == 1)) if q.size else None})
        cols = [("region", "region"), ("starts", "grid starts"), ("mean_p_fail", "mean P(fail)"),
                ("never_fails", "P(fail) = 0"), ("p_fail_le_0.1", "P(fail) ≤ 0.1"),
                ("always_fails", "P(fail) = 1")]
        write_table(folder, f"MC dropout (p={s['p']}, {s['n_mc']} masks per start) on the "
                    "2-link", cols, rows, notes=[
                        f"trained as round 1 of Algorithm 2 (training box shrunk by {sc}; "
                        f"{samples} plant samples); "
                        f"slice {system.state_names[sl[0]]}–{system.state_names[sl[1]]}, "
                        f"{len(gi)}×{len(gj)} grid over the ROA box, other coordinates at x_eq."],
                    meta={"settings": s, "slice": list(sl)})
        atomic_write_json(folder / "failure_map.json", {"xi": gi, "xj": gj, "p_fail": grid,
                                                       "slice": list(sl)})
        fig = Figure(figsize=(5.6, 4.6), layout="constrained")
        ax = fig.subplots()
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap="magma_r", vmin=0, vmax=1,
                       extent=[gi[0], gi[-1], gj[0], gj[-1]])
        fig.colorbar(im, ax=ax, label="failure probability")
        ax.add_patch(_box(system, sl, sc, ec="b", ls="-"))
        ax.add_patch(_box(system, sl, 1.0, ec="k", ls="--"))
        ax.set_xlabel(system.state_names[sl[0]])
        ax.set_ylabel(system.state_names[sl[1]])
        ax.set_title(f"MC dropout p={s['p']}, {s['n_mc']} simulations per start\n"
                     "blue: data region; dashed: training box", fontsize=9)
        save_figure(fig, folder / self.figure)
        env.close()
        return {"plant_samples": samples}
