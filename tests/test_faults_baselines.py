"""Fault tests of the baselines' model folders: a model for another plant, crafted settings,
half-written folders, ill-typed JSON fields, and what a PPO fit leaves in the temporary folder.

PPO models are built without training (``PPO._build``) where only the files matter; the one fit
is a few hundred env steps.
"""

from __future__ import annotations

import io
import json
import shutil
import tempfile
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ni4c_envs  # noqa: F401  (registers the ids)
import ni4c_learn.io
from baselines import LQR, PPO
from ni4c_learn.persist import PlantMismatchWarning

torch.set_num_threads(1)


def _pendulum(**kw):
    return gym.make("NLinkPendulum-v0", n=1, **kw)


def _ppo(env, seed: int = 0, **hp) -> PPO:
    """A PPO with an untrained SB3 model (what `PPO.save` writes is all these tests need)."""
    m = PPO(env, seed=seed, select_every=None, **hp)
    m.model = m._build()
    return m


@pytest.fixture(scope="module")
def pendulum():
    return _pendulum()


@pytest.fixture(scope="module")
def lqr_dir(tmp_path_factory, pendulum):
    m = LQR(pendulum, R=0.01).fit()
    d = tmp_path_factory.mktemp("lqr") / "model"
    m.save(d)
    return m, d


@pytest.fixture(scope="module")
def ppo_dir(tmp_path_factory, pendulum):
    m = _ppo(pendulum)
    d = tmp_path_factory.mktemp("ppo") / "model"
    m.save(d)
    return m, d


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _edit_json(path: Path, **changes) -> None:
    meta = json.loads(path.read_text())
    for key, value in changes.items():
        *outer, last = key.split("__")
        obj = meta
        for k in outer:
            obj = obj[k]
        obj[last] = value
    path.write_text(json.dumps(meta))


def _states(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


@pytest.fixture
def no_build(monkeypatch):
    """Fail the test if the SB3 model is built."""

    def refuse(self, *a, **k):
        raise AssertionError("the SB3 model was built before the files were checked")

    monkeypatch.setattr(PPO, "_build", refuse)


# ------------------------------------------------------------------ 1. a model for another plant
def test_lqr_model_for_another_plant_is_refused(tmp_path):
    vehicle = gym.make("VehiclePath-v0")
    LQR(vehicle, R=0.1).fit().save(tmp_path / "vehicle")
    with pytest.raises(ValueError) as err:
        LQR.load(tmp_path / "vehicle", _pendulum())
    msg = str(err.value)
    assert str(tmp_path / "vehicle") in msg and "another plant" in msg
    assert "vehicle_path" in msg and "'name'" in msg and "u_high" in msg


def test_ppo_model_for_another_plant_is_refused(tmp_path, ppo_dir):
    # same spaces for the network (PPO's actions are rescaled to [-1, 1]), other input bound
    _, d = ppo_dir
    with pytest.raises(ValueError) as err:
        PPO.load(d, _pendulum(u_max=5.0))
    msg = str(err.value)
    assert str(d) in msg and "another plant" in msg and "u_low" in msg and "u_high" in msg


@pytest.mark.parametrize("method", ["lqr", "ppo"])
def test_other_constants_load_with_a_warning(method, lqr_dir, ppo_dir):
    cls, (m, d) = (LQR, lqr_dir) if method == "lqr" else (PPO, ppo_dir)
    heavier = _pendulum(masses=[2.0])
    with pytest.warns(PlantMismatchWarning, match=r"params"):
        loaded = cls.load(d, heavier)
    x = np.array([[0.1, -0.2], [0.3, 0.0]])
    np.testing.assert_array_equal(loaded.policy(x), m.policy(x))
    with warnings.catch_warnings():
        warnings.simplefilter("error", PlantMismatchWarning)
        cls.load(d, _pendulum())  # the same plant: no warning


@pytest.mark.parametrize("method", ["lqr", "ppo"])
def test_folders_without_a_signature_still_load(tmp_path, method, lqr_dir, ppo_dir):
    cls, (m, src) = (LQR, lqr_dir) if method == "lqr" else (PPO, ppo_dir)
    d = _copy(src, tmp_path / "old")
    meta_path = d / f"{method}.json"
    meta = json.loads(meta_path.read_text())
    del meta["plant"], meta["files"]
    meta_path.write_text(json.dumps(meta))
    loaded = cls.load(d, _pendulum())
    x = np.array([[0.1, -0.2]])
    np.testing.assert_array_equal(loaded.policy(x), m.policy(x))


# ------------------------------------------------------------------ 2. crafted settings and values
def test_ppo_crafted_net_arch_is_refused_before_anything_is_built(tmp_path, ppo_dir, no_build):
    d = _copy(ppo_dir[1], tmp_path / "wide")
    _edit_json(d / "ppo.json", hyperparameters__net_arch={"pi": [30000] * 3, "vf": [30000] * 3})
    with pytest.raises(ValueError, match=r"ppo\.pt: weights do not match the saved settings "
                                         r"\(net_arch"):
        PPO.load(d, _pendulum())
    _edit_json(d / "ppo.json", hyperparameters__net_arch=[10**9])
    with pytest.raises(ValueError, match=r"ppo\.json: field 'hyperparameters\.net_arch' must be"):
        PPO.load(d, _pendulum())


@pytest.mark.parametrize("field, value", [
    ("n_steps", 10**9), ("n_steps", 1), ("batch_size", 1), ("stats_window_size", 10**12),
    ("gamma", 1.5), ("learning_rate", -1.0),
])
def test_ppo_settings_out_of_range_are_refused_before_building(tmp_path, ppo_dir, no_build,
                                                                field, value):
    d = _copy(ppo_dir[1], tmp_path / "crafted")
    _edit_json(d / "ppo.json", **{f"hyperparameters__{field}": value})
    with pytest.raises(ValueError, match=rf"ppo\.json: field 'hyperparameters\.{field}' must be"):
        PPO.load(d, _pendulum())


@pytest.mark.parametrize("name", ["action_net.bias", "log_std"])
def test_ppo_non_finite_weights_are_refused(tmp_path, ppo_dir, name):
    d = _copy(ppo_dir[1], tmp_path / "nan")
    state = torch.load(d / "ppo.pt", weights_only=True)
    state[name][0] = float("nan") if name == "log_std" else float("inf")
    torch.save(state, d / "ppo.pt")
    with pytest.raises(ValueError, match=rf"ppo\.pt: tensors \['{name}'\] hold NaN or inf"):
        PPO.load(d, _pendulum())


def test_ppo_non_finite_optimizer_state_is_refused(tmp_path, pendulum):
    m = PPO(pendulum, seed=0, total_timesteps=200, n_steps=100, select_every=None)
    m.fit(quiet=True)
    m.save(tmp_path / "m")
    opt = torch.load(tmp_path / "m" / "ppo_optimizer.pt", weights_only=True)
    first = next(iter(opt["state"].values()))
    first["exp_avg"].view(-1)[0] = float("nan")
    torch.save(opt, tmp_path / "m" / "ppo_optimizer.pt")
    with pytest.raises(ValueError, match=r"ppo_optimizer\.pt: optimizer state exp_avg .* NaN"):
        PPO.load(tmp_path / "m", pendulum)


def _rewrite_npz(d: Path, **changes) -> None:
    with np.load(d / "lqr.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    (d / "lqr.npz").write_bytes(buf.getvalue())


def test_lqr_non_finite_and_misshapen_arrays_are_refused(tmp_path, lqr_dir, pendulum):
    m, src = lqr_dir
    d = _copy(src, tmp_path / "nan")
    K = m.K.copy()
    K[0, 0] = np.nan
    _rewrite_npz(d, K=K)
    with pytest.raises(ValueError, match=r"lqr\.npz: arrays \['K'\] hold NaN or inf"):
        LQR.load(d, pendulum)
    d2 = _copy(src, tmp_path / "big")
    _rewrite_npz(d2, K=np.zeros((300, 300)))
    with pytest.raises(ValueError, match=r"K has shape \(300, 300\), expected \(1, 2\)"):
        LQR.load(d2, pendulum)
    d3 = _copy(src, tmp_path / "negR")
    _rewrite_npz(d3, R=-np.eye(1))
    with pytest.raises(ValueError, match="R is not symmetric positive definite"):
        LQR.load(d3, pendulum)
    d4 = _copy(src, tmp_path / "extra")
    _rewrite_npz(d4, junk=np.zeros(3))
    with pytest.raises(ValueError, match=r"unexpected arrays \['junk'\]"):
        LQR.load(d4, pendulum)


# ------------------------------------------------------------------ 3. half-written folders
@pytest.mark.parametrize("method", ["lqr", "ppo"])
def test_interrupted_overwrite_leaves_the_old_folder(tmp_path, monkeypatch, method, pendulum):
    if method == "lqr":
        old, new = LQR(pendulum, R=0.01).fit(), LQR(pendulum, R=1.0, seed=1).fit()
    else:
        old, new = _ppo(pendulum, seed=0), _ppo(pendulum, seed=1)
    d = tmp_path / "model"
    old.save(d)
    before = _states(d)

    def interrupted(path, text):  # the JSON is written after the data file(s)
        raise KeyboardInterrupt

    with monkeypatch.context() as mp:
        mp.setattr(ni4c_learn.io, "atomic_write_text", interrupted)
        with pytest.raises(KeyboardInterrupt):
            new.save(d)
    assert _states(d) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]  # no temporary folder left
    loaded = type(old).load(d, pendulum)
    assert loaded.seed == old.seed
    x = np.array([[0.4, -0.3], [1.0, 2.0]])
    np.testing.assert_array_equal(loaded.policy(x), old.policy(x))
    new.save(d)  # a save that completes replaces the folder
    np.testing.assert_array_equal(type(old).load(d, pendulum).policy(x), new.policy(x))


@pytest.mark.parametrize("method", ["lqr", "ppo"])
def test_folder_mixing_two_saves_is_refused(tmp_path, method, pendulum):
    if method == "lqr":
        a, b, data = LQR(pendulum, R=0.01).fit(), LQR(pendulum, R=1.0).fit(), "lqr.npz"
    else:
        a, b, data = _ppo(pendulum, seed=0), _ppo(pendulum, seed=1), "ppo.pt"
    a.save(tmp_path / "a")
    b.save(tmp_path / "b")
    shutil.copy(tmp_path / "b" / data, tmp_path / "a" / data)
    with pytest.raises(ValueError, match=rf"{data} does not match the sha256 recorded in"):
        type(a).load(tmp_path / "a", pendulum)


def test_save_refuses_a_folder_holding_other_files(tmp_path, pendulum):
    d = tmp_path / "results"
    d.mkdir()
    (d / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match=r"holds files that are not part of this model"):
        LQR(pendulum, R=0.01).fit().save(d)
    assert (d / "notes.txt").read_text() == "keep me"


# ------------------------------------------------------------------ 4. ill-typed JSON fields
@pytest.mark.parametrize("field, value", [
    ("n_select", "many"), ("r_grid", "abc"), ("feedforward", "no"), ("seed", "x"),
    ("samples_used", [1]), ("learning_curves", [1, 2]), ("ff_index", "0"), ("horizon", None),
    ("format_version", "1"), ("plant", 3), ("files", {"lqr.npz": 7}), ("n_phase", 2),
])
def test_lqr_ill_typed_fields_name_the_file_and_field(tmp_path, lqr_dir, pendulum, field, value):
    d = _copy(lqr_dir[1], tmp_path / "bad")
    _edit_json(d / "lqr.json", **{field: value})
    with pytest.raises(ValueError) as err:
        LQR.load(d, pendulum)
    msg = str(err.value)
    assert str(d / "lqr.json") in msg and f"field '{field}' must be" in msg


@pytest.mark.parametrize("field, value", [
    ("seed", "zero"), ("seed", -1), ("total_timesteps", "x"), ("select_horizon", None),
    ("select_every", 1.5), ("learning_curves", []), ("hyperparameters", [1]),
    ("hyperparameters__gamma", "high"), ("hyperparameters__activation_fn", "sigmoid"),
    ("hyperparameters__use_sde", "yes"), ("hyperparameters__clip_range", True),
    ("env_kwargs", "n=1"), ("num_timesteps", -5), ("files", ["ppo.pt"]),
])
def test_ppo_ill_typed_fields_name_the_file_and_field(tmp_path, ppo_dir, pendulum, no_build,
                                                       field, value):
    d = _copy(ppo_dir[1], tmp_path / "bad")
    _edit_json(d / "ppo.json", **{field: value})
    with pytest.raises(ValueError) as err:
        PPO.load(d, pendulum)
    msg = str(err.value)
    assert str(d / "ppo.json") in msg and f"field '{field.replace('__', '.')}' must be" in msg


def test_ppo_unknown_hyperparameter_names_the_file(tmp_path, ppo_dir, pendulum, no_build):
    d = _copy(ppo_dir[1], tmp_path / "bad")
    _edit_json(d / "ppo.json", hyperparameters__policy_kwargs={"net_arch": [30000]})
    with pytest.raises(ValueError, match=r"ppo\.json: field 'hyperparameters' names unknown "
                                         r"hyper-parameters \['policy_kwargs'\]"):
        PPO.load(d, pendulum)


# ------------------------------------------------------------------ 5. the fit's temporary folders
def test_ppo_fit_without_log_dir_leaves_no_sb3_folder(tmp_path, monkeypatch, pendulum):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    m = PPO(pendulum, seed=0, total_timesteps=200, n_steps=100, select_every=None)
    m.fit(quiet=True)
    m.fit(total_timesteps=100)  # continued training, verbose 0 but not quiet
    assert m.samples_used == 300
    assert list(tmp.iterdir()) == []
    tb = tmp_path / "tb"
    m.fit(log_dir=str(tb), total_timesteps=100)  # a TensorBoard folder still gets its logs
    assert list(tb.rglob("events.out.tfevents*"))
    assert list(tmp.iterdir()) == []
