"""`benchmarks.experiments.unseen_plants`: its NI4C options are checked before any fit runs."""

import pytest

from benchmarks.experiments import unseen_plants


@pytest.mark.parametrize("given, says", [
    (["foo=1"], "unknown NI4C options ['foo']"),
    (["swing_steps"], "--options expects KEY=VALUE"),
])
def test_bad_options_are_a_usage_error_naming_what_was_expected(given, says, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        unseen_plants.main(["--options", *given, "--out", str(tmp_path / "out.json")])
    assert exit_info.value.code == 2
    assert says in capsys.readouterr().err
    assert not (tmp_path / "out.json").exists()


def test_jobs_below_one_is_a_usage_error(capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        unseen_plants.main(["--jobs", "0", "--out", str(tmp_path / "out.json")])
    assert exit_info.value.code == 2
    assert "--jobs must be >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "out.json").exists()


def test_rows_come_in_plant_then_seed_order_from_every_job(monkeypatch, tmp_path):
    def fake(name, seed, options, n_eval):
        return [{"plant": name, "method": m, "seed": seed, "n_eval": n_eval} for m in ("a", "b")]

    monkeypatch.setattr(unseen_plants, "run_plant_seed", fake)
    out = tmp_path / "out.json"
    assert unseen_plants.main(["--seeds", "0,1", "--plants", "duffing-saddle,readme-pendulum",
                               "--n-eval", "7", "--out", str(out)]) == 0
    import json

    rows = json.loads(out.read_text())["rows"]
    assert [(r["plant"], r["seed"], r["method"]) for r in rows] == [
        (p, s, m) for p in ("duffing-saddle", "readme-pendulum") for s in (0, 1) for m in "ab"]
    assert {r["n_eval"] for r in rows} == {7}
