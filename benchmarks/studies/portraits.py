"""Studies drawn from networks and saved models: the random-weight Theorem-1 hypothesis (paper
Fig. 3) and the 2-link tracking trajectories (paper Fig. 7)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from benchmarks.cells import Task, make_env, simulate
from benchmarks.studies.common import Study, fmt, load_policy, rec_row, save_figure, write_table
from benchmarks.suite_def import TRACK

__all__ = ["RandomWeights", "Tracking"]

PLANT_2D = ("NLinkPendulum-v0", {"n": 1})  # a two-dimensional plant, x = [θ, ω]


def _rk4(field, x: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """States (steps + 1, B, 2) of ``x' = field(x)`` by RK4 (no wrapping: a plain ODE)."""
    out = [x]
    for _ in range(steps):
        k1 = field(x)
        k2 = field(x + 0.5 * dt * k1)
        k3 = field(x + 0.5 * dt * k2)
        k4 = field(x + dt * k3)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        x = np.where(np.isfinite(x), x, np.nan)
        out.append(x)
    return np.stack(out)


class RandomWeights(Study):
    """Untrained networks on a 2-D plant: a plain random MLP's field against NI4C's Theorem-1
    hypothesis ``f_s`` with random weights (the paper's networks, preset ``"paper"``)."""

    name = "random_weights"

    def run(self, ctx: Any, folder: Path, records: list) -> dict:
        import torch

        from ni4c_learn.judge.methods import get_method

        s = self.settings(ctx)
        env = make_env(*PLANT_2D)
        system = env.unwrapped.system
        box = system.train_region
        rows, fields = [], {}
        for seed in s["seeds"]:
            agent = get_method("ni4c-paper")(env, seed=int(seed))  # random weights, no fit
            fs = agent.model.fs  # the Theorem-1 hypothesis f_s(x) on the error rows
            Q = np.asarray(agent.lyapunov_function().S, dtype=np.float64)  # V = eᵀQe
            cfg = agent.config.networks
            given_alpha = agent.config.lyapunov.alpha
            alpha = float(given_alpha if given_alpha is not None else system.alpha)
            torch.manual_seed(int(seed))
            layers: list[torch.nn.Module] = []
            width = 2
            for _ in range(int(cfg.depth)):
                layers += [torch.nn.Linear(width, int(cfg.hidden)), torch.nn.ReLU()]
                width = int(cfg.hidden)
            plain = torch.nn.Sequential(*layers, torch.nn.Linear(width, 2))
            scale = 0.5 * (box[1] - box[0])

            def f_stable(x: np.ndarray, fs=fs) -> np.ndarray:
                with torch.no_grad():
                    return fs(torch.as_tensor(x, dtype=torch.float32)).double().numpy()

            def f_plain(x: np.ndarray, plain=plain, scale=scale) -> np.ndarray:
                with torch.no_grad():  # inputs normalised to the box, outputs to its size
                    y = plain(torch.as_tensor(x / scale, dtype=torch.float32)).double().numpy()
                return y * scale

            theta = np.linspace(0, 2 * np.pi, int(s["starts"]), endpoint=False)
            x0 = np.stack([box[1, 0] * np.cos(theta), box[1, 1] * np.sin(theta)], axis=1)
            steps = int(round(float(s["seconds"]) / system.dt))
            g = np.linspace(box[0], box[1], int(s["grid"]))
            mi, mj = np.meshgrid(g[:, 0], g[:, 1])
            xg = np.stack([mi.ravel(), mj.ravel()], axis=1)
            for kind, field in (("plain random MLP", f_plain), ("Theorem-1 f_s (random)",
                                                                  f_stable)):
                traj = _rk4(field, x0, system.dt, steps)
                end = np.nan_to_num(traj[-1], nan=1e9)
                v0 = np.einsum("bi,ij,bj->b", x0, Q, x0)
                v1 = np.einsum("bi,ij,bj->b", end, Q, end)
                # Theorem 1's bound V(x_T) <= V(x_0) exp(-alpha T), with 1% slack
                conv = float(np.mean(v1 <= 1.01 * v0 * np.exp(-alpha * steps * system.dt)))
                fx = field(xg)
                vdot = np.einsum("bi,ij,bj->b", 2 * xg, Q, fx)
                v = np.einsum("bi,ij,bj->b", xg, Q, xg)
                margin = float(np.max(vdot + alpha * v))
                rows.append({"seed": int(seed), "field": kind, "converged": conv,
                             "max_vdot_plus_alpha_v": margin, "alpha": alpha})
                if seed == s["seeds"][0]:
                    fields[kind] = (mi, mj, fx[:, 0].reshape(mi.shape),
                                    fx[:, 1].reshape(mi.shape), traj)
        env.close()
        cols = [("seed", "seed"), ("field", "field"), ("converged", "starts decayed at rate α"),
                ("max_vdot_plus_alpha_v", "max(∇V·f + αV) on the grid")]
        write_table(folder, "Random weights: Theorem-1 hypothesis against a plain MLP", cols,
                    rows, notes=[
                        f"plant {PLANT_2D[0]} n=1 (x = [θ, ω]); untrained networks of the paper's "
                        "shape; starts on the training box's inscribed ellipse; decayed: V at the "
                        "horizon T within Theorem 1's bound V(x_0)·exp(−αT) (1% slack).",
                        "Theorem 1 guarantees max(∇V·f_s + αV) ≤ 0 (up to float32 rounding); "
                        "a plain MLP has no such bound."])
        fig = Figure(figsize=(10.4, 4.6), layout="constrained")
        for ax, (kind, (mi, mj, ui, uj, traj)) in zip(fig.subplots(1, 2), fields.items(),
                                                      strict=False):
            ax.streamplot(mi, mj, ui, uj, color="0.55", density=1.1, linewidth=0.6)
            for b in range(traj.shape[1]):
                ax.plot(traj[:, b, 0], traj[:, b, 1], lw=1.0)
            ax.plot([0], [0], "k*", markersize=9)
            ax.set_xlim(box[0, 0], box[1, 0])
            ax.set_ylim(box[0, 1], box[1, 1])
            ax.set_xlabel("x1 (θ)")
            ax.set_ylabel("x2 (ω)")
            ax.set_title(f"({'ab'[list(fields).index(kind)]}) {kind}", fontsize=9)
        save_figure(fig, folder / self.figure)
        return {"rows": len(rows)}


class Tracking(Study):
    """Reference against achieved link angles of every method's head-to-head tracking model."""

    name = "tracking"

    def tasks(self, ctx: Any) -> list[Task]:
        out = []
        for m in self.settings(ctx)["methods"]:
            t = ctx.head_task(TRACK[0], TRACK[1], m)
            if t is not None:
                out.append(t)
        return out

    def run(self, ctx: Any, folder: Path, records: list) -> dict:
        from ni4c_envs.n_link_pendulum_track import Reference

        s = self.settings(ctx)
        env = make_env(*TRACK)
        system = env.unwrapped.system
        p = system.params
        ref = Reference(p["reference_amplitudes"], p["reference_phases"], p["w0"])
        n = int(p["n"])
        steps = int(round(float(s["seconds"]) / system.dt))
        t = np.arange(steps + 1) * system.dt
        rows, curves = [], {}
        for task, rec in records:
            row = {"method": task.method, **rec_row(rec)}
            if row["status"] == "ok":
                policy = load_policy(task, env)
                x0 = np.array(task.eval.response_x0, dtype=np.float64)
                xs, _ = simulate(system, policy.policy, x0, steps)
                r = ref(xs[:, 2 * n])[0]
                theta = r + xs[:, :n]
                err = xs[:, :n]
                ok = np.all(np.isfinite(err))
                half = err[len(err) // 2:]
                row.update(stayed_in_X=bool(ok),
                           rms_error_late=float(np.sqrt(np.nanmean(half ** 2))) if ok else None,
                           max_error_late=float(np.nanmax(np.abs(half))) if ok else None)
                curves[task.method] = (r, theta)
            rows.append(row)
        env.close()
        cols = [("method", "method"), ("status", "status"), ("roa", "ROA (head-to-head)"),
                ("stayed_in_X", "stayed in X"), ("rms_error_late", "RMS angle error, 2nd half"),
                ("max_error_late", "max angle error, 2nd half")]
        write_table(folder, "2-link tracking: reference against achieved angles", cols, rows,
                    notes=[f"start: the head-to-head response start; {fmt(s['seconds'], 1)} s; "
                           "errors in rad over both links."])
        fig = Figure(figsize=(10.4, 3.8), layout="constrained")
        axes = np.atleast_1d(fig.subplots(1, n))
        for i, ax in enumerate(axes):
            drawn = False
            for m, (r, theta) in curves.items():
                if not drawn:
                    ax.plot(t, r[:, i], "k--", lw=1.6, label="reference")
                    drawn = True
                ax.plot(t, theta[:, i], lw=1.0, label=m)
            ax.set_xlabel("t [s]")
            ax.set_ylabel(f"θ{i + 1} [rad]")
            ax.legend(fontsize=7)
        save_figure(fig, folder / self.figure)
        return {"rows": len(rows)}
