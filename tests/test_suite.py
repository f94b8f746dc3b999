"""``ni4c-bench --suite paper`` end to end: head-to-head, every study's table, figure and config,
resume, usage errors, and the README report built from the tables.

The default test runs the real methods and studies at the hidden ``--budget tiny`` on a reduced
suite (two plants, three methods, few starts) so that it takes well under a minute; the full
suite at ``--budget quick`` is the ``slow`` test.
"""

from __future__ import annotations

import json
import os

import pytest

from benchmarks import bench, paper_report, suite_def
from benchmarks.cells import env_tag

STUDY_FILES = ("table.md", "table.csv", "table.json", "figure.png", "config.json")
SMALL_PLANTS = [("NLinkPendulum-v0", {"n": 2}), ("NLinkPendulumTrack-v0", {})]
SMALL_METHODS = ["ni4c-paper", "ni4c", "lqr"]


@pytest.fixture
def small_suite(monkeypatch):
    monkeypatch.setattr(suite_def, "PAPER_PLANTS", SMALL_PLANTS)
    monkeypatch.setattr(suite_def, "PAPER_METHODS", SMALL_METHODS)
    monkeypatch.setattr(paper_report, "PAPER_PLANTS", SMALL_PLANTS)
    monkeypatch.setattr(paper_report, "PAPER_METHODS", SMALL_METHODS)


def _argv(out):
    return ["--suite", "paper", "--budget", "tiny", "--jobs", "2", "--n-eval", "40",
            "--grid", "5", "--horizon", "2", "--no-figures", "--out", str(out)]


def _rows(out, study):
    return json.loads((out / "studies" / study / "table.json").read_text())["rows"]


def _summary(out, plant, method):
    res = json.loads((out / env_tag(*plant) / "results.json").read_text())
    return res["summary"][method]


def test_tiny_suite_end_to_end_resume_and_report(tmp_path, capsys, small_suite):
    out = tmp_path / "suite"
    assert bench.main(_argv(out)) == 0
    err = capsys.readouterr().err
    # head-to-head: every plant x method, judged on the same starts
    for plant in SMALL_PLANTS:
        res = json.loads((out / env_tag(*plant) / "results.json").read_text())
        assert sorted(res["summary"]) == sorted(SMALL_METHODS)
        assert res["config"]["suite"] == "paper" and res["config"]["n_eval"] == 40
    # every study: table (md/csv/json), figure, config with command and versions
    for name in suite_def.STUDY_NAMES:
        folder = out / "studies" / name
        for f in STUDY_FILES:
            assert (folder / f).is_file(), f"{name}/{f} missing\n{err}"
        cfg = json.loads((folder / "config.json").read_text())
        assert cfg["command"].startswith("ni4c-bench --suite paper --budget tiny")
        assert cfg["versions"]["torch"] and cfg["resolved"]["level"] == "tiny"
        assert not (folder / "error.json").exists()
    # sample efficiency: plant samples are the cells' own counts and grow with the data
    se = [r for r in _rows(out, "sample_efficiency") if r["method"] == "ni4c"
          and r["plant"] == "NLinkPendulum-v0 (n=2)"]
    assert [r["budget"] for r in se] == ["n_train=100", "n_train=300"]
    assert se[0]["plant_samples"] < se[1]["plant_samples"]
    # n_train=300 is the head-to-head's tiny budget: the same cell, the same numbers
    h2h = _summary(out, SMALL_PLANTS[0], "ni4c")
    assert se[1]["plant_samples"] == h2h["plant_samples"]["mean"]
    assert se[1]["roa"] == pytest.approx(h2h["roa_fraction"]["mean"])
    assert not list((out / "studies" / "sample_efficiency").rglob("ni4c@n_train=300_seed0.json"))
    assert list((out / "studies" / "sample_efficiency").rglob("ni4c@n_train=100_seed0.json"))
    # alpha: 1 x alpha_plant is the head-to-head cell of the paper's method
    al = {(r["plant"], r["setting"]): r for r in _rows(out, "alpha")}
    assert al[("NLinkPendulum-v0 (n=2)", "1 × α_plant")]["roa"] == pytest.approx(
        _summary(out, SMALL_PLANTS[0], "ni4c-paper")["roa_fraction"]["mean"])
    assert al[("NLinkPendulum-v0 (n=2)", "0.25 × α_plant")]["alpha"] == pytest.approx(0.125)
    # Theorem 1 with random weights: V decays at rate alpha from every start; a plain MLP: no
    rw = {r["field"]: r for r in _rows(out, "random_weights")}
    assert rw["Theorem-1 f_s (random)"]["converged"] == 1.0
    assert rw["Theorem-1 f_s (random)"]["max_vdot_plus_alpha_v"] <= 1e-4
    assert rw["plain random MLP"]["max_vdot_plus_alpha_v"] > 1e-2
    # Algorithm 2: plant samples accumulate round by round; rows for every round
    a2 = [r for r in _rows(out, "algorithm2") if isinstance(r["round"], int)]
    assert [r["round"] for r in a2] == [1, 2]
    assert a2[1]["plant_samples"] > a2[0]["plant_samples"] > 0
    mc = {r["region"]: r for r in _rows(out, "mc_dropout")}
    assert mc["whole slice"]["starts"] == 25
    assert {r["method"] for r in _rows(out, "tracking")} == set(SMALL_METHODS)

    # resume: nothing runs again
    stamps = {n: os.stat(out / "studies" / n / "config.json").st_mtime_ns
              for n in suite_def.STUDY_NAMES}
    assert bench.main(_argv(out)) == 0
    err2 = capsys.readouterr().err
    n_cells = len(list(out.rglob("cells/*_seed0.json")))
    assert f"resuming: {n_cells} finished cell(s) skipped" in err2
    for n in suite_def.STUDY_NAMES:
        assert f"study {n}: finished with the same settings, skipped" in err2
        assert os.stat(out / "studies" / n / "config.json").st_mtime_ns == stamps[n]

    # the README report: every number from the committed tables
    readme = tmp_path / "README.md"
    readme.write_text("# x\n<!-- paper-results -->\nSTALE-TEXT\n<!-- /paper-results -->\n"
                      "<!-- paper-reproduce -->\nSTALE-TEXT\n<!-- /paper-reproduce -->\n")
    assert paper_report.main(["--results", str(out), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "STALE-TEXT" not in text
    for plant in SMALL_PLANTS:
        for m in SMALL_METHODS:
            s = _summary(out, plant, m)["roa_fraction"]
            cell = f"| {m} | 1/1 | {s['mean']:.3f} ± {s['std']:.3f} |"
            assert cell in text, cell
    assert "| ppo | – | – | not run |" not in text  # ppo is not in this suite
    rounds = " → ".join(f"{r['roa']:.3f}" for r in a2)
    assert rounds in text
    assert "Random weights" in text and "| holds |" in text


def test_study_option_runs_only_those_studies_and_the_cells_they_read(tmp_path, capsys,
                                                                      small_suite):
    out = tmp_path / "suite"
    assert bench.main(_argv(out) + ["--study", "random_weights"]) == 0
    assert bench.main(_argv(out) + ["--study", "tracking"]) == 0
    err = capsys.readouterr().err
    studies = sorted(p.name for p in (out / "studies").iterdir() if p.is_dir())
    assert studies == ["random_weights", "tracking"]
    for name in studies:
        for f in STUDY_FILES:
            assert (out / "studies" / name / f).is_file(), f"{name}/{f} missing\n{err}"
    # the tracking study read the tracking plant's head-to-head cells, so they ran; the
    # 2-link's head-to-head cells were not run, but its table is written (all missing)
    track, two_link = (out / env_tag(*p) for p in (SMALL_PLANTS[1], SMALL_PLANTS[0]))
    assert sorted(p.name for p in (track / "cells").glob("*.json")) == sorted(
        f"{m}_seed0.json" for m in SMALL_METHODS)
    assert not list((two_link / "cells").glob("*.json"))
    assert (two_link / "table.md").is_file()
    # the index keeps the study run before
    index = json.loads((out / "studies" / "index.json").read_text())["studies"]
    assert set(index) == {"random_weights", "tracking"}


@pytest.mark.parametrize("argv", [["--suite", "paper", "--study", "alpha,nope"],
                                  ["--env", "NLinkPendulum-v0", "--method", "lqr",
                                   "--study", "alpha"]])
def test_bad_study_option_is_a_usage_error(tmp_path, argv, capsys):
    with pytest.raises(SystemExit) as exc:
        bench.main([*argv, "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "--study" in capsys.readouterr().err


@pytest.mark.parametrize("extra", [["--env", "NLinkPendulum-v0"], ["--method", "lqr"],
                                   ["--sweep", "alpha=0.1,0.2"]])
def test_suite_conflicts_are_usage_errors(tmp_path, extra, capsys):
    with pytest.raises(SystemExit) as exc:
        bench.main(["--suite", "paper", *extra, "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "cannot be combined" in capsys.readouterr().err


def test_env_or_suite_required(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        bench.main(["--method", "lqr", "--out", str(tmp_path)])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        bench.main(["--env", "NLinkPendulum-v0", "--out", str(tmp_path)])
    assert exc.value.code == 2


def test_suite_default_out_and_expansion():
    from benchmarks.cli_args import parse_args

    args = parse_args(["--suite", "paper", "--budget", "tiny", "--jobs", "1"])
    assert args.out == "results/paper-tiny"
    assert args.methods == suite_def.PAPER_METHODS
    assert [(s["id"], s["kwargs"]) for s in args.envs] == suite_def.PAPER_PLANTS
    assert suite_def.suite_default_out("paper", "paper") == "benchmarks/results/paper"


@pytest.mark.slow
def test_quick_suite_end_to_end(tmp_path):
    out = tmp_path / "quick"
    assert bench.main(["--suite", "paper", "--budget", "quick", "--out", str(out)]) == 0
    for plant in suite_def.PAPER_PLANTS:
        res = json.loads((out / env_tag(*plant) / "results.json").read_text())
        assert sorted(res["summary"]) == sorted(suite_def.PAPER_METHODS)
    for name in suite_def.STUDY_NAMES:
        for f in STUDY_FILES:
            assert (out / "studies" / name / f).is_file()
    readme = tmp_path / "README.md"
    readme.write_text("<!-- paper-results -->\n<!-- /paper-results -->\n"
                      "<!-- paper-reproduce -->\n<!-- /paper-reproduce -->\n")
    assert paper_report.main(["--results", str(out), "--readme", str(readme)]) == 0
    assert "not run" not in readme.read_text().split("<!-- paper-reproduce -->")[0]
