"""`benchmarks.experiments.union_bound`: the union of the recorded controllers' successes per
plant."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.experiments import union_bound


def _cell(folder, name, success, x0):
    np.savez(folder / f"{name}.npz", success=np.asarray(success, dtype=bool), x0=x0)


def test_union_counts_a_start_once_if_any_controller_brings_it_home(tmp_path):
    cells = tmp_path / "rec" / "Plant-v0" / "cells"
    cells.mkdir(parents=True)
    x0 = np.arange(8.0).reshape(4, 2)
    _cell(cells, "lqr_seed0", [1, 0, 0, 0], x0)
    _cell(cells, "ni4c_seed0", [1, 1, 0, 0], x0)
    _cell(cells, "ni4c_seed1", [0, 0, 1, 0], x0)
    _cell(cells, "ni4c@swing_steps=0_seed0", [1, 1, 1, 1], x0)  # a swept cell: left out
    out = tmp_path / "u.json"
    union_bound.main(["--record", str(tmp_path / "rec"), "--out", str(out)])
    row = json.loads(out.read_text())["plants"]["Plant-v0"]
    assert row["union"] == 0.75 and row["n_starts"] == 4
    assert row["methods"]["ni4c"] == {"seeds": [0, 1], "union": 0.75, "mean": 0.375}
    assert row["methods"]["lqr"]["union"] == 0.25
    assert row["best_cell"] == {"cell": "ni4c_seed0", "roa": 0.5}
    assert set(row["methods"]) == {"lqr", "ni4c"}


def test_cells_judged_on_other_starts_are_refused(tmp_path):
    cells = tmp_path / "cells"
    cells.mkdir()
    _cell(cells, "lqr_seed0", [1, 0], np.zeros((2, 2)))
    _cell(cells, "ppo_seed0", [1, 0], np.ones((2, 2)))
    with pytest.raises(ValueError, match="other starts"):
        union_bound.plant_union(cells)
