"""The bench's rule columns: ``certified`` (per cell, tables, map), ``roa_loose`` and the
cart-pole's pole-only ROA, and the selectable map slice.

Known answers: on ``dx/dt = -x`` (u enters additively, the method applies u = 0) with the method's
own ``V = x1^2 + 4 x2^2`` and X = the ROA box = [-2, 2]^2, V decreases everywhere, so the
certified level is the containment level c = 4 (the ellipse with semi-axes 2 and 1), its volume
fraction pi/8 and the slice map of the certificate the grid points with ``x1^2 + 4 x2^2 <= c``
(not symmetric in the two axes, so a transposed map fails).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import ni4c_envs  # noqa: F401
from benchmarks import bench, cell_eval, tables
from ni4c_envs import ControlEnv, ControlSystem
from ni4c_learn.judge.methods import register_method
from ni4c_learn.judge.roa import estimate_roa

ENV_ID = "BenchStable-v0"


def _stable(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.stack([-x[:, 0], -x[:, 1] + u[:, 0]], axis=1)


def make_system() -> ControlSystem:
    return ControlSystem(
        name="bench-stable", state_dim=2, action_dim=1, dt=0.05, f=_stable, u_low=[-1.0],
        u_high=[1.0], state_bounds=[[-2.0, -2.0], [2.0, 2.0]],
        train_region=[[-1.0, -1.0], [1.0, 1.0]], Q=[1.0, 1.0], alpha=0.5,
        state_names=("theta", "omega"))


class StableEnv(ControlEnv):
    def __init__(self, render_mode=None):
        super().__init__(make_system(), render_mode=render_mode)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=f"{__name__}:StableEnv", max_episode_steps=200)


class _EllipseV:
    """V(x) = x1^2 + 4 x2^2, exposed as a quadratic (``S``) the certificate uses as it is."""

    S = np.diag([1.0, 4.0])

    def __call__(self, x):
        x = np.asarray(x)
        return x[..., 0] ** 2 + 4.0 * x[..., 1] ** 2


class ZeroWithV:
    """u = 0 with its own Lyapunov function V = x1^2 + 4 x2^2 (follows
    `ni4c_learn.judge.methods.Method`)."""

    def __init__(self, env, seed=0):
        self.env, self.seed = env, seed
        self.samples_used, self.plant_samples, self.learning_curves = 0, 0, {}

    @classmethod
    def option_names(cls):
        return set()

    def fit(self, *, log_dir=None, quiet=False):
        return self

    def policy(self, x):
        return np.zeros((np.asarray(x).shape[0], 1))

    def lyapunov_function(self):
        return _EllipseV()

    def save(self, path):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(str(path) + ".json").write_text(json.dumps({"seed": self.seed}))

    @classmethod
    def load(cls, path, env):
        return cls(env, seed=json.loads(Path(str(path) + ".json").read_text())["seed"])


class BrokenV(ZeroWithV):
    """Its Lyapunov function cannot be built: the certificate fails, the cell must not."""

    def lyapunov_function(self):
        raise RuntimeError("deliberate failure in lyapunov_function")


for _name, _cls in (("zerov", ZeroWithV), ("brokenv", BrokenV)):
    register_method(_name, _cls, overwrite=True)


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _zero(x):
    return np.zeros((np.asarray(x).shape[0], 1))


# --------------------------------------------------------------------------- the certificate
def test_certified_column_map_and_failure_on_a_known_plant(tmp_path):
    argv = ["--env", ENV_ID, "--method", "zerov,brokenv", "--seeds", "0,1", "--budget", "tiny",
            "--jobs", "1", "--out", str(tmp_path)]
    assert bench.main(argv) == 0
    env_dir = tmp_path / ENV_ID
    rows = {(r["method"], int(r["seed"])): r for r in _read_csv(env_dir / "table.csv")}
    fracs = []
    for seed in (0, 1):
        rec = json.loads((env_dir / "cells" / f"zerov_seed{seed}.json").read_text())
        cert = rec["certified"]
        assert cert["v_source"].startswith("method's lyapunov_function()")
        assert cert["c"] == pytest.approx(4.0, rel=1e-3)  # the ellipse touches x1 = ±2
        assert abs(cert["fraction"] - math.pi / 8) < 0.07  # n_volume 500 at the tiny budget
        assert cert["classifier"]["contained_failed"] == 0 and cert["plant_queries"] > 0
        assert cert["confidence"] == pytest.approx(1 - 1e-3) and "confidence" in cert["statement"]
        assert cert["budget"] == {**cell_eval.CERTIFY_BUDGETS["tiny"], "seed": rec["eval"]["seed"]}
        row = rows[("zerov", seed)]
        assert float(row["certified"]) == cert["fraction"]
        assert row["certified_sound"] == "True" and int(row["certified_plant_queries"]) > 0
        fracs.append(cert["fraction"])
        # the map of the certificate is {V <= c} on the slice grid
        with np.load(env_dir / "cells" / f"zerov_seed{seed}.npz") as data:
            xi, xj, mc = data["map_xi"], data["map_xj"], data["map_certified"]
        expect = (xi[None, :] ** 2 + 4.0 * xj[:, None] ** 2) <= cert["c"]
        np.testing.assert_array_equal(mc.astype(bool), expect)
        assert 0 < mc.mean() < 1
    results = json.loads((env_dir / "results.json").read_text())
    summ = results["summary"]["zerov"]["certified"]
    assert summ["mean"] == pytest.approx(np.mean(fracs)) and summ["sound"] == 2
    # a certificate that raises: the cell is ok, the error recorded, the column "—"
    for seed in (0, 1):
        row = rows[("brokenv", seed)]
        assert row["status"] == "ok" and row["certified"] == ""
        assert "deliberate failure in lyapunov_function" in row["certified_error"]
        rec = json.loads((env_dir / "cells" / f"brokenv_seed{seed}.json").read_text())
        assert rec["certified"]["error"]["phase"] == "certify"
        assert float(row["roa_fraction"]) == 1.0  # the ROA itself is unaffected
    md = (env_dir / "table.md").read_text()
    line = next(ln for ln in md.splitlines() if ln.startswith("| brokenv | 0 |"))
    assert "| — |" in line and "the certificate failed" in md
    assert "(sound)" in next(ln for ln in md.splitlines() if ln.startswith("| zerov | 0 |"))
    assert (env_dir / "roa_maps.png").is_file()


def test_tables_read_old_records_and_flag_unsound_certificates(tmp_path):
    """Hand-made records: one from before the new columns (shows "—"), one with an unsound
    certificate (3 failing starts inside), and their mean ± std."""
    base = {"method": "m", "status": "ok", "samples_used": 1, "plant_samples": 1,
            "fit_seconds": 0.1, "eval_seconds": 0.1,
            "roa": {"fraction": 0.5, "ci95": [0.4, 0.6], "n": 100}}
    old = {**base, "seed": 0}
    new = {**base, "seed": 1,
           "roa_loose": {"fraction": 0.7, "ci95": [0.6, 0.8], "v_threshold": 0.05},
           "roa_exempt": {"pole_only": {"fraction": 0.6, "ci95": [0.5, 0.7]}},
           "certified": {"fraction": 0.2, "fraction_ci95": [0.1, 0.3], "c": 1.5,
                         "plant_queries": 1234, "confidence": 0.999,
                         "classifier": {"contained_failed": 3}}, "certify_seconds": 2.0}
    new2 = {**new, "seed": 2, "certified": {**new["certified"], "fraction": 0.4,
                                            "classifier": {"contained_failed": 0}}}
    spec = {"id": "X-v0", "kwargs": {}, "tag": "X-v0"}
    cfg = {"n_eval": 100, "eval_seed": 0, "horizon": 20.0, "budget_level": "paper"}
    md = tables.write_env_report(tmp_path, spec, [old, new, new2], cfg)
    rows = {int(r["seed"]): r for r in _read_csv(tmp_path / "table.csv")}
    assert rows[0]["certified"] == rows[0]["roa_loose"] == rows[0]["roa_pole_only"] == ""
    assert float(rows[1]["roa_loose"]) == 0.7 and float(rows[1]["roa_pole_only"]) == 0.6
    assert rows[1]["certified_sound"] == "False" and rows[2]["certified_sound"] == "True"
    assert int(rows[1]["certified_plant_queries"]) == 1234
    lines = {int(ln.split("|")[2]): ln for ln in md.splitlines() if ln.startswith("| m | ")
             and ln.split("|")[2].strip().isdigit()}
    assert lines[0].count("| — |") >= 3
    assert "**3 failed inside**" in lines[1] and "0.400 (sound)" in lines[2]
    summ = json.loads((tmp_path / "results.json").read_text())["summary"]["m"]
    assert summ["certified"]["mean"] == pytest.approx(0.3)
    assert summ["certified"]["std"] == pytest.approx(np.std([0.2, 0.4], ddof=1))
    assert summ["certified"]["n"] == 2 and summ["certified"]["sound"] == 1
    assert summ["roa_loose"]["mean"] == pytest.approx(0.7) and summ["roa_loose"]["n"] == 2
    assert "0.300 ± 0.141 (sound 1/2)" in md


# ------------------------------------------------------------------------ the rule variants
def test_loose_threshold_is_a_rejudgement_of_the_same_trajectories():
    """On the saddle x1' = x2, x2' = x1 + u with a lightly damped gain, V̄ after 10 s spans both
    thresholds: the loose verdict contains the strict one, equals a direct recount from V̄ and
    what a second simulation with v_threshold = 5e-2 says."""
    system = ControlSystem(
        name="saddle", state_dim=2, action_dim=1, dt=0.05,
        f=lambda x, u: np.stack([x[:, 1], x[:, 0] + u[:, 0]], axis=1), u_low=[-8.0],
        u_high=[8.0], state_bounds=[[-3.0, -3.0], [3.0, 3.0]],
        train_region=[[-1.0, -1.0], [1.0, 1.0]], roa_region=[[-2.0, -2.0], [2.0, 2.0]],
        Q=[1.0, 1.0], alpha=0.5)

    def policy(x):
        return -(x @ np.array([[1.4, 0.6]]).T)  # lightly damped: slow convergence

    res = estimate_roa(system, policy, n=400, seed=1, horizon=10.0)
    loose = res.judge(5e-2)
    v = res.v_bar
    assert np.array_equal(res.judge(), res.success)
    assert np.all(loose[res.success])  # loose >= strict, start by start
    assert int(loose.sum()) == int(np.sum(np.isfinite(v) & (v <= 5e-2)))
    assert res.success.sum() < loose.sum() < res.n  # the thresholds really differ here
    again = estimate_roa(system, policy, n=400, seed=1, horizon=10.0, v_threshold=5e-2)
    np.testing.assert_array_equal(again.success, loose)
    summary = cell_eval.rejudged(res, 5e-2)
    assert summary["successes"] == int(loose.sum()) and summary["fraction"] == loose.mean()


def test_pole_only_rule_exempts_the_cart():
    """Pole upright and at rest with u = 0: the cart parked at x = 3.5, or drifting at 0.4 m/s,
    fails the full rule (the cart's share of V stays above 1e-3) and passes the pole-only rule;
    a falling pole fails both."""
    env = gym.make("CartPole-NI4C-v0")
    system = env.unwrapped.system
    pole_only = system.roa_exempt["pole_only"]
    assert [system.state_names[i] for i in pole_only] == ["x", "v"]
    x0 = np.array([[3.5, 0.0, 0.0, 0.0], [0.0, 0.0, 0.4, 0.0], [0.0, 0.3, 0.0, 0.0]])
    full = estimate_roa(env, _zero, x0=x0, horizon=10.0, also_exempt=["pole_only"])
    pole = estimate_roa(env, _zero, x0=x0, horizon=10.0, exempt="pole_only")
    assert full.success.tolist() == [False, False, False]
    assert full.fail_reason[:2].tolist() == ["not_converged", "not_converged"]
    assert pole.success.tolist() == [True, True, False]
    np.testing.assert_array_equal(full.judge(exempt="pole_only"), pole.success)
    np.testing.assert_array_equal(full.v_bar_exempt["pole_only"], pole.v_bar)
    assert pole.settings["exempt"] == [0, 2]
    # other plants name no pole-only set; a name that is not one is refused
    assert gym.make("NLinkPendulum-v0", n=2).unwrapped.system.roa_exempt == {}
    with pytest.raises(ValueError, match="pole_only"):
        estimate_roa(gym.make("NLinkPendulum-v0", n=2), _zero, n=4, exempt="pole_only")
    with pytest.raises(ValueError, match="proper subset"):
        estimate_roa(env, _zero, n=4, exempt=[0, 1, 2, 3])


def test_pole_only_column_on_the_cartpole_cell(tmp_path):
    """A cart-pole cell records the pole-only ROA recounted from its own arrays; other plants
    leave the column empty."""
    from benchmarks import cells

    args = bench.parse_args(["--env", "CartPole-NI4C-v0", "--method", "zerov", "--seeds", "0",
                             "--budget", "tiny", "--jobs", "1", "--out", str(tmp_path)])
    (task,) = bench.make_tasks(args, tmp_path)
    out = cells.run_cell(task)
    assert out.ok, out.record.get("error")
    rec, arr = out.record, out.arrays
    pole = rec["roa_exempt"]["pole_only"]
    steps_ok = np.isfinite(arr["v_bar"])
    recount = int(np.sum(steps_ok & (arr["v_bar_pole_only"] <= 1e-3)))
    assert pole["successes"] == recount and pole["exempt_indices"] == [0, 2]
    assert pole["successes"] >= rec["roa"]["successes"]
    assert rec["roa_loose"]["successes"] == int(np.sum(steps_ok & (arr["v_bar"] <= 5e-2)))
    row = tables.row("CartPole-NI4C-v0", {}, rec)
    assert row["roa_pole_only"] == pole["fraction"]
    other = tables.row(ENV_ID, {}, {**rec, "roa_exempt": {}})
    assert other["roa_pole_only"] is None


# ------------------------------------------------------------------------------ the slice
def test_select_slice_and_eval_settings():
    import dataclasses

    system = gym.make("NLinkPendulum-v0", n=2).unwrapped.system
    names = list(system.state_names)
    assert cell_eval.select_slice("NLinkPendulum-v0", system) == cell_eval.paper_slice(
        "NLinkPendulum-v0", system) == (names.index("theta2"), names.index("omega2"))
    assert cell_eval.select_slice("NLinkPendulum-v0", system, "theta1,theta2") == (
        names.index("theta1"), names.index("theta2"))
    contrast = cell_eval.select_slice("NLinkPendulum-v0", system, "contrast")
    assert tuple(names[i] for i in contrast) == ("theta1", "omega1")  # the 2-link check
    three = gym.make("NLinkPendulum-v0", n=3).unwrapped.system  # not checked: the paper's
    assert cell_eval.select_slice("NLinkPendulum-v0", three, "contrast") == cell_eval.paper_slice(
        "NLinkPendulum-v0", three)
    with pytest.raises(ValueError, match="not a state"):
        cell_eval.select_slice("NLinkPendulum-v0", system, "theta1,nope")
    with pytest.raises(ValueError):
        cell_eval.select_slice("NLinkPendulum-v0", system, (1, 1))
    # the rule settings are part of the cell key
    args = bench.parse_args(["--env", ENV_ID, "--method", "zerov", "--seeds", "0", "--budget",
                             "tiny", "--out", "unused"])
    (task,) = bench.make_tasks(args, Path("unused"))
    for change in ({"v_loose": 0.1}, {"certify": "none"}, {"slice": (1, 0)}):
        ev = dataclasses.replace(task.eval, **change)
        assert dataclasses.replace(task, eval=ev).cell_key != task.cell_key, change
    assert cell_eval.certify_budget("none", "paper") is None
    assert cell_eval.certify_budget("auto", "tiny") == cell_eval.CERTIFY_BUDGETS["tiny"]
    with pytest.raises(ValueError):
        cell_eval.certify_budget("huge", "paper")


def test_roa_map_draws_the_certified_boundary():
    from matplotlib.figure import Figure

    xi = xj = np.linspace(-2, 2, 21)
    disc = ((xi[None, :] ** 2 + xj[:, None] ** 2) <= 1.0).astype(float)
    ax = Figure().subplots()
    assert figures_draw(ax, {"map_xi": xi, "map_xj": xj, "map_certified": disc})
    assert len(ax.collections) >= 1  # a contour was drawn
    ax2 = Figure().subplots()
    assert not figures_draw(ax2, {"map_xi": xi, "map_xj": xj, "map_certified": 0 * disc})
    assert not figures_draw(ax2, {"map_xi": xi, "map_xj": xj})
    assert len(ax2.collections) == 0


def figures_draw(ax, arrays):
    from benchmarks.figures import _draw_certified

    return _draw_certified(ax, arrays, "blue", "-")
