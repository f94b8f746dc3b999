"""Reliability probes of `ni4c-bench`: each ends in the right answer, or in one clear line naming
the argument or file and what was expected, with a non-zero exit status.

Stale cells after a code change, a negative ``--eval-seed``, malformed and reused-pid locks,
symlinks out of ``--out``, crafted cell JSON, a full disk, a wrong-typed ``results.json`` for
`benchmarks.paper_report`, and the workers' temporary folders. Fake methods on a tiny linear
plant keep every run to a second or so (module level, so that spawned workers import them).
"""

from __future__ import annotations

import csv
import json
import os
import socket
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from benchmarks import bench, cells, store
from ni4c_envs import ControlEnv, ControlSystem
from ni4c_learn.judge.methods import register_method

ENV_ID = "FaultsLinear-v0"


# ------------------------------------------------------------------------------------ the plant
class _Saddle:
    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.stack([x[:, 1], x[:, 0] + u[:, 0]], axis=1)


def make_system() -> ControlSystem:
    return ControlSystem(
        name="faults-saddle", state_dim=2, action_dim=1, dt=0.05, f=_Saddle(),
        u_low=[-8.0], u_high=[8.0], state_bounds=[[-3.0, -3.0], [3.0, 3.0]],
        train_region=[[-1.0, -1.0], [1.0, 1.0]], roa_region=[[-2.0, -2.0], [2.0, 2.0]],
        Q=[1.0, 1.0], alpha=0.5, state_names=("theta", "omega"),
    )


class SaddleEnv(ControlEnv):
    def __init__(self, render_mode=None):
        super().__init__(make_system(), render_mode=render_mode)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=f"{__name__}:SaddleEnv", max_episode_steps=200)


# ----------------------------------------------------------------------------------- the fakes
class WidthMethod:
    """u = -[3, 3] x; its option ``width`` defaults to the class's ``DEFAULT_WIDTH`` (a test
    changes that default between two runs, as an edit of the code would)."""

    DEFAULT_WIDTH = 4

    def __init__(self, env, seed=0, width=None):
        self.env, self.seed = env, int(seed)
        self.width = self.DEFAULT_WIDTH if width is None else int(width)
        self.samples_used, self.plant_samples, self.fit_seconds = 0, 0, 0.0
        self.learning_curves: dict = {}

    @classmethod
    def option_names(cls):
        return {"width"}

    def fit(self, *, log_dir=None, quiet=False, **budget):
        self.samples_used = self.plant_samples = 10 * self.width
        return self

    def policy(self, x):
        return -(np.asarray(x) @ np.array([[3.0, 3.0]]).T)

    def save(self, path):
        Path(str(path) + ".json").write_text(json.dumps({"seed": self.seed, "width": self.width}))

    @classmethod
    def load(cls, path, env):
        meta = json.loads(Path(str(path) + ".json").read_text())
        return cls(env, seed=meta["seed"], width=meta["width"])


class CrashMethod(WidthMethod):
    def fit(self, *, log_dir=None, quiet=False, **budget):
        os._exit(3)  # kills its worker: no exception, no cleanup


register_method("fwidth", WidthMethod, overwrite=True)
register_method("fcrash", CrashMethod, overwrite=True)


def _argv(out: Path, *extra: str, methods: str = "fwidth", seeds: str = "0",
          jobs: str = "1") -> list[str]:
    return ["--env", ENV_ID, "--method", methods, "--seeds", seeds, "--budget", "tiny",
            "--jobs", jobs, "--n-eval", "40", "--grid", "5", "--horizon", "1", "--no-figures",
            "--out", str(out), *extra]


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _cell(out: Path, stem: str = "fwidth_seed0") -> Path:
    return out / ENV_ID / "cells" / f"{stem}.json"


# ---------------------------------------------------------------- 1. stale cells after a change
def test_changed_default_recomputes_the_cell(tmp_path, capsys, monkeypatch):
    assert bench.main(_argv(tmp_path)) == 0
    first = json.loads(_cell(tmp_path).read_text())
    assert first["key"]["resolved"] == {"width": 4}
    assert first["code"] == cells.code_fingerprint()
    capsys.readouterr()
    assert bench.main(_argv(tmp_path)) == 0
    assert "resuming: 1 finished cell(s) skipped" in capsys.readouterr().err

    monkeypatch.setattr(WidthMethod, "DEFAULT_WIDTH", 8)  # the code's default changes
    assert bench.main(_argv(tmp_path)) == 0
    err = capsys.readouterr().err
    assert "resuming" not in err and "recomputing 1 cell(s)" in err, err
    assert "resolved.width: 4 -> 8" in err, err
    again = json.loads(_cell(tmp_path).read_text())
    assert again["key"]["resolved"] == {"width": 8} and again["samples_used"] == 80
    assert again["cell_key"] != first["cell_key"]


def test_changed_code_recomputes_and_the_tables_name_the_code(tmp_path, capsys, monkeypatch):
    assert bench.main(_argv(tmp_path)) == 0
    env_dir = tmp_path / ENV_ID
    old = cells.code_fingerprint()
    assert _read_csv(env_dir / "table.csv")[0]["code"] == old
    assert f"`{old}`" in (env_dir / "table.md").read_text()
    capsys.readouterr()

    monkeypatch.setattr(cells, "code_fingerprint", lambda: "0.0.0+feedfacecafe")
    assert bench.main(_argv(tmp_path)) == 0
    err = capsys.readouterr().err
    assert "recomputing 1 cell(s)" in err and "feedfacecafe" in err, err
    assert json.loads(_cell(tmp_path).read_text())["code"] == "0.0.0+feedfacecafe"
    assert _read_csv(env_dir / "table.csv")[0]["code"] == "0.0.0+feedfacecafe"
    assert "`0.0.0+feedfacecafe`" in (env_dir / "table.md").read_text()
    assert json.loads((env_dir / "results.json").read_text())["cells"][0]["code"] == \
        "0.0.0+feedfacecafe"


def test_the_key_holds_every_resolved_option_of_the_builtins(tmp_path, monkeypatch):
    from baselines import lqr
    from ni4c_learn import NI4C
    from ni4c_learn.io import to_jsonable

    def task(method: str) -> cells.Task:
        args = bench.parse_args(["--env", "NLinkPendulum-v0", "--method", method, "--budget",
                                 "tiny", "--seeds", "0", "--jobs", "1", "--out", str(tmp_path)])
        (t,) = bench.make_tasks(args, tmp_path)
        return t

    ni4c = task("ni4c")
    env = cells.make_env("NLinkPendulum-v0", {})
    flat = NI4C(env, seed=0, **ni4c.options).config.flat()
    assert ni4c.key_payload()["resolved"] == to_jsonable(dict(sorted(flat.items())))
    assert ni4c.key_payload()["resolved"]["hidden"] == flat["hidden"]

    before = task("lqr")
    assert before.key_payload()["resolved"]["horizon"] == 10.0
    monkeypatch.setitem(lqr._OPTIONS, "horizon", 5.0)  # LQR's default changes
    after = task("lqr")
    assert after.key_payload()["resolved"]["horizon"] == 5.0
    assert after.cell_key != before.cell_key


# --------------------------------------------------------------------------- 2. --eval-seed -1
def test_negative_eval_seed_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        bench.main(_argv(tmp_path, "--eval-seed", "-1"))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--eval-seed" in err and ">= 0" in err, err
    assert not (tmp_path / ENV_ID).exists()


# ------------------------------------------------------------------------------------ 3. locks
def _lock(out: Path, **holder) -> Path:
    path = out / store.LOCK_NAME
    path.write_text(json.dumps({"host": socket.gethostname(), "started": "earlier", **holder}))
    return path


@pytest.mark.parametrize("holder", [{"pid": "abc"}, {"pid": None}, {"pid": [1]}, {"pid": 2.5}])
def test_malformed_lock_is_stale(tmp_path, holder):
    lock = _lock(tmp_path, **holder)
    assert bench.main(_argv(tmp_path)) == 0
    assert not lock.exists()


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_lock_of_a_reused_pid_is_stale_and_a_live_holder_is_not(tmp_path, capsys):
    import subprocess
    import sys

    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        # the pid is alive, but that process started at another time than the lock's holder
        lock = _lock(tmp_path, pid=other.pid, proc_start="1", boot_id=store.boot_id())
        assert bench.main(_argv(tmp_path)) == 0
        assert not lock.exists()
        # ... or the lock was written before this boot
        lock = _lock(tmp_path, pid=other.pid, proc_start=store.proc_start(other.pid),
                     boot_id="an-earlier-boot")
        assert bench.main(_argv(tmp_path)) == 0
        assert not lock.exists()
        # the live holder itself keeps the folder
        lock = _lock(tmp_path, pid=other.pid, proc_start=store.proc_start(other.pid),
                     boot_id=store.boot_id())
        capsys.readouterr()
        assert bench.main(_argv(tmp_path)) == 2
        err = capsys.readouterr().err
        assert f"pid {other.pid}" in err and str(lock) in err, err
        assert lock.exists()
    finally:
        other.kill()
        other.wait()
    assert bench.main(_argv(tmp_path)) == 0  # dead now: stale
    assert not (tmp_path / store.LOCK_NAME).exists()


def test_the_lock_records_boot_and_process_start(tmp_path):
    with store.RunLock(tmp_path) as lock:
        rec = json.loads(lock.path.read_text())
        assert rec["pid"] == os.getpid() and rec["host"] == socket.gethostname()
        assert rec["proc_start"] == store.proc_start(os.getpid())
        assert rec["boot_id"] == store.boot_id()
    assert not lock.path.exists()


# ----------------------------------------------------------------- 4. symlinks out of --out
@pytest.mark.parametrize("link", ["tb", f"{ENV_ID}/cells", ENV_ID])
def test_a_symlink_out_of_out_is_refused_before_anything_is_written(tmp_path, capsys, link):
    out, outside = tmp_path / "out", tmp_path / "elsewhere"
    outside.mkdir()
    (out / link).parent.mkdir(parents=True, exist_ok=True)
    (out / link).symlink_to(outside, target_is_directory=True)
    assert bench.main(_argv(out)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ni4c-bench: error: "), err
    assert str(out / link) in err[0] and "outside --out" in err[0], err
    assert list(outside.iterdir()) == []


def test_a_symlink_that_stays_inside_out_is_fine(tmp_path):
    (tmp_path / "tb-real").mkdir()
    (tmp_path / "tb").symlink_to(tmp_path / "tb-real", target_is_directory=True)
    assert bench.main(_argv(tmp_path)) == 0
    assert any((tmp_path / "tb-real" / ENV_ID).iterdir())


def test_check_inside():
    root = Path("/nonexistent-root")
    with pytest.raises(store.UnsafePath, match="outside --out"):
        store.check_inside(root / ".." / "x", root)
    store.check_inside(root / "a" / "b", root)  # nothing there yet: nothing to follow


# ------------------------------------------------------------------------ 5. crafted cell JSON
def test_crafted_cell_files_are_skipped_with_a_warning(tmp_path, capsys):
    assert bench.main(_argv(tmp_path)) == 0
    cdir = tmp_path / ENV_ID / "cells"
    good = json.loads(_cell(tmp_path).read_text())
    (seed1,) = [t for t in bench.make_tasks(bench.parse_args(_argv(tmp_path, seeds="0,1")),
                                            tmp_path) if t.seed == 1]
    crafted = {
        "fwidth_seed7.json": {"table_key": good["table_key"], "status": "ok", "method": "fwidth",
                              "seed": "abc"},
        "fwidth_seed1.json": {**good, "seed": 1, "cell_key": seed1.cell_key, "roa": [1, 2]},
        "fwidth_seed2.json": [1, 2, 3],
        "fwidth_seed3.json": {**good, "seed": 3, "fit_seconds": "fast", "status": None},
    }
    for name, rec in crafted.items():
        (cdir / name).write_text(json.dumps(rec))
    capsys.readouterr()
    assert bench.main(_argv(tmp_path)) == 0
    err = capsys.readouterr().err
    assert f"skipping cell file {cdir / 'fwidth_seed7.json'}: seed is 'abc'" in err, err
    assert f"skipping cell file {cdir / 'fwidth_seed1.json'}: roa is [1, 2]" in err, err
    assert f"skipping cell file {cdir / 'fwidth_seed3.json'}: status is missing" in err, err
    assert "Traceback" not in err
    rows = _read_csv(tmp_path / ENV_ID / "table.csv")
    assert [(r["seed"], r["status"]) for r in rows] == [("0", "ok")]


def test_a_malformed_cell_of_this_run_is_recomputed(tmp_path, capsys):
    assert bench.main(_argv(tmp_path)) == 0
    rec = json.loads(_cell(tmp_path).read_text())
    _cell(tmp_path).write_text(json.dumps({**rec, "roa": {"fraction": "most", "ci95": [0, 1]}}))
    capsys.readouterr()
    assert bench.main(_argv(tmp_path)) == 0
    err = capsys.readouterr().err
    assert "roa.fraction is 'most', expected a number" in err and "resuming" not in err, err
    again = json.loads(_cell(tmp_path).read_text())["roa"]
    assert (again["fraction"], again["n"]) == (rec["roa"]["fraction"], rec["roa"]["n"])


def test_record_problem():
    assert store.record_problem({"method": "m", "seed": 0, "status": "ok"}) is None
    assert store.record_problem({"method": "m", "seed": True, "status": "ok"}) is not None
    assert "learning_curves.loss[1]" in store.record_problem(
        {"method": "m", "seed": 0, "status": "ok", "learning_curves": {"loss": [1.0, "x"]}})
    assert "roa.ci95" in store.record_problem(
        {"method": "m", "seed": 0, "status": "ok", "roa": {"ci95": [0.1]}})


# --------------------------------------------------------------------------- 6. a full disk
def test_a_full_disk_is_one_line_and_the_run_resumes(tmp_path, capsys, monkeypatch):
    import errno

    real = store.atomic_write_bytes

    def full_for_seed1(path, data):
        if "seed1" in str(path):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as a write(2) raises it
        real(path, data)

    monkeypatch.setattr(store, "atomic_write_bytes", full_for_seed1)
    assert bench.main(_argv(tmp_path, seeds="0,1")) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "fwidth seed 0: ROA" in err[0], err  # seed 0's line, then the error
    assert err[1].startswith("ni4c-bench: error: ") and "seed1" in err[1], err
    assert err[1].endswith(f": {os.strerror(errno.ENOSPC)}"), err
    assert "Traceback" not in "".join(err)
    kept = _cell(tmp_path).read_bytes()
    assert json.loads(kept)["status"] == "ok"
    assert not (tmp_path / store.LOCK_NAME).exists()

    monkeypatch.setattr(store, "atomic_write_bytes", real)  # space again: the command resumes
    assert bench.main(_argv(tmp_path, seeds="0,1")) == 0
    assert "resuming: 1 finished cell(s) skipped" in capsys.readouterr().err
    assert _cell(tmp_path).read_bytes() == kept
    rows = _read_csv(tmp_path / ENV_ID / "table.csv")
    assert [(r["seed"], r["status"]) for r in rows] == [("0", "ok"), ("1", "ok")]


# ------------------------------------------------------------ 7. paper_report on wrong types
@pytest.mark.parametrize("results", [
    [1, 2],
    {"summary": [1, 2]},
    {"summary": {"ni4c": {"seeds_ok": [0], "roa_fraction": {"mean": "high", "std": 0.0}}}},
    {"summary": {"ni4c": {"seeds_ok": [0], "roa_fraction": {"mean": 0.5, "std": 0.0}}},
     "cells": [{"method": "ni4c", "seed": 0, "status": "ok", "roa": {"ci95": ["a", "b"]}}]},
    {"cells": {"method": "ni4c"}},
    {"config": {"seeds": 3}},
    "{not json",
])
def test_paper_report_names_a_wrong_typed_results_file(tmp_path, capsys, results):
    from benchmarks import paper_report
    from benchmarks.suite_def import PAPER_PLANTS

    env_id, kw = PAPER_PLANTS[0]
    path = tmp_path / "res" / cells.env_tag(env_id, kw) / "results.json"
    path.parent.mkdir(parents=True)
    path.write_text(results if isinstance(results, str) else json.dumps(results))
    argv = ["--results", str(tmp_path / "res"), "--readme", str(tmp_path / "README.md"),
            "--print"]
    assert paper_report.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"paper_report: error: {path}: "), err


def test_paper_report_names_a_wrong_typed_study_table(tmp_path, capsys):
    from benchmarks import paper_report

    path = tmp_path / "res" / "studies" / "random_weights" / "table.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"rows": [{"field": 3, "converged": "yes"}]}))
    argv = ["--results", str(tmp_path / "res"), "--readme", str(tmp_path / "README.md"),
            "--print"]
    assert paper_report.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"paper_report: error: {path}: "), err
    path.write_text(json.dumps({"rows": "none"}))
    assert paper_report.main(argv) == 2
    assert f"{path}: rows is not a list" in capsys.readouterr().err


# ------------------------------------------------------- 8. the workers' temporary folders
def test_killed_workers_leave_no_temporary_folders(tmp_path, monkeypatch):
    import tempfile

    system_tmp = tmp_path / "tmp"
    system_tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(system_tmp))  # the spawned workers' temporary folder
    monkeypatch.setattr(tempfile, "tempdir", None)
    out = tmp_path / "out"
    left = out / ".ni4c-tmp" / "ni4c-cell-left-by-a-killed-worker"
    left.mkdir(parents=True)
    assert bench.main(_argv(out, methods="fcrash,fwidth", seeds="0,1", jobs="2")) == 0
    rows = {(r["method"], r["seed"]): r["status"] for r in _read_csv(out / ENV_ID / "table.csv")}
    assert rows == {("fcrash", "0"): "error", ("fcrash", "1"): "error",
                    ("fwidth", "0"): "ok", ("fwidth", "1"): "ok"}
    assert not list(system_tmp.glob("ni4c-cell-*"))
    assert not (out / ".ni4c-tmp").exists()
