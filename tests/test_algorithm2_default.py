"""`benchmarks.experiments.algorithm2_default`: its arguments are checked and its rows written
as run."""

import json

import pytest

from benchmarks.experiments import algorithm2_default as a2


@pytest.mark.parametrize("given, says", [
    (["--jobs", "0"], "--jobs must be >= 1, got 0"),
    (["--plants", "NLinkPendulum-v0:n"], "expected Id[:key=value...], got 'NLinkPendulum-v0:n'"),
])
def test_bad_arguments_are_a_usage_error_naming_what_was_expected(given, says, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        a2.main([*given, "--out", str(tmp_path / "out.json")])
    assert exit_info.value.code == 2
    assert says in capsys.readouterr().err
    assert not (tmp_path / "out.json").exists()


def test_one_row_per_plant_and_seed_in_that_order(monkeypatch, tmp_path):
    monkeypatch.setattr(a2, "run", lambda spec, seed, record: {"plant": spec, "seed": seed,
                                                                "record": str(record)})
    out = tmp_path / "out.json"
    assert a2.main(["--plants", "NLinkPendulum-v0:n=2,CartPole-NI4C-v0", "--seeds", "0,2",
                    "--record", str(tmp_path), "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    assert [(r["plant"], r["seed"]) for r in written["rows"]] == [
        ("NLinkPendulum-v0:n=2", 0), ("NLinkPendulum-v0:n=2", 2), ("CartPole-NI4C-v0", 0),
        ("CartPole-NI4C-v0", 2)]
    assert {r["record"] for r in written["rows"]} == {str(tmp_path)}
    assert written["rounds"] * written["n_per_round"] >= 10_000


def test_a_rerun_keeps_the_rows_it_holds_and_runs_only_the_missing_ones(monkeypatch, tmp_path):
    calls = []

    def fake(spec, seed, record):
        calls.append((spec, seed))
        return {"plant": spec, "seed": seed, "roa": 0.5}

    monkeypatch.setattr(a2, "run", fake)
    out = tmp_path / "out.json"
    assert a2.main(["--plants", "CartPole-NI4C-v0", "--seeds", "0", "--out", str(out)]) == 0
    kept = json.loads(out.read_text())
    kept["rows"][0]["roa"] = 0.9  # what the first run wrote is what the second keeps
    out.write_text(json.dumps(kept))
    assert a2.main(["--plants", "CartPole-NI4C-v0", "--seeds", "0,1", "--out", str(out)]) == 0
    assert calls == [("CartPole-NI4C-v0", 0), ("CartPole-NI4C-v0", 1)]
    rows = json.loads(out.read_text())["rows"]
    assert [(r["seed"], r["roa"]) for r in rows] == [(0, 0.9), (1, 0.5)]
