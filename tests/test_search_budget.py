"""`benchmarks.experiments.search_budget`: the design search rerun on a saved fit, judged on the
true plant."""

import json

import gymnasium as gym
import torch

import ni4c_envs  # noqa: F401
from benchmarks.experiments import search_budget
from ni4c_learn import NI4C


def test_reruns_the_fits_own_search_and_scores_every_budget_and_draw(tmp_path):
    torch.set_num_threads(1)
    env = gym.make("NLinkPendulum-v0", n=1)
    agent = NI4C(env, seed=0, select_starts=20, select_horizon=1.0)
    agent.fit(n_train=300, n_val=60, epochs=2, quiet=True)
    agent.save(tmp_path / "cells" / "ni4c_seed0_model" / "model")
    own = len(agent.design_choice["search"])
    out = tmp_path / "budget.json"
    cells = str(tmp_path / "cells")
    record = search_budget.main(["--env", "NLinkPendulum-v0:n=1", "--cells", cells, "--seeds", "0",
                                 "--budgets", f"{own},{2 * own}", "--draws",
                                 "2", "--n-eval", "40", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(record))
    rows = record["rows"]
    assert [(r["budget"], r["draw"]) for r in rows] == [
        (b, d) for b in (own, 2 * own) for d in (0, 1)]
    # draw 0 at the fit's own budget is the fit's search: it must choose the saved design
    assert rows[0]["reproduces_saved"] is True
    assert all("reproduces_saved" not in r for r in rows[1:])
    assert all(0.0 <= r["true_roa"] <= 1.0 and r["search_cpu_seconds"] > 0 for r in rows)
    assert record["summary"][str(own)]["n"] == 2
