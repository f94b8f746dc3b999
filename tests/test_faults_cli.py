"""Faults of the console scripts: nonsense arguments, missing or foreign folders, and run folders
that were damaged, replaced or crafted before ``ni4c-train --resume``; each ends in one line
naming the argument or file and a non-zero exit, never a traceback or a silent result."""

from __future__ import annotations

import json
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch

import ni4c_envs  # noqa: F401  (registers the plants)
from baselines.lqr import LQR
from ni4c_envs import ControlEnv, ControlSystem
from ni4c_learn.data import Dataset, collect, env_meta
from ni4c_learn.judge.certify import certify_roa

torch.set_num_threads(1)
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


# ---------------------------------------------------------------------- ni4c-train --resume
def _train_argv(out, *extra) -> list[str]:
    return ["--env", ENV, "--env-kwargs", "n=1", "--n-train", "200", "--n-val", "50",
            "--epochs", "1", "--seed", "0", "--out", str(out), *extra]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from ni4c_learn.cli import main

    out = tmp_path_factory.mktemp("train") / "run"
    assert main(_train_argv(out, "--no-progress")) == 0
    return out


def _write_json(path, obj) -> None:
    path.write_text(json.dumps(obj))


def _edit_json(path, **changes) -> None:
    _write_json(path, {**json.loads(path.read_text()), **changes})


def _replace_weights(out, state) -> None:
    """The stage-1 checkpoint swapped for ``state`` (a state dict, or raw bytes), its recorded
    sha256 made to match (a crafted folder)."""
    import hashlib

    marker = out / "checkpoints" / "stage1_done.pt"
    if isinstance(state, bytes):
        marker.write_bytes(state)
    else:
        torch.save(state, marker)
    _edit_json(marker.with_suffix(".json"),
               weights_sha256=hashlib.sha256(marker.read_bytes()).hexdigest())


def _foreign_dataset(out, env_id, kwargs, keep_meta):
    """train.npz replaced by a dataset of ``env_id``; with ``keep_meta`` its .json stays."""
    train = out / "dataset" / "train.npz"
    meta = json.loads(train.with_suffix(".json").read_text())
    env = gym.make(env_id, **kwargs)
    ds = collect(env, 200, seed=0, meta=env_meta(env, env.unwrapped.system))
    ds.save(train)
    if keep_meta:
        _write_json(train.with_suffix(".json"), meta)


def _scaled(out, factor=1000.0):
    train = out / "dataset" / "train.npz"
    ds = Dataset.load(train)
    Dataset(ds.x, ds.u, ds.fu * factor, ds.f0 * factor, ds.meta).save(train)


TAMPER = {
    "config-not-json": (lambda o: (o / "config.json").write_text("{not json"),
                        ["config.json: the run's configuration is not readable JSON"]),
    "config-a-list": (lambda o: _write_json(o / "config.json", [1, 2]),
                      ["config.json: expected a JSON object with a 'resolved' object"]),
    "config-resolved-a-string": (lambda o: _edit_json(o / "config.json", resolved="x"),
                                 ["expected a JSON object with a 'resolved' object"]),
    "config-without-dataset-record": (lambda o: _edit_json(o / "config.json", dataset=None),
                                      ["config.json: holds no record of the dataset"]),
    "config-record-wrong-type": (lambda o: _edit_json(o / "config.json", dataset={"train": 5}),
                                 ["train.npz: the run's config.json holds no record"]),
    "npz-not-a-zip": (lambda o: (o / "dataset" / "train.npz").write_bytes(b"junk"),
                      ["train.npz: not a readable dataset"]),
    "meta-not-json": (lambda o: (o / "dataset" / "val.json").write_text("{"),
                      ["val.npz: not a readable dataset", "corrupt dataset metadata"]),
    "dataset-of-another-env": (lambda o: _foreign_dataset(o, "VehiclePath-v0", {}, False),
                               ["train.json: a dataset of the plant", "VehiclePath-v0",
                                "expected this run's", "NLinkPendulum-v0"]),
    "dataset-of-other-dims": (lambda o: _foreign_dataset(o, ENV, {"n": 2}, True),
                              ["train.npz: x of shape (200, 4) and u of shape (200, 2), "
                               "expected (N, 2) and (N, 1) for 1-link pendulum"]),
    "dataset-scaled-x1000": (_scaled, ["train.npz: differs from the dataset this run wrote",
                                       "changed or replaced"]),
    "dataset-meta-edited": (lambda o: _edit_json(o / "dataset" / "val.json", queries="many"),
                            ["val.json: differs from the dataset metadata this run wrote"]),
    "weights-of-another-shape": (lambda o: _replace_weights(o, {"w": torch.zeros(3, 3)}),
                                 ["stage1_done.pt: the stage-1 weights do not fit this run's "
                                  "model (RuntimeError"]),
    "weights-not-a-checkpoint": (lambda o: _replace_weights(o, b"junk"),
                                 ["stage1_done.pt: not a readable stage-1 checkpoint"]),
    "weights-replaced": (lambda o: torch.save({"w": torch.zeros(1)},
                                              o / "checkpoints" / "stage1_done.pt"),
                         ["stage1_done.pt: differs from the stage-1 weights this run saved"]),
    "record-not-json": (lambda o: (o / "checkpoints" / "stage1_done.json").write_text("]"),
                        ["stage1_done.json: the stage-1 record is not readable JSON"]),
    "record-gain-a-string": (lambda o: _edit_json(o / "checkpoints" / "stage1_done.json",
                                                  gain_r="big"),
                             ["stage1_done.json: gain_r must be a number, got 'big'"]),
    "record-curves-a-list": (lambda o: _edit_json(o / "checkpoints" / "stage1_done.json",
                                                  learning_curves=[1]),
                             ["stage1_done.json: learning_curves must be an object"]),
}


@pytest.mark.parametrize("case", sorted(TAMPER))
def test_resume_refuses_a_damaged_foreign_or_crafted_run_folder(run, tmp_path, capsys, case):
    from ni4c_learn.cli import main

    out = tmp_path / "run"
    shutil.copytree(run, out)
    tamper, parts = TAMPER[case]
    tamper(out)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert main(_train_argv(out, "--resume", "--no-progress")) == 2
    _one_line(capsys.readouterr().err, f"ni4c-train: cannot resume {out}: ", *parts,
              "use another --out or drop --resume")
    after = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    assert after == before  # a refused resume writes nothing


def test_the_run_records_its_dataset_and_stage1_weights(run):
    import hashlib

    cfg = json.loads((run / "config.json").read_text())
    for name, n in (("train", 200), ("val", 50)):
        rec = cfg["dataset"][name]
        path = run / "dataset" / f"{name}.npz"
        assert rec["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        assert rec["n"] == n and (rec["state_dim"], rec["action_dim"]) == (2, 1)
        assert rec["plant"] == {"env_id": ENV, "env_kwargs": {"n": 1},
                                "system": "1-link pendulum"}
    rec = json.loads((run / "checkpoints" / "stage1_done.json").read_text())
    weights = (run / "checkpoints" / "stage1_done.pt").read_bytes()
    assert rec["weights_sha256"] == hashlib.sha256(weights).hexdigest()


def test_train_refuses_an_out_that_is_a_file(tmp_path, capsys):
    from ni4c_learn.cli import main

    f = tmp_path / "notes.txt"
    f.write_text("mine")
    for extra in ([], ["--resume"]):
        assert main(_train_argv(f, *extra)) == 2
        _one_line(capsys.readouterr().err, f"--out {f}: is a file, expected a folder")
    assert f.read_text() == "mine"
    inside = f / "run"  # a folder below a file
    assert main(_train_argv(inside)) == 2
    _one_line(capsys.readouterr().err, f"--out {inside}: cannot make the run's folders")
