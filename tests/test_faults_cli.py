"""Faults of the console scripts: nonsense arguments, missing or foreign folders; each ends in one
line naming the argument or file and a non-zero exit, never a traceback or a silent result."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ni4c_envs  # noqa: F401  (registers the plants)
from baselines.lqr import LQR
from ni4c_envs import ControlEnv, ControlSystem
from ni4c_learn.judge.certify import certify_roa

ENV = "NLinkPendulum-v0"


def _one_line(err: str, *parts: str) -> str:
    """``err`` is a single line (no traceback) holding every one of ``parts``."""
    lines = err.strip().splitlines()
    assert "Traceback" not in err and len(lines) == 1, err
    for p in parts:
        assert p in lines[0], (p, lines[0])
    return lines[0]


# ------------------------------------------------------------------------------ ni4c-certify
@pytest.fixture(scope="module")
def lqr_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("lqr") / "m"
    LQR(gym.make(ENV, n=1)).fit().save(folder)
    return folder


def _certify(argv: list[str]) -> int:
    from ni4c_learn.judge.certify_cli import main

    try:
        return main(argv)
    except SystemExit as exc:  # argparse's usage errors
        return exc.code


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--n", "0"], "argument --n: expected an integer >= 1, got '0'"),
        (["--n", "-3"], "argument --n: expected an integer >= 1"),
        (["--beta", "0"], "argument --beta: expected a number in (0, 1)"),
        (["--beta", "1.5"], "argument --beta: expected a number in (0, 1)"),
        (["--gamma", "-0.5"], "argument --gamma: expected a finite number >= 0"),
        (["--gamma", "nan"], "argument --gamma: expected a finite number >= 0"),
        (["--gamma", "1000"], "gamma must be a finite decrease margin per second"),
        (["--mode", "grid", "--lipschitz", "0", "--grid-spacing", "0.1"],
         "argument --lipschitz: expected a finite number > 0"),
        (["--mode", "grid", "--lipschitz", "1", "--grid-spacing", "-0.1"],
         "argument --grid-spacing: expected a finite number > 0"),
        (["--seed", "-1"], "argument --seed: expected an integer >= 0"),
    ],
)
def test_certify_refuses_nonsense_numbers_and_writes_nothing(lqr_folder, tmp_path, capsys,
                                                             args, expected):
    out = tmp_path / "cert.json"
    rc = _certify(["--model", str(lqr_folder), "--method", "lqr", "--env", ENV, "--env-kwargs",
                   "n=1", "--out", str(out), *args])
    assert rc == 2 and not out.exists()
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert expected in err.strip().splitlines()[-1]


def _di_env() -> ControlEnv:
    return ControlEnv(ControlSystem(
        name="di", state_dim=2, action_dim=1, dt=0.01,
        f=lambda x, u: np.stack([x[:, 1], u[:, 0]], axis=1), u_low=[-1.0], u_high=[1.0],
        state_bounds=[[-1.0, -1.0], [1.0, 1.0]], train_region=[[-0.2, -0.2], [0.2, 0.2]],
        Q=[1.0, 1.0]))


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"n": 0}, r"n must be an integer >= 1, got 0"),
        ({"n": 2.5}, r"n must be an integer >= 1, got 2.5"),
        ({"n_search": 0}, r"n_search must be an integer >= 1"),
        ({"n_volume": -1}, r"n_volume must be an integer >= 1"),
        ({"restarts": 0}, r"restarts must be an integer >= 1"),
        ({"seed": -2}, r"seed must be an integer >= 0"),
        ({"beta": 0.0}, r"beta must lie in \(0, 1\)"),
        ({"gamma": -0.1}, r"gamma must be a finite decrease margin per second"),
        ({"gamma": float("nan")}, r"gamma must be"),
        ({"gamma": 100.0}, r"0 <= gamma < 1/dt = 100"),
        ({"mode": "grid", "lipschitz": 0.0, "grid_spacing": 0.1}, r"lipschitz must be a positive"),
        ({"mode": "grid", "lipschitz": 1.0, "grid_spacing": float("inf")}, r"grid_spacing must"),
        ({"c_max": -1.0}, r"c_max must be a positive finite number"),
    ],
)
def test_certify_roa_refuses_nonsense_arguments(kw, match):
    with pytest.raises(ValueError, match=match):
        certify_roa(_di_env(), lambda x: -x[:, :1] - x[:, 1:], **kw)


def test_certify_names_a_missing_folder_an_unknown_method_or_env(lqr_folder, tmp_path, capsys):
    base = ["--env-kwargs", "n=1", "--n", "100", "--out", str(tmp_path / "c.json")]
    missing = tmp_path / "nowhere"
    assert _certify(["--model", str(missing), "--method", "lqr", "--env", ENV, *base]) == 2
    _one_line(capsys.readouterr().err, f"--model {missing}: no such folder")
    assert _certify(["--model", str(lqr_folder), "--method", "nope", "--env", ENV, *base]) == 2
    _one_line(capsys.readouterr().err, "--method nope: unknown method 'nope'", "lqr")
    assert _certify(["--model", str(lqr_folder), "--method", "lqr", "--env", "Nope-v0",
                     *base]) == 2
    _one_line(capsys.readouterr().err, "--env Nope-v0", "NameNotFound")
    assert _certify(["--model", str(lqr_folder), "--method", "lqr", "--env", ENV,
                     "--env-kwargs", "n"]) == 2
    _one_line(capsys.readouterr().err, "--env-kwargs expects k=v, got 'n'")
    assert _certify(["--model", str(lqr_folder), "--method", "ni4c", "--env", ENV, *base]) == 2
    _one_line(capsys.readouterr().err, f"--model {lqr_folder}: cannot load a ni4c model")
    assert not (tmp_path / "c.json").exists()


@pytest.mark.parametrize(
    ("env", "kwargs", "plant"),
    [(ENV, ["n=2"], "'2-link pendulum'"),  # other dimensions: the loader would raise
     ("VehiclePath-v0", [], "'vehicle")],  # the same dimensions: it would certify silently
)
def test_certify_refuses_a_model_of_another_env(lqr_folder, tmp_path, capsys, env, kwargs,
                                                plant):
    out = tmp_path / "c.json"
    argv = ["--model", str(lqr_folder), "--method", "lqr", "--env", env, "--n", "100",
            "--out", str(out)] + (["--env-kwargs", *kwargs] if kwargs else [])
    assert _certify(argv) == 2 and not out.exists()
    _one_line(capsys.readouterr().err, f"--model {lqr_folder}: lqr.json records a model of "
              "'1-link pendulum'", plant)
