"""NI4C's options by capability: flat names, presets as data, "auto", frozen groups, checks."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import ni4c_envs  # noqa: F401
from ni4c_learn import NI4C
from ni4c_learn.config import (
    DECIDED,
    GROUPS,
    PRESETS,
    STRUCTURAL,
    NI4CConfig,
    option_names,
)


def test_every_flat_option_lives_in_exactly_one_capability_group():
    names = [f.name for cls in GROUPS.values() for f in dataclasses.fields(cls)]
    assert len(names) == len(set(names)) == len(option_names())
    cfg = NI4CConfig().replace(hidden=16, epochs=7, lr=0.01, swing_steps=3, roa_box_fraction=0.2)
    assert (cfg.networks.hidden, cfg.stages.epochs, cfg.optim.lr) == (16, 7, 0.01)
    assert (cfg.refine.swing_steps, cfg.data.roa_box_fraction) == (3, 0.2)
    assert cfg.flat()["hidden"] == 16 and set(cfg.flat()) == option_names()
    assert set(cfg.structural()) == set(STRUCTURAL) and set(DECIDED) <= STRUCTURAL


def test_groups_are_frozen_and_replace_leaves_the_original_alone():
    cfg = NI4CConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.networks.hidden = 8  # type: ignore[misc]
    other = cfg.replace(hidden=8)
    assert cfg.networks.hidden == 64 and other.networks.hidden == 8
    assert other.optim is cfg.optim  # untouched groups are shared, not copied


def test_presets_are_data_and_explicit_options_override_them():
    seeded = NI4CConfig.from_options()  # the default preset
    assert seeded == NI4CConfig().replace(**PRESETS["seeded"])
    assert seeded.design.policy == "lqr" and seeded.refine.safety_filter == 0.1
    assert NI4CConfig.from_options("paper") == NI4CConfig()
    assert NI4CConfig.from_options("seeded", epochs=5).stages.epochs == 5
    with pytest.raises(ValueError, match="preset must be one of"):
        NI4CConfig.from_options("nope")


def test_auto_values_follow_the_data_budget_and_none_means_auto():
    cfg = NI4CConfig().replace(select_starts=None, swing_steps="auto", design_search="auto",
                               epochs=40)
    assert cfg.design.select_starts == "auto"
    assert [cfg.starts_for(n) for n in (100, 3000, 10_000, 20_000)] == [20, 100, 300, 300]
    assert [cfg.swing_for(n) for n in (10, 1000, 10_000)] == [0, 40, 120]
    assert cfg.search_for(10_000) == 192 and cfg.stage2_epochs() == 40
    given = cfg.replace(select_starts=12, swing_steps=5, design_search=3, epochs_stage2=9)
    assert (given.starts_for(10_000), given.swing_for(10_000), given.search_for(10_000),
            given.stage2_epochs()) == (12, 5, 3, 9)


@pytest.mark.parametrize("bad, match", [
    ({"hidden": 0}, "hidden must be >= 1"),
    ({"swing_steps": -1}, "swing_steps must be an integer >= 0 or 'auto'"),
    ({"design_search": "lots"}, "design_search must be an integer"),
    ({"select_starts": 2.5}, "select_starts must be an integer"),
    ({"weighting": "distance"}, "weighting must be one of"),
    ({"near_eq_fraction": 0.5, "roa_box_fraction": 0.6}, "roa_box_fraction must be in"),
    ({"gain_q": [1.0, 2.0]}, "gain_q needs gain_r"),
    ({"safety_filter": -0.1}, "safety_filter must be >= 0"),
    ({"boundary_steps": 3}, "unknown NI4C options"),
])
def test_bad_options_name_what_was_expected(bad, match):
    with pytest.raises(ValueError, match=match):
        NI4CConfig().replace(**bad)


def test_a_fit_never_changes_its_config_and_a_refit_may_not_change_the_structure():
    env = gym.make("NLinkPendulum-v0", n=1)
    agent = NI4C(env, seed=0, swing_steps=0, select_starts=20)
    before = agent.config
    agent.fit(n_train=200, n_val=60, epochs=1, quiet=True)
    assert agent.config == before and agent.config.lyapunov.Q is None
    assert agent.fitted_.Q is not None and agent.fitted_.gain_r is not None
    assert agent.structure.lyapunov.Q == agent.fitted_.Q
    with pytest.raises(ValueError, match="fix the network structure"):
        agent.fit(n_train=200, n_val=60, epochs=1, quiet=True, hidden=8)
    assert np.isfinite(agent.policy(np.zeros((1, 2)))).all()


def test_saved_options_come_back_whole(tmp_path):
    env = gym.make("NLinkPendulum-v0", n=1)
    agent = NI4C(env, seed=0, swing_steps=0, select_starts=20, lr=3e-3, epochs=2)
    agent.fit(n_train=200, n_val=60, quiet=True)
    back = NI4C.load(agent.save(tmp_path / "m"), env)
    assert back.config == agent.config  # training options too, not only the structure
    assert dataclasses.asdict(back.fitted_) == dataclasses.asdict(agent.fitted_)
