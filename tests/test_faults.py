"""Fault tests of `ni4c-bench`: a killed driver, Ctrl-C, two benches on one ``--out``, and runs
that would overwrite results of another configuration.

Real subprocesses (``python -m benchmarks.bench``) with the fast ``lqr`` method and the hidden
``--budget tiny``; process trees are read from ``/proc`` (Linux).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from benchmarks import bench
from benchmarks.store import LOCK_NAME

ROOT = Path(__file__).resolve().parents[1]
ENV = "NLinkPendulum-v0"
TAG = "NLinkPendulum-v0"
PATIENCE = 600.0  # seconds: the most any wait below lasts before the test fails

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")


def _argv(out: Path, seeds: str = "0", jobs: str = "1", *extra: str) -> list[str]:
    return ["--env", ENV, "--method", "lqr", "--budget", "tiny", "--seeds", seeds,
            "--jobs", jobs, "--no-figures", "--out", str(out), *extra]


def _start(argv: list[str]) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return subprocess.Popen([sys.executable, "-m", "benchmarks.bench", *argv], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=_default_sigint)


def _default_sigint() -> None:
    """The bench as a terminal starts it: SIGINT not ignored. (A test runner launched as a
    background job of a non-interactive shell inherits SIGINT ignored, and Python keeps an
    inherited ignore, so the bench would never see the test's Ctrl-C.)"""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _stat(pid: int) -> tuple[int, str] | None:
    """(ppid, state) of a live process, or None (gone or a zombie)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    state, ppid = fields[0], int(fields[1])
    return None if state in ("Z", "X") else (ppid, state)


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            st = _stat(int(d.name))
            if st is not None and st[0] == pid:
                out.append(int(d.name))
    return out


def _workers(pid: int) -> list[int]:
    """The bench's spawned workers (children running multiprocessing's spawn_main)."""
    out = []
    for c in _children(pid):
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if "spawn_main" in cmd:
            out.append(c)
    return out


def _wait_for(pred, timeout: float = PATIENCE, step: float = 0.05):
    """``pred()`` as soon as it is true, polling every ``step`` s; its last value after
    ``timeout`` s (a generous bound for a busy machine, not a measure of speed)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(step)
    return pred()


def _cells(out: Path) -> dict[str, int]:
    """Finished cell JSONs -> mtime_ns."""
    found = {}
    for p in (out / TAG / "cells").glob("*.json"):
        try:
            if json.loads(p.read_text()).get("status") == "ok":
                found[p.name] = p.stat().st_mtime_ns
        except (OSError, json.JSONDecodeError):
            pass
    return found


def _gone(pids: list[int]) -> bool:
    return all(_stat(p) is None for p in pids)


def test_killed_driver_takes_its_workers_with_it(tmp_path):
    proc = _start(_argv(tmp_path, "0,1,2,3,4", "2"))
    try:
        # two finished cells: both workers are up and running cells from the queue
        assert _wait_for(lambda: len(_cells(tmp_path)) >= 2), "no cells finished"
        workers = _workers(proc.pid)
        assert len(workers) == 2, workers
        proc.send_signal(signal.SIGKILL)
        proc.wait(PATIENCE)
        assert _wait_for(lambda: _gone(workers)), f"workers {workers} outlived the driver"
        before = _cells(tmp_path)
        time.sleep(1.0)
        assert _cells(tmp_path) == before  # nobody runs queued cells any more
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # the SIGKILLed driver left a stale lock: the next run takes it over and resumes
    assert (tmp_path / LOCK_NAME).exists()
    assert bench.main(_argv(tmp_path, "0")) == 0
    assert not (tmp_path / LOCK_NAME).exists()


def test_ctrl_c_stops_workers_keeps_finished_cells_and_resumes(tmp_path):
    argv = _argv(tmp_path, "0,1,2,3,4,5,6,7,8,9", "2")  # a queue that outlasts the interrupt
    proc = _start(argv)
    try:
        assert _wait_for(lambda: _cells(tmp_path)), "no cell finished"
        workers = _workers(proc.pid)
        os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the workers get it too
        _, err = proc.communicate(timeout=PATIENCE)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "interrupted — rerun the same command to resume" in err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert _wait_for(lambda: _gone(workers)), f"workers {workers} survived Ctrl-C"
    done = _cells(tmp_path)
    assert 1 <= len(done) < 10, "the queue was not cancelled"
    time.sleep(0.5)
    assert _cells(tmp_path) == done
    assert not (tmp_path / LOCK_NAME).exists()

    rerun = _start(argv)
    _, err = rerun.communicate(timeout=PATIENCE)
    assert rerun.returncode == 0, err
    assert f"resuming: {len(done)} finished cell(s) skipped" in err
    after = _cells(tmp_path)
    assert len(after) == 10
    assert {k: after[k] for k in done} == done  # finished cells were not run again


def test_interrupt_inside_an_exec_string_still_exits_130(tmp_path):
    """A Ctrl-C that strikes inside an ``exec`` of a string (as in scipy's imports, which the
    first LQR cell runs) makes CPython end ``sys.exit(main())`` by SIGINT even though `main`
    caught it; the console script still exits with 130."""
    (tmp_path / "interrupted_bench.py").write_text(
        "import sys\n"
        "from benchmarks import bench\n"
        "bench.run_bench = lambda args: exec('raise KeyboardInterrupt')  # a test double\n"
        "sys.argv[1:] = ['--env', 'NLinkPendulum-v0', '--method', 'lqr', '--out', sys.argv[1]]\n"
        "bench.cli()\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(tmp_path)])}
    proc = subprocess.run([sys.executable, "-m", "interrupted_bench", str(tmp_path / "out")],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=PATIENCE)
    assert proc.returncode == 130, proc.stderr
    assert "interrupted — rerun the same command to resume" in proc.stderr


def test_second_bench_on_one_out_is_refused(tmp_path, capsys):
    first = _start(_argv(tmp_path, "0,1,2,3,4,5,6,7,8,9"))
    try:
        assert _wait_for(lambda: (tmp_path / LOCK_NAME).exists()), "no lock file"
        assert bench.main(_argv(tmp_path, "0")) == 2
        err = capsys.readouterr().err
        assert str(tmp_path / LOCK_NAME) in err and f"pid {first.pid}" in err, err
        assert first.poll() is None  # the first bench was not disturbed
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=PATIENCE)
    assert first.returncode == 130
    assert not (tmp_path / LOCK_NAME).exists()  # released on Ctrl-C


def test_stale_lock_of_a_dead_pid_is_taken_over(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    import socket

    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(),
                                                  "started": "earlier"}))
    assert bench.main(_argv(tmp_path, "0")) == 0
    assert not (tmp_path / LOCK_NAME).exists()


def test_other_configuration_is_never_overwritten_without_rerun(tmp_path, capsys):
    assert bench.main(_argv(tmp_path, "0")) == 0
    env_dir = tmp_path / TAG
    cell = env_dir / "cells" / "lqr_seed0.json"
    keep = {p: p.read_bytes() for p in (cell, env_dir / "table.md", env_dir / "table.csv",
                                        env_dir / "results.json")}
    capsys.readouterr()
    quick = ["--env", ENV, "--method", "lqr", "--quick", "--jobs", "1", "--no-figures",
             "--out", str(tmp_path)]
    for argv in (quick, _argv(tmp_path, "0", "1", "--n-eval", "50"),
                 _argv(tmp_path, "5", "1", "--horizon", "3")):  # another cell, same table
        assert bench.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "--rerun" in err and "another configuration" in err, err
        assert {p: p.read_bytes() for p in keep} == keep, argv
    assert not (env_dir / "cells" / "lqr_seed5.json").exists()

    # the same configuration adds cells, and the table holds the earlier run's cell too
    assert bench.main(_argv(tmp_path, "1")) == 0
    rows = (env_dir / "table.csv").read_text().splitlines()[1:]
    assert sorted(r.split(",")[3] for r in rows) == ["0", "1"]
    assert cell.read_bytes() == keep[cell]

    # --rerun replaces, and the table is built only from cells of its own key
    assert bench.main(_argv(tmp_path, "0", "1", "--n-eval", "50", "--rerun")) == 0
    rec = json.loads(cell.read_text())
    assert rec["roa"]["n"] == 50
    rows = (env_dir / "table.csv").read_text().splitlines()[1:]
    assert [r.split(",")[3] for r in rows] == ["0"]  # seed 1 has the old key: not in the table
    assert (env_dir / "cells" / "lqr_seed1.json").exists()  # ... and it was not deleted


def test_negative_seeds_are_a_usage_error(tmp_path, capsys):
    for seeds in ("-1", "0,-2"):
        with pytest.raises(SystemExit) as exc:
            bench.main(_argv(tmp_path, seeds))
        assert exc.value.code == 2
        assert "seeds must be >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        bench.main(["--env", ENV, "--method", "lqr", "--seeds=-1", "--out", str(tmp_path)])
    assert exc.value.code == 2
