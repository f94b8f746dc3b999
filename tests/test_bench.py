"""End-to-end tests of `ni4c-bench` (benchmarks/bench.py).

Fake methods (a zero policy, a fixed stabilising gain, one that raises in ``fit``) on a user plant
``ControlEnv(ControlSystem(...))`` exercise the bench's bookkeeping without training cost; one test
runs the real ``ni4c,ppo,lqr`` on the 2-link pendulum with the hidden ``--budget tiny`` (the
``--quick`` budget is what the README runs; it takes minutes, too long for the suite).

Workers are spawned processes: the fakes live at module level here so that they pickle by
reference, and the plant is registered with a ``"test_bench:..."`` entry point a worker can import.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from benchmarks import bench
from ni4c_envs import ControlEnv, ControlSystem
from ni4c_learn.judge.methods import get_method, register_method

ENV_ID = "BenchLinear-v0"


# ------------------------------------------------------------------------------------ the plant
class _Saddle:
    """x1' = x2, x2' = a x1 + u: unstable with u = 0 (a > 0), stabilised by u = -3 x1 - 3 x2
    for a < 3 (|u| <= 8)."""

    def __init__(self, a: float = 1.0):
        self.a = float(a)

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.stack([x[:, 1], self.a * x[:, 0] + u[:, 0]], axis=1)


def make_system(a: float = 1.0) -> ControlSystem:
    return ControlSystem(
        name="bench-saddle", state_dim=2, action_dim=1, dt=0.05, f=_Saddle(a),
        u_low=[-8.0], u_high=[8.0], state_bounds=[[-3.0, -3.0], [3.0, 3.0]],
        train_region=[[-1.0, -1.0], [1.0, 1.0]], roa_region=[[-2.0, -2.0], [2.0, 2.0]],
        Q=[1.0, 1.0], alpha=0.5, state_names=("theta", "omega"),
    )


class SaddleEnv(ControlEnv):
    def __init__(self, render_mode=None, a=1.0):
        super().__init__(make_system(a), render_mode=render_mode)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=f"{__name__}:SaddleEnv", max_episode_steps=200)


# ----------------------------------------------------------------------------------- the fakes
class _FakeBase:
    """Follows `ni4c_learn.judge.methods.Method`."""

    gain = np.zeros((1, 2))

    def __init__(self, env, seed=0, scale=1.0):
        self.env, self.seed, self.scale = env, seed, float(scale)
        self.samples_used, self.learning_curves, self.fit_seconds = 0, {}, 0.0
        self.plant_samples = 0

    @classmethod
    def option_names(cls):
        return {"scale"}

    def fit(self, *, log_dir=None, quiet=False, steps=3):
        self.samples_used = 10 * int(steps) + self.seed
        self.plant_samples = self.samples_used + 5
        self.learning_curves = {"train/loss": [1.0 / (k + 1) for k in range(int(steps))]}
        self.fit_seconds = 0.01
        return self

    def policy(self, x):
        return -(np.asarray(x) @ (self.scale * self.gain).T)

    def save(self, path):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(str(path) + ".json").write_text(json.dumps({"seed": self.seed, "scale": self.scale}))

    @classmethod
    def load(cls, path, env):
        meta = json.loads(Path(str(path) + ".json").read_text())
        return cls(env, seed=meta["seed"], scale=meta["scale"])


class ZeroMethod(_FakeBase):
    """u = 0: the saddle is unstable, so no start succeeds except x_eq itself."""


class GainMethod(_FakeBase):
    """u = -scale * [3, 3] x: stabilises the saddle."""

    gain = np.array([[3.0, 3.0]])


class FailMethod(_FakeBase):
    def fit(self, *, log_dir=None, quiet=False, steps=3):
        raise RuntimeError("deliberate failure in fit")


class CrashMethod(_FakeBase):
    def fit(self, *, log_dir=None, quiet=False, steps=3):
        os._exit(3)  # kills the worker process: no exception, no JSON


for _name, _cls in (("bzero", ZeroMethod), ("bgain", GainMethod), ("bfail", FailMethod),
                    ("bcrash", CrashMethod)):
    register_method(_name, _cls, overwrite=True)


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _run(tmp_path: Path, *extra: str, methods: str = "bzero,bgain,bfail", jobs: str = "2"):
    argv = ["--env", ENV_ID, "--method", methods, "--seeds", "0,1", "--budget", "tiny",
            "--jobs", jobs, "--out", str(tmp_path), *extra]
    assert bench.main(argv) == 0
    return tmp_path / ENV_ID


# ------------------------------------------------------------------------------------ the tests
def test_fake_methods_tables_failures_and_resume(tmp_path, capsys):
    env_dir = _run(tmp_path)
    printed = capsys.readouterr().out
    for name in ("table.md", "table.csv", "summary.csv", "results.json", "config.json",
                 "roa_maps.png", "responses.png", "phase_portrait.png", "learning_curves.png"):
        assert (env_dir / name).is_file(), name
    assert (tmp_path / "config.json").is_file()
    assert any((tmp_path / "tb" / ENV_ID).rglob("events.out.tfevents*"))

    rows = {(r["method"], int(r["seed"])): r for r in _read_csv(env_dir / "table.csv")}
    assert set(rows) == {(m, s) for m in ("bzero", "bgain", "bfail") for s in (0, 1)}
    # the failing method is reported, the others went on
    for s in (0, 1):
        assert rows[("bfail", s)]["status"] == "error"
        assert "RuntimeError: deliberate failure in fit" in rows[("bfail", s)]["error"]
        assert rows[("bgain", s)]["status"] == "ok" and rows[("bzero", s)]["status"] == "ok"
        assert rows[("bgain", s)]["samples_used"] == str(30 + s)
    cell = json.loads((env_dir / "cells" / "bfail_seed0.json").read_text())
    assert cell["error"]["phase"] == "fit" and "Traceback" in cell["error"]["traceback"]
    assert "deliberate failure in fit" in (env_dir / "table.md").read_text()
    assert "deliberate failure in fit" in printed

    # the stabilising gain wins everywhere, u = 0 loses (known answers on this plant)
    assert float(rows[("bgain", 0)]["roa_fraction"]) > 0.9
    assert float(rows[("bzero", 0)]["roa_fraction"]) < 0.05
    # same starts for every cell: same inside/outside split
    assert len({r["n_inside_train"] for r in rows.values() if r["status"] == "ok"}) == 1

    results = json.loads((env_dir / "results.json").read_text())
    summ = results["summary"]["bgain"]["roa_fraction"]
    fr = [float(rows[("bgain", s)]["roa_fraction"]) for s in (0, 1)]
    assert summ["mean"] == pytest.approx(np.mean(fr)) and summ["n"] == 2
    assert results["summary"]["bfail"]["seeds_ok"] == []
    assert results["versions"]["numpy"] == np.__version__
    assert results["config"]["seeds"] == [0, 1] and results["config"]["budget_level"] == "tiny"

    # resume: finished cells are not rewritten, failed ones are retried, tables regenerated
    done = {p.name: p.stat().st_mtime_ns for p in (env_dir / "cells").glob("b[gz]*_seed*.json")}
    failed = (env_dir / "cells" / "bfail_seed0.json").stat().st_mtime_ns
    table_before = (env_dir / "table.md").stat().st_mtime_ns
    os.utime(env_dir / "cells" / "bfail_seed0.json", ns=(failed - 10**9, failed - 10**9))
    _run(tmp_path)
    assert "resuming: 4 finished cell(s) skipped" in capsys.readouterr().err
    after = {p.name: p.stat().st_mtime_ns for p in (env_dir / "cells").glob("b[gz]*_seed*.json")}
    assert after == done
    assert (env_dir / "cells" / "bfail_seed0.json").stat().st_mtime_ns > failed - 10**9
    assert (env_dir / "table.md").stat().st_mtime_ns >= table_before

    # changed evaluation settings invalidate the finished cells (replacing them needs --rerun)
    _run(tmp_path, "--n-eval", "50", "--rerun", methods="bgain", jobs="1")
    after2 = json.loads((env_dir / "cells" / "bgain_seed0.json").read_text())
    assert after2["roa"]["n"] == 50


def test_table_equals_estimate_roa_of_saved_policy(tmp_path):
    from ni4c_learn.judge.roa import estimate_roa

    env_dir = _run(tmp_path, "--n-eval", "120", methods="bgain", jobs="1")
    rows = _read_csv(env_dir / "table.csv")
    cfg = json.loads((env_dir / "config.json").read_text())
    env = gym.make(ENV_ID)
    for row in rows:
        cell = json.loads((env_dir / "cells" / f"bgain_seed{row['seed']}.json").read_text())
        model = get_method("bgain").load(tmp_path / cell["model_path"], env)
        res = estimate_roa(env, model.policy, n=cfg["n_eval"], seed=cfg["eval_seed"],
                           horizon=cfg["horizon"])
        assert float(row["roa_fraction"]) == res.fraction
        assert float(row["roa_ci_lo"]) == pytest.approx(res.ci95[0])
        assert float(row["roa_inside_train"]) == pytest.approx(res.fraction_inside_train)
        assert int(row["n_eval"]) == res.n == 120


def test_dead_worker_and_unpicklable_method_are_contained(tmp_path):
    class LocalGain(GainMethod):  # a local class cannot be pickled: runs in the main process
        pass

    register_method("blocal", LocalGain, overwrite=True)
    env_dir = _run(tmp_path, "--seeds", "0", methods="bcrash,bgain,blocal")
    rows = {r["method"]: r for r in _read_csv(env_dir / "table.csv")}
    assert rows["bcrash"]["status"] == "error" and "BrokenProcessPool" in rows["bcrash"]["error"]
    assert rows["bgain"]["status"] == "ok" and rows["blocal"]["status"] == "ok"
    assert rows["blocal"]["roa_fraction"] == rows["bgain"]["roa_fraction"]
    cell = json.loads((env_dir / "cells" / "blocal_seed0.json").read_text())
    assert cell["pid"] == os.getpid()


def test_several_envs_with_their_kwargs(tmp_path):
    argv = ["--env", ENV_ID, "--env", ENV_ID, "--env-kwargs", "a=4.0", "--method", "bgain",
            "--seeds", "0", "--budget", "tiny", "--jobs", "1", "--no-figures",
            "--out", str(tmp_path)]
    assert bench.main(argv) == 0
    plain = _read_csv(tmp_path / ENV_ID / "table.csv")[0]
    hard = _read_csv(tmp_path / f"{ENV_ID}_a=4.0" / "table.csv")[0]
    assert json.loads(hard["env_kwargs"]) == {"a": 4.0}
    # the fixed gain stabilises a = 1 everywhere but not a = 4 (closed loop x1'' = x1 - 3 x1')
    assert float(plain["roa_fraction"]) > 0.9 and float(hard["roa_fraction"]) < 0.1
    assert not (tmp_path / ENV_ID / "roa_maps.png").exists()


def test_usage_errors_exit_2(tmp_path):
    (tmp_path / "file.txt").write_text("not a folder")
    for argv in (
        ["--env", "NoSuchEnv-v0", "--method", "bzero", "--out", str(tmp_path)],
        ["--env", ENV_ID, "--method", "nosuchmethod", "--out", str(tmp_path)],
        ["--env-kwargs", "n=2", "--env", ENV_ID, "--method", "bzero", "--out", str(tmp_path)],
        ["--env", ENV_ID, "--method", "bzero", "--seeds", "a,b", "--out", str(tmp_path)],
        ["--env", "NLinkPendulum-v0", "--env-kwargs", "n", "--method", "bzero"],
        ["--env", ENV_ID, "--method", "bzero", "--out", str(tmp_path / "file.txt" / "sub")],
    ):
        with pytest.raises(SystemExit) as exc:
            bench.main(argv)
        assert exc.value.code == 2, argv
    assert not (tmp_path / ENV_ID).exists()


def test_env_kwargs_follow_their_env(tmp_path):
    args = bench.parse_args([
        "--env", "NLinkPendulum-v0", "--env-kwargs", "n=3", "--env", "NLinkPendulum-v0",
        "--method", "bzero,bgain", "--method", "bzero", "--quick", "--out", str(tmp_path),
    ])
    assert [e["kwargs"] for e in args.envs] == [{"n": 3}, {}]
    assert [e["tag"] for e in args.envs] == ["NLinkPendulum-v0_n=3", "NLinkPendulum-v0"]
    assert args.methods == ["bzero", "bgain"] and args.seeds == [0] and args.budget == "quick"
    assert args.envs[0]["system"].state_dim == 6
    # the paper's slice: the last link's (theta, omega)
    assert bench.paper_slice("NLinkPendulum-v0", args.envs[0]["system"]) == (2, 5)
    paper = bench.parse_args(["--env", ENV_ID, "--method", "bzero", "--out", str(tmp_path)])
    assert paper.seeds == [0, 1, 2] and paper.n_eval == 10_000 and paper.grid == 101


def test_real_methods_end_to_end(tmp_path):
    """The real ni4c, ppo and lqr through the whole bench on the 2-link (tiny budget)."""
    out = tmp_path / "res"
    argv = ["--env", "NLinkPendulum-v0", "--env-kwargs", "n=2", "--method", "ni4c,ppo,lqr",
            "--budget", "tiny", "--jobs", "2", "--out", str(out)]
    assert bench.main(argv) == 0
    env_dir = out / "NLinkPendulum-v0_n=2"
    rows = _read_csv(env_dir / "table.csv")
    assert sorted(r["method"] for r in rows) == ["lqr", "ni4c", "ppo"]
    bad = {r["method"]: r["error"] for r in rows if r["status"] != "ok"}
    assert not bad, bad
    for r in rows:
        assert 0.0 <= float(r["roa_fraction"]) <= 1.0
        assert int(r["samples_used"]) > 0
        assert int(r["n_eval"]) == 100
    for name in ("table.md", "results.json", "roa_maps.png", "responses.png",
                 "phase_portrait.png", "learning_curves.png"):
        assert (env_dir / name).is_file(), name
    assert any((out / "tb").rglob("events.out.tfevents*"))
    # the table is what the shared estimator gives for each saved (reloaded) policy
    from ni4c_learn.judge.roa import estimate_roa

    cfg = json.loads((env_dir / "config.json").read_text())
    env = gym.make("NLinkPendulum-v0", n=2)
    for r in rows:
        cell = json.loads((env_dir / "cells" / f"{r['method']}_seed0.json").read_text())
        assert cell["evaluated"] == "reloaded model"
        model = get_method(r["method"]).load(out / cell["model_path"], env)
        res = estimate_roa(env, model.policy, n=cfg["n_eval"], seed=cfg["eval_seed"],
                           horizon=cfg["horizon"])
        assert float(r["roa_fraction"]) == res.fraction, r["method"]
    # LQR on the 2-link is a known stabiliser near upright: it must hold the training region
    lqr = next(r for r in rows if r["method"] == "lqr")
    assert float(lqr["roa_inside_train"]) > 0.5


@pytest.mark.slow  # minutes: all three methods at the quick budget (tiny twin above)
def test_readme_quick_command_runs_all_three_methods(tmp_path):
    """`ni4c-bench --env NLinkPendulum-v0 --method ni4c,ppo,lqr --quick` (the README's first
    command) finishes every cell and writes every output."""
    out = tmp_path / "quick"
    argv = ["--env", "NLinkPendulum-v0", "--method", "ni4c,ppo,lqr", "--quick", "--out", str(out)]
    assert bench.main(argv) == 0
    env_dir = out / "NLinkPendulum-v0"
    rows = _read_csv(env_dir / "table.csv")
    assert sorted(r["method"] for r in rows) == ["lqr", "ni4c", "ppo"]
    assert all(r["status"] == "ok" for r in rows), rows
    assert {int(r["n_eval"]) for r in rows} == {1000}
    for name in ("table.md", "summary.csv", "results.json", "config.json", "roa_maps.png",
                 "responses.png", "phase_portrait.png", "learning_curves.png"):
        assert (env_dir / name).is_file(), name
    # both learned controllers hold the training region on the true plant
    by_method = {r["method"]: r for r in rows}
    assert float(by_method["lqr"]["roa_inside_train"]) > 0.9
    assert float(by_method["ni4c"]["roa_inside_train"]) > 0.9


def test_run_cell_is_pure_and_pickles(tmp_path):
    """`run_cell` returns the record, arrays and model files and writes nothing under --out;
    the driver's `write_cell` writes them; tasks and `run_cell` pickle (by reference)."""
    import pickle

    from benchmarks import cells, store

    args = bench.parse_args(["--env", ENV_ID, "--method", "bgain", "--seeds", "0", "--budget",
                             "tiny", "--jobs", "1", "--out", str(tmp_path)])
    (task,) = bench.make_tasks(args, tmp_path)
    assert pickle.loads(pickle.dumps(cells.run_cell)) is cells.run_cell
    again = pickle.loads(pickle.dumps(task))
    assert again == task and again.cell_key == task.cell_key
    before = sorted(tmp_path.rglob("*"))
    output = cells.run_cell(task)
    assert sorted(tmp_path.rglob("*")) == before
    assert output.ok and output.record["cell_key"] == task.cell_key
    assert set(output.model_files) == {"model.json"}
    assert {"x0", "success", "map_success", "resp_x", "resp_u"} <= set(output.arrays)
    assert output.record["plant_samples"] == output.record["samples_used"] + 5
    rec = store.write_cell(task, output)
    assert store.finished(task) and (tmp_path / (rec["model_path"] + ".json")).is_file()
    # every part of the configuration changes the key
    import dataclasses

    for change in ({"seed": 1}, {"budget": {"steps": 4}}, {"options": {"scale": 2.0}},
                   {"versions": {**task.versions, "numpy": "0"}}, {"budget_level": "quick"},
                   {"eval": dataclasses.replace(task.eval, horizon=1.0)},
                   {"env_kwargs": {"a": 2.0}}):
        assert dataclasses.replace(task, **change).cell_key != task.cell_key, change
    assert dataclasses.replace(task, quiet=False, out_dir="x").cell_key == task.cell_key


def test_simulate_is_the_project_rollout():
    from ni4c_learn.judge.rollout import rollout

    system = make_system()
    policy = GainMethod(None).policy
    x0 = np.array([0.5, -0.2])
    xs, us = bench.simulate(system, policy, x0, 40)
    ref = rollout(system, policy, x0[None], 40, record=True)
    np.testing.assert_array_equal(xs, ref.states[:, 0])
    np.testing.assert_array_equal(us, ref.actions[:, 0])
    assert xs.shape == (41, 2) and us.shape == (40, 1)
    # a start that leaves X: NaN after the failure
    xs, _ = bench.simulate(make_system(a=4.0), ZeroMethod(None).policy, np.array([2.5, 2.5]), 40)
    assert np.isnan(xs[-1]).all() and np.isfinite(xs[0]).all()


def _strings(obj):
    """Every string value in a JSON document (keys are names, not paths)."""
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _strings(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _strings(v)
    elif isinstance(obj, str):
        yield obj


def test_written_json_names_no_absolute_path(tmp_path):
    out = tmp_path / "out"
    env_dir = _run(out, "--no-figures", methods="bgain", jobs="1")
    written = sorted(out.rglob("*.json"))
    assert env_dir / "cells" / "bgain_seed0.json" in written and out / "config.json" in written
    for path in written:
        text = path.read_text()
        assert str(tmp_path) not in text, path
        absolute = [v for v in _strings(json.loads(text)) if os.path.isabs(v)
                    or any(os.path.isabs(part) for part in v.split())]
        assert not absolute, (path, absolute)
    cell = json.loads((env_dir / "cells" / "bgain_seed0.json").read_text())
    assert cell["model_path"] == f"{ENV_ID}/cells/bgain_seed0_model/model"
    assert (out / cell["model_path"]).with_suffix(".json").is_file()
    assert cell["tensorboard"]["dir"] == f"tb/{ENV_ID}/bgain_seed0"


def test_a_record_without_its_model_and_arrays_resumes_from_its_json(tmp_path, capsys):
    """A committed record keeps the cells' JSON only: a resume skips those cells, builds the
    tables from the JSON and leaves the figures that need the arrays as they were."""
    import shutil

    env_dir = _run(tmp_path, methods="bzero,bgain")
    table = (env_dir / "table.csv").read_text()
    roa_map = (env_dir / "roa_maps.png").read_bytes()
    for p in list((env_dir / "cells").iterdir()):
        if p.suffix == ".npz":
            p.unlink()
        elif p.is_dir():
            shutil.rmtree(p)
    shutil.rmtree(tmp_path / "tb")
    cells = {p.name: p.stat().st_mtime_ns for p in (env_dir / "cells").glob("*.json")}
    capsys.readouterr()
    _run(tmp_path, methods="bzero,bgain")
    assert "resuming: 4 finished cell(s) skipped" in capsys.readouterr().err
    assert {p.name: p.stat().st_mtime_ns for p in (env_dir / "cells").glob("*.json")} == cells
    assert (env_dir / "table.csv").read_text() == table
    assert (env_dir / "roa_maps.png").read_bytes() == roa_map
    assert (env_dir / "learning_curves.png").is_file()
    assert not list((env_dir / "cells").glob("*.npz"))
