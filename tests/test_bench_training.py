"""`benchmarks.experiments.bench_training`'s default path: the shipped learner's fit split into
its phases."""

import json

import pytest

from benchmarks.experiments import bench_training


def test_parse_env_reads_ids_and_typed_kwargs():
    assert bench_training._parse_env("CartPole-NI4C-v0") == ("CartPole-NI4C-v0", {})
    assert bench_training._parse_env("VehiclePath-v0:curvature=0.1:name=a") == (
        "VehiclePath-v0", {"curvature": 0.1, "name": "a"})
    assert bench_training._parse_env("NLinkPendulum-v0:n=3")[1]["n"] == 3
    with pytest.raises(ValueError, match="Id:key=value"):
        bench_training._parse_env("NLinkPendulum-v0:n")


def test_default_path_splits_the_fit_into_phases_and_keeps_earlier_results(tmp_path):
    out = tmp_path / "training.json"
    same = {"n_train": 150, "n_val": 60, "preset": "default", "threads": 1}
    earlier = {"config": {"epochs": 300}, "autograd": {"cpu_seconds": 1.0},
               "default": {"config": same, "fits": {"Other-v0": {"seconds": 1.0}}}}
    out.write_text(json.dumps(earlier))
    assert bench_training.main(["--paths", "default", "--default-envs", "NLinkPendulum-v0:n=1",
                                "--n-train", "150", "--n-val", "60", "--out", str(out)]) == 0
    results = json.loads(out.read_text())
    # the training paths not run now, and their shared config, are kept as they were
    assert results["autograd"] == earlier["autograd"] and results["config"] == earlier["config"]
    assert results["default"]["config"]["n_train"] == 150
    # a plant fitted earlier with the same config and not rerun now is kept beside the new one
    assert set(results["default"]["fits"]) == {"Other-v0", "NLinkPendulum-v0:n=1"}
    fit = results["default"]["fits"]["NLinkPendulum-v0:n=1"]
    phases = fit["phases"]
    # the default runs the swing stage (150 // 25 steps) and chooses its safety filter
    assert set(phases) == {"data_and_stage1", "design_choice", "stage2", "final_comparison",
                           "swing_stage", "safety_filter_choice"}
    assert all(v > 0 for v in phases.values()), phases
    # the phases are consecutive parts of one fit: together at most its wall time, and most of it
    assert 0.9 * fit["seconds"] <= sum(phases.values()) <= fit["seconds"] + 1e-6
    # 150 + 60 states, each queried with and without input, plus the linear design's queries
    assert fit["plant_samples"] > 2 * (150 + 60)


def test_default_path_options_are_recorded_and_reach_the_fit(tmp_path):
    out = tmp_path / "training.json"
    plain = {"n_train": 150, "n_val": 60, "preset": "default", "threads": 1}
    out.write_text(json.dumps({"default": {"config": plain, "fits": {"Other-v0": {}}}}))
    assert bench_training.main(["--paths", "default", "--default-envs", "NLinkPendulum-v0:n=1",
                                "--n-train", "150", "--n-val", "60", "--default-options",
                                "swing_steps=0", "--out", str(out)]) == 0
    default = json.loads(out.read_text())["default"]
    assert default["config"] == {**plain, "options": ["swing_steps=0"]}
    assert set(default["fits"]) == {"NLinkPendulum-v0:n=1"}  # another config: not merged
    fit = default["fits"]["NLinkPendulum-v0:n=1"]
    assert "swing_stage" not in fit["phases"]  # the option turned the stage off
    assert 0.9 * fit["seconds"] <= sum(fit["phases"].values()) <= fit["seconds"] + 1e-6


def test_unknown_path_is_a_usage_error(capsys):
    with pytest.raises(SystemExit):
        bench_training.main(["--paths", "autograd,gpu"])
    assert "unknown --paths ['gpu']" in capsys.readouterr().err
