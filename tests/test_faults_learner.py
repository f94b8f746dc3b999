"""Bad files and hostile policies against the learner and the judge: a clear error, never a
wrong answer."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import ni4c_envs  # noqa: F401
from ni4c_learn import NI4C
from ni4c_learn.judge.certify import certify_roa
from ni4c_learn.judge.linearize import closed_loop_jacobian
from ni4c_learn.judge.roa import estimate_roa


@pytest.fixture(scope="module")
def env():
    return gym.make("NLinkPendulum-v0", n=1)


@pytest.fixture(scope="module")
def saved(env, tmp_path_factory):
    agent = NI4C(env, seed=0, swing_steps=0, select_starts=20)
    agent.fit(n_train=200, n_val=60, epochs=1, quiet=True)
    folder = agent.save(tmp_path_factory.mktemp("m") / "model")
    return agent, folder


def _copy(folder, tmp_path):
    out = tmp_path / "copy"
    out.mkdir()
    for name in ("model.pt", "config.json"):
        (out / name).write_bytes((folder / name).read_bytes())
    return out


def _zeroing(x):  # a policy that writes the state it is handed: zero, "converged"
    x *= 0
    return np.zeros((len(x), 1))


def test_a_policy_cannot_write_the_state_the_judge_integrates(env):
    with pytest.raises(ValueError, match="read-only"):
        estimate_roa(env, _zeroing, n=50, horizon=2.0, seed=0)
    with pytest.raises(ValueError, match="read-only"):
        closed_loop_jacobian(env, _zeroing)
    with pytest.raises(ValueError, match="read-only"):
        certify_roa(env, _zeroing, V=np.eye(2), n=50, seed=0)
    honest = estimate_roa(env, lambda x: np.zeros((len(x), 1)), n=50, horizon=2.0, seed=0)
    assert honest.fraction < 1.0  # no input: the upright pendulum falls from most starts


def test_an_overwrite_interrupted_between_the_files_is_refused(env, saved, tmp_path,
                                                               monkeypatch):
    agent, folder = saved
    target = _copy(folder, tmp_path)
    other = NI4C(env, seed=1, swing_steps=0, select_starts=20)
    other.fit(n_train=200, n_val=60, epochs=1, quiet=True)
    import ni4c_learn.persist as persist

    def interrupted(path, obj, sort_keys=True):
        raise KeyboardInterrupt

    monkeypatch.setattr(persist, "atomic_write_json", interrupted)
    with pytest.raises(KeyboardInterrupt):
        other.save(target)  # new weights written, the config not
    monkeypatch.undo()
    with pytest.raises(ValueError, match="not the ones config.json was written with"):
        NI4C.load(target, env)


@pytest.mark.parametrize("field, value, match", [
    ("hidden", 30_000, "hidden=30000, but the weights have hidden 64"),
    ("depth", 9, "depth=9, but the weights have depth 3"),
    ("hidden", "64", "hidden='64'"),
    ("epochs", "many", "invalid options"),
    ("swing_steps", -3, "invalid options"),
])
def test_crafted_options_are_refused_before_a_model_is_built(env, saved, tmp_path, field,
                                                             value, match):
    target = _copy(saved[1], tmp_path)
    meta = json.loads((target / "config.json").read_text())
    meta["options"][field] = value
    (target / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=match):
        NI4C.load(target, env)


def test_a_wrong_typed_seed_and_non_finite_weights_are_refused(env, saved, tmp_path):
    target = _copy(saved[1], tmp_path)
    meta = json.loads((target / "config.json").read_text())
    meta["seed"] = "one"
    (target / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="seed must be an integer"):
        NI4C.load(target, env)
    agent = saved[0]
    with torch.no_grad():
        weight = agent.model.pi.m.out.weight
        keep = weight.clone()
        weight.fill_(float("nan"))
    try:
        nan_folder = agent.save(tmp_path / "nan")
    finally:
        with torch.no_grad():
            weight.copy_(keep)
    with pytest.raises(ValueError, match="non-finite weights"):
        NI4C.load(nan_folder, env)


def test_a_model_folder_is_never_written_through_a_file(saved, tmp_path):
    (tmp_path / "a_file").write_text("mine")
    with pytest.raises(ValueError, match="expected a folder"):
        saved[0].save(tmp_path / "a_file")
    assert (tmp_path / "a_file").read_text() == "mine"
