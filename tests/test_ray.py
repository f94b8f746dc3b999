"""`ni4c-bench --backend ray` (benchmarks/ray_backend.py) and ``--sweep`` (benchmarks/scale.py).

One local Ray instance for the module (2 CPUs, no dashboard); the bench joins it (a
`RayBackend` finding Ray initialised uses that instance and leaves it running). Cells are the
LQR baseline at the hidden ``--budget tiny`` on the vehicle plant (about a second each), and a
test method ``rsleep`` whose ``fit`` writes its worker's pid to a marker file and, for seed 1,
sleeps until it is killed. Workers import this module by name (it is on the driver's
``sys.path``, which `RayBackend` passes on).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import ray

from benchmarks import bench
from benchmarks.cells import Task
from benchmarks.ray_backend import RayBackend
from ni4c_learn.judge.methods import register_method

MARKERS_ENV = "NI4C_TEST_RAY_MARKERS"
ENV = ["--env", "VehiclePath-v0"]
TINY = ["--budget", "tiny", "--n-eval", "50", "--grid", "5", "--no-figures"]
TIMING = {"fit_seconds", "eval_seconds", "certified_seconds"}  # wall times differ run to run
PATIENCE = 600.0  # seconds: the most any wait below lasts before the test fails


def _wait_for(pred, what: str, timeout: float = PATIENCE, step: float = 0.1):
    """Poll ``pred()`` until it is true and return its value; fail naming ``what`` after
    ``timeout`` s (a generous bound for a busy machine, not a measure of speed)."""
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() >= deadline:
            pytest.fail(f"waited {timeout:.0f} s for {what}")
        time.sleep(step)


# ----------------------------------------------------------------------------- a test method
class SleepMethod:
    """Follows `ni4c_learn.judge.methods.Method`: u = 0; ``fit`` writes ``<seed>.pid`` (this
    worker's pid) under ``$NI4C_TEST_RAY_MARKERS`` and, for seed 1, sleeps (the test kills it)."""

    def __init__(self, env, seed=0):
        self.env, self.seed = env, int(seed)
        self.samples_used = self.plant_samples = 0
        self.fit_seconds, self.learning_curves = 0.0, {}

    @classmethod
    def option_names(cls):
        return set()

    def fit(self, *, log_dir=None, quiet=False):
        marker = Path(os.environ[MARKERS_ENV]) / f"{self.seed}.pid"
        marker.write_text(str(os.getpid()))
        if self.seed == 1:
            time.sleep(PATIENCE)  # until the test kills (or cancels) it
        return self

    def policy(self, x):
        return np.zeros((np.asarray(x).shape[0], 1))

    def save(self, path):
        Path(str(path) + ".json").write_text(json.dumps({"seed": self.seed}))

    @classmethod
    def load(cls, path, env):
        return cls(env, seed=json.loads(Path(str(path) + ".json").read_text())["seed"])


register_method("rsleep", SleepMethod, overwrite=True)


# ---------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def markers(tmp_path_factory):
    return tmp_path_factory.mktemp("markers")


@pytest.fixture(scope="module", autouse=True)
def ray_instance(markers):
    os.environ[MARKERS_ENV] = str(markers)  # before ray.init: the workers inherit it
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="warning")
    yield
    ray.shutdown()


def _bench(out: Path, *argv: str) -> int:
    return bench.main([*ENV, *TINY, "--out", str(out), *argv])


def _csv(path: Path, drop: set[str] = frozenset()) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(fh)]


def _cell(out: Path, stem: str) -> dict:
    return json.loads((out / "VehiclePath-v0" / "cells" / f"{stem}.json").read_text())


@pytest.fixture(scope="module")
def lqr_runs(tmp_path_factory):
    """The same tiny LQR bench (seeds 0, 1) on both backends."""
    base = tmp_path_factory.mktemp("lqr")
    local, remote = base / "local", base / "ray"
    assert _bench(local, "--method", "lqr", "--seeds", "0,1", "--jobs", "1") == 0
    assert _bench(remote, "--method", "lqr", "--seeds", "0,1", "--jobs", "2",
                  "--backend", "ray") == 0
    return local, remote


# ------------------------------------------------------------------------------------- tests
def test_local_and_ray_give_identical_tables(lqr_runs):
    local, remote = (p / "VehiclePath-v0" for p in lqr_runs)
    rows_l, rows_r = _csv(local / "table.csv", TIMING), _csv(remote / "table.csv", TIMING)
    assert [r["status"] for r in rows_r] == ["ok", "ok"]
    assert rows_l == rows_r
    summ = [_csv(d / "summary.csv") for d in (local, remote)]
    assert [r for r in summ[0] if r["metric"] not in TIMING] == \
        [r for r in summ[1] if r["metric"] not in TIMING]
    for stem in ("lqr_seed0", "lqr_seed1"):
        a, b = (np.load(d / "cells" / f"{stem}.npz") for d in (local, remote))
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        assert _cell(lqr_runs[0], stem)["cell_key"] == _cell(lqr_runs[1], stem)["cell_key"]


@pytest.mark.parametrize("backend", ["ray", "local"])
def test_resume_of_a_half_finished_ray_run_skips_finished_cells(lqr_runs, tmp_path, backend,
                                                                capsys):
    out = tmp_path / "out"
    shutil.copytree(lqr_runs[1], out)  # copy2: mtimes kept
    cells = out / "VehiclePath-v0" / "cells"
    (cells / "lqr_seed1.json").unlink()  # the run "stopped" before seed 1 was written
    done = cells / "lqr_seed0.json"
    before = done.stat().st_mtime_ns
    assert _bench(out, "--method", "lqr", "--seeds", "0,1", "--jobs", "2",
                  "--backend", backend) == 0
    assert "resuming: 1 finished cell(s) skipped" in capsys.readouterr().err
    assert done.stat().st_mtime_ns == before
    assert _cell(out, "lqr_seed1")["status"] == "ok"
    assert _csv(out / "VehiclePath-v0" / "table.csv", TIMING) == \
        _csv(lqr_runs[1] / "VehiclePath-v0" / "table.csv", TIMING)


def test_killed_ray_worker_gives_an_error_cell_and_the_others_finish(tmp_path, markers):
    for p in markers.glob("*.pid"):
        p.unlink()
    victim = markers / "1.pid"
    killed: list[int] = []
    bench_done = threading.Event()

    def kill_when_started() -> None:
        # the marker is written, then the pid is asleep in fit; stop looking once the bench ends
        while not (victim.exists() and victim.read_text()):
            if bench_done.wait(0.1):
                return
        pid = int(victim.read_text())
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)

    killer = threading.Thread(target=kill_when_started, daemon=True)
    killer.start()
    try:
        assert _bench(tmp_path, "--method", "rsleep", "--seeds", "0,1,2", "--jobs", "2",
                      "--backend", "ray") == 0
    finally:
        bench_done.set()
        killer.join()
    assert killed, "the sleeping cell never started"
    bad = _cell(tmp_path, "rsleep_seed1")
    assert bad["status"] == "error"  # a rerun (max_retries > 0) would have finished "ok"
    assert "Worker" in bad["error"]["type"] or "Crash" in bad["error"]["message"], bad["error"]
    assert [_cell(tmp_path, f"rsleep_seed{s}")["status"] for s in (0, 2)] == ["ok", "ok"]
    rows = _csv(tmp_path / "VehiclePath-v0" / "table.csv")
    assert [(r["seed"], r["status"]) for r in rows] == [("0", "ok"), ("1", "error"),
                                                       ("2", "ok")]


def test_interrupt_cancels_outstanding_ray_tasks(tmp_path, markers):
    """KeyboardInterrupt in the driver (here raised by on_result) force-cancels the running
    cell (its worker dies) and propagates; the cell handed over before stays handed over."""
    for p in markers.glob("*.pid"):
        p.unlink()
    args = bench.parse_args([*ENV, *TINY, "--method", "rsleep", "--seeds", "0,1", "--out",
                             str(tmp_path)])
    tasks: list[Task] = bench.make_tasks(args, tmp_path)
    seen: list[int] = []

    marker = markers / "1.pid"

    def on_result(task, output):
        seen.append(task.seed)
        _wait_for(lambda: marker.exists() and marker.read_text(),
                  f"seed 1's worker to start its fit (its marker {marker})")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        RayBackend(2).run(tasks, on_result)
    assert seen == [0]
    pid = int(marker.read_text())

    def gone() -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        return False

    _wait_for(gone, f"the cancelled cell's worker {pid} to die")


def test_backend_ray_without_ray_is_a_usage_error_naming_the_extra(tmp_path, capsys,
                                                                   monkeypatch):
    from benchmarks import scale

    monkeypatch.setattr(scale, "ray_installed", lambda: False)
    with pytest.raises(SystemExit) as exc:
        _bench(tmp_path, "--method", "lqr", "--backend", "ray")
    assert exc.value.code == 2
    assert 'pip install -e ".[ray]"' in capsys.readouterr().err


def test_sweep_unknown_field_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        _bench(tmp_path, "--method", "lqr", "--sweep", "no_such_option=1,2")
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "no_such_option" in err and "n_select" in err  # names the field and the options


def test_sweep_makes_distinct_cells_with_the_values_in_the_table(tmp_path):
    assert _bench(tmp_path, "--method", "lqr", "--seeds", "0", "--backend", "ray",
                  "--sweep", "R=0.001,0.1", "--sweep", "feedforward=True") == 0
    labels = ["lqr@R=0.001,feedforward=True", "lqr@R=0.1,feedforward=True"]
    cells = [_cell(tmp_path, f"{lab}_seed0") for lab in labels]
    assert [c["status"] for c in cells] == ["ok", "ok"]
    assert [c["options"]["R"] for c in cells] == [0.001, 0.1]
    assert cells[0]["cell_key"] != cells[1]["cell_key"]
    rows = _csv(tmp_path / "VehiclePath-v0" / "table.csv")
    assert [(r["method"], r["R"], r["feedforward"]) for r in rows] == [
        (labels[0], "0.001", "True"), (labels[1], "0.1", "True")]
    md = (tmp_path / "VehiclePath-v0" / "table.md").read_text()
    assert all(lab in md for lab in labels)


def test_a_swept_option_named_like_a_result_column_does_not_overwrite_it(tmp_path):
    """An option called ``roa_fraction`` (a result column) gets the column
    ``option_roa_fraction``; the measured ROA stays in ``roa_fraction``."""
    from benchmarks.tables import write_env_report

    assert _bench(tmp_path, "--method", "lqr", "--seeds", "0") == 0
    env_dir = tmp_path / "VehiclePath-v0"
    rec = {**_cell(tmp_path, "lqr_seed0"), "options": {"roa_fraction": 0.25}}
    cfg = {**json.loads((env_dir / "config.json").read_text()),
           "sweep": {"roa_fraction": [0.25]}}
    spec = cfg["env"]
    write_env_report(env_dir, spec, [rec], cfg)
    (row,) = _csv(env_dir / "table.csv")
    assert float(row["option_roa_fraction"]) == 0.25
    assert float(row["roa_fraction"]) == pytest.approx(rec["roa"]["fraction"])
    assert rec["roa"]["fraction"] != 0.25


@pytest.mark.slow  # 4-9 minutes (two full searches, one on Ray): the suite's longest test
def test_ni4c_preset_search_on_tune_equals_the_local_search(tmp_path):
    """The preset search (and, through the same runner, the PPO search) on Ray Tune: one record
    per preset, appended by the driver, with the same held-out ROA as the sequential search."""
    from benchmarks.experiments import ni4c_search

    argv = ["--env", "VehiclePath-v0", "--presets", "paper,seeded", "--n-train", "200",
            "--n-val", "50", "--epochs", "1", "--n-eval", "50"]
    assert ni4c_search.main([*argv, "--out", str(tmp_path / "local.json")]) == 0
    assert ni4c_search.main([*argv, "--out", str(tmp_path / "tune.json"), "--backend", "ray",
                             "--jobs", "2"]) == 0
    local, tune = (json.loads((tmp_path / f"{k}.json").read_text()) for k in ("local", "tune"))
    assert sorted(r["preset"] for r in tune) == ["paper", "seeded"]
    by_preset = {r["preset"]: r for r in local}
    for rec in tune:
        assert rec["roa"]["fraction"] == by_preset[rec["preset"]]["roa"]["fraction"]
        assert rec["plant_samples"] == by_preset[rec["preset"]]["plant_samples"]
    with pytest.raises(SystemExit):  # an unknown preset is a usage error
        ni4c_search.main([*argv[:2], "--presets", "nonsense"])
