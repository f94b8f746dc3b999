"""Model files of the baselines load without running code, and bad files fail clearly.

Each payload test plants a pickle whose ``__reduce__`` creates a marker file (through
``os.system``) where a loader would meet it, checks that the payload is live (unpickling it on
purpose creates a control marker), then checks that loading raises a clear ValueError and that the
marker was not created.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shlex
import zipfile
from pathlib import Path

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.save_util import json_to_data

import ni4c_envs  # noqa: F401  (registers the ids)
import ni4c_learn.judge.linearize
from baselines import LQR, PPO
from baselines import lqr as lqr_module
from ni4c_learn.io import atomic_write_bytes, atomic_write_json

torch.set_num_threads(1)


class Payload:
    """Unpickling this runs ``touch marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = Path(marker)

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.fixture(scope="module")
def pendulum():
    return gym.make("NLinkPendulum-v0")


@pytest.fixture(scope="module")
def ppo_dir(tmp_path_factory, pendulum):
    m = PPO(pendulum, seed=0, total_timesteps=1000, select_every=None).fit(quiet=True)
    d = tmp_path_factory.mktemp("ppo") / "model"
    m.save(d)
    return m, d


@pytest.fixture(scope="module")
def lqr_dir(tmp_path_factory, pendulum):
    m = LQR(pendulum, R=0.01).fit()
    d = tmp_path_factory.mktemp("lqr") / "model"
    m.save(d)
    return m, d


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def _old_format(m: PPO, src: Path, dst: Path) -> Path:
    """An honest format-1 folder (the pre-change PPO.save: SB3's zip + JSON) for ``m``."""
    dst.mkdir(parents=True)
    buf = io.BytesIO()
    m.model.save(buf)
    atomic_write_bytes(dst / "ppo.zip", buf.getvalue())
    meta = json.loads((src / "ppo.json").read_text())
    meta["format_version"] = 1
    for k in ("observation_space", "action_space", "num_timesteps", "n_updates"):
        meta.pop(k)
    atomic_write_json(dst / "ppo.json", meta, sort_keys=False)
    return dst


# ---------------------------------------------------------------------------------------- PPO
def test_ppo_files_hold_no_pickled_objects(ppo_dir, pendulum):
    m, d = ppo_dir
    assert sorted(p.name for p in d.iterdir()) == ["ppo.json", "ppo.pt", "ppo_optimizer.pt"]
    state = torch.load(d / "ppo.pt", weights_only=True)
    assert set(state) == set(m.model.policy.state_dict())
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    meta = json.loads((d / "ppo.json").read_text())
    assert meta["format_version"] == 2
    obs = meta["observation_space"]
    assert obs["type"] == "Box" and obs["shape"] == [4] and obs["dtype"] == "float32"
    np.testing.assert_array_equal(obs["high"], pendulum.observation_space.high)
    assert meta["action_space"]["low"] == [-1.0, -1.0]  # PPO's rescaled actions
    assert meta["hyperparameters"] == m.hyperparameters


def test_ppo_loaded_model_acts_and_continues_training(ppo_dir, pendulum):
    m, d = ppo_dir
    loaded = PPO.load(d, pendulum)
    x = pendulum.unwrapped.system.sample(np.random.default_rng(0), 32, "roa")
    np.testing.assert_array_equal(loaded.policy(x), m.policy(x))
    assert loaded.hyperparameters == m.hyperparameters
    assert loaded.model.num_timesteps == m.model.num_timesteps == m.samples_used
    opt, opt0 = loaded.model.policy.optimizer.state_dict(), m.model.policy.optimizer.state_dict()
    assert opt["param_groups"] == opt0["param_groups"]
    for k, s in opt0["state"].items():
        for name, v in s.items():
            torch.testing.assert_close(opt["state"][k][name], v)
    loaded.fit(total_timesteps=1000, quiet=True)
    assert loaded.samples_used == 2 * m.samples_used
    assert loaded.model.num_timesteps == 2 * m.samples_used


def test_ppo_payload_in_weights_file_does_not_run(tmp_path, ppo_dir, pendulum):
    _, src = ppo_dir
    d = _copy(src, tmp_path / "evil")
    marker = tmp_path / "marker"
    torch.save({"w": Payload(marker)}, d / "ppo.pt")
    control = tmp_path / "control"
    torch.save({"w": Payload(control)}, tmp_path / "control.pt")
    torch.load(tmp_path / "control.pt", weights_only=False)  # the payload is live
    assert control.exists()
    with pytest.raises(ValueError, match=r"ppo\.pt.*weights_only=True"):
        PPO.load(d, pendulum)
    assert not marker.exists()
    # the same in the optimizer file
    d2 = _copy(src, tmp_path / "evil_opt")
    torch.save({"state": Payload(marker), "param_groups": []}, d2 / "ppo_optimizer.pt")
    with pytest.raises(ValueError, match="optimizer"):
        PPO.load(d2, pendulum)
    assert not marker.exists()


def test_ppo_payload_in_sb3_zip_data_is_refused(tmp_path, ppo_dir, pendulum):
    m, src = ppo_dir
    d = _old_format(m, src, tmp_path / "old")
    marker = tmp_path / "marker"
    # plant a cloudpickled payload as SB3 stores its objects (":serialized:" in the data entry)
    with zipfile.ZipFile(d / "ppo.zip") as z:
        entries = {name: z.read(name) for name in z.namelist()}

    def planted(target: Path) -> str:
        data = json.loads(entries["data"])
        data["policy_class"][":serialized:"] = base64.b64encode(
            cloudpickle.dumps(Payload(target))
        ).decode()
        return json.dumps(data)

    entries["data"] = planted(marker).encode()
    with zipfile.ZipFile(d / "ppo.zip", "w") as z:
        for name, blob in entries.items():
            z.writestr(name, blob)
    control = tmp_path / "control"
    json_to_data(planted(control))  # SB3's own reader of the data entry runs the payload
    assert control.exists()
    with pytest.raises(ValueError, match=r"trust_pickle=True"):
        PPO.load(d, pendulum)
    assert not marker.exists()


def test_ppo_trust_pickle_loads_honest_old_zip(tmp_path, ppo_dir, pendulum):
    m, src = ppo_dir
    d = _old_format(m, src, tmp_path / "old")
    with pytest.raises(ValueError, match=r"old-format.*trust_pickle=True"):
        PPO.load(d, pendulum)
    loaded = PPO.load(d, pendulum, trust_pickle=True)
    x = pendulum.unwrapped.system.sample(np.random.default_rng(1), 32, "roa")
    np.testing.assert_array_equal(loaded.policy(x), m.policy(x))
    assert loaded.samples_used == m.samples_used
    # saving it again gives the pickle-free format
    loaded.save(tmp_path / "resaved")
    again = PPO.load(tmp_path / "resaved", pendulum)
    np.testing.assert_array_equal(again.policy(x), m.policy(x))


@pytest.mark.parametrize("name", ["ppo.pt", "ppo.json", "ppo_optimizer.pt"])
def test_ppo_truncated_files_raise_value_error(tmp_path, ppo_dir, pendulum, name):
    _, src = ppo_dir
    d = _copy(src, tmp_path / "trunc")
    _truncate(d / name)
    with pytest.raises(ValueError, match=r"corrupt|cannot read"):
        PPO.load(d, pendulum)


def test_ppo_truncated_old_zip_and_missing_weights(tmp_path, ppo_dir, pendulum):
    m, src = ppo_dir
    d = _old_format(m, src, tmp_path / "old")
    _truncate(d / "ppo.zip")
    with pytest.raises(ValueError, match="cannot load the SB3 model"):
        PPO.load(d, pendulum, trust_pickle=True)
    d2 = _copy(src, tmp_path / "noweights")
    (d2 / "ppo.pt").unlink()
    with pytest.raises(ValueError, match="missing"):
        PPO.load(d2, pendulum)


def test_ppo_mismatched_weights_and_spaces(tmp_path, ppo_dir, pendulum):
    _, src = ppo_dir
    d = _copy(src, tmp_path / "shape")
    state = torch.load(d / "ppo.pt", weights_only=True)
    state["log_std"] = torch.zeros(5)
    torch.save(state, d / "ppo.pt")
    with pytest.raises(ValueError, match="do not match"):
        PPO.load(d, pendulum)
    d2 = _copy(src, tmp_path / "space")
    meta = json.loads((d2 / "ppo.json").read_text())
    meta["observation_space"]["high"][0] = 1.0
    (d2 / "ppo.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="observation space"):
        PPO.load(d2, pendulum)
    with pytest.raises(ValueError, match="dims"):
        PPO.load(src, gym.make("NLinkPendulum-v0", n=3))
    meta["format_version"] = 99
    (d2 / "ppo.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format_version"):
        PPO.load(d2, pendulum)


# ---------------------------------------------------------------------------------------- LQR
def test_lqr_payload_in_npz_does_not_run(tmp_path, lqr_dir, pendulum):
    _, src = lqr_dir
    d = _copy(src, tmp_path / "evil")
    marker = tmp_path / "marker"
    with np.load(d / "lqr.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["K"] = np.array([Payload(marker)], dtype=object)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    (d / "lqr.npz").write_bytes(buf.getvalue())
    control = tmp_path / "control"
    cbuf = io.BytesIO()
    np.savez(cbuf, K=np.array([Payload(control)], dtype=object))
    cbuf.seek(0)
    with np.load(cbuf, allow_pickle=True) as z:
        z["K"]  # the payload is live
    assert control.exists()
    with pytest.raises(ValueError, match=r"cannot read an LQR model.*pickle"):
        LQR.load(d, pendulum)
    assert not marker.exists()


@pytest.mark.parametrize("name", ["lqr.npz", "lqr.json"])
def test_lqr_truncated_files_raise_value_error(tmp_path, lqr_dir, pendulum, name):
    _, src = lqr_dir
    d = _copy(src, tmp_path / "trunc")
    _truncate(d / name)
    with pytest.raises(ValueError, match="cannot read an LQR model"):
        LQR.load(d, pendulum)


def test_lqr_round_trip_and_non_numeric_arrays(tmp_path, lqr_dir, pendulum):
    m, src = lqr_dir
    loaded = LQR.load(src, pendulum)
    np.testing.assert_array_equal(loaded.K, m.K)
    assert loaded.plant_samples == m.plant_samples
    d = _copy(src, tmp_path / "str")
    with np.load(d / "lqr.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["K"] = np.array(["a", "b"])
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    (d / "lqr.npz").write_bytes(buf.getvalue())
    with pytest.raises(ValueError, match="not real/complex"):
        LQR.load(d, pendulum)


def test_lqr_uses_the_project_linearisation():
    assert lqr_module.linearize is ni4c_learn.judge.linearize.linearize
