"""NI4C training: stabilisation, determinism, persistence, errors, logging, CLI, data sources."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_ni4c_plants import double_integrator, inverted_pendulum, tracking_integrator

from ni4c_learn import NI4C, TrainingDivergedError
from ni4c_learn.data import Dataset, collect
from ni4c_learn.judge.linearize import closed_loop_jacobian
from ni4c_learn.judge.roa import estimate_roa

torch.set_num_threads(1)
TINY = dict(n_train=1000, n_val=300, epochs=8, progress=False)


@pytest.fixture(scope="module")
def di_agent():
    env = double_integrator()
    return NI4C(env, seed=0).fit(**TINY)


def test_double_integrator_closed_loop_is_hurwitz(di_agent):
    env = di_agent.env
    J = closed_loop_jacobian(env, di_agent.policy)
    assert J.shape == (2, 2)
    assert np.linalg.eigvals(J).real.max() < 0
    # an untrained policy of the same architecture need not stabilise: the test is informative
    # the data's two queries per sample, the black-box linear design's 2 (nx + nu) and the
    # learned model's anchor f(x_eq, 0) (one sample: two queries)
    assert di_agent.samples_used == 2 * (1000 + 300) + di_agent.design.queries + 2 == 2608
    curves = di_agent.learning_curves
    stages = {"stage1/train_loss", "stage1/val_loss", "stage2/train_loss", "stage2/val_loss"}
    # the default's swing stage: its model ROA before it and every 25 steps, and its loss per
    # step (at most one per 25 samples; none if the seed law already scores 1 on the model)
    assert stages | {"swing/model_roa"} <= set(curves) <= stages | {"swing/model_roa",
                                                                    "swing/loss"}
    assert all(len(c) == 8 for k, c in curves.items() if k.startswith("stage"))
    run = di_agent.design_choice["swing_stage"]["steps_run"]
    assert len(curves.get("swing/loss", [])) == run <= 1000 // 25
    assert len(curves["swing/model_roa"]) == len(di_agent.design_choice["swing_stage"]["scores"])
    assert curves["stage1/val_loss"][-1] < curves["stage1/val_loss"][0]
    assert di_agent.fit_seconds > 0


def test_double_integrator_policy_reaches_origin(di_agent):
    res = estimate_roa(di_agent.env, di_agent.policy, n=100, seed=0, horizon=20.0, region="train")
    assert res.fraction > 0.9


def test_same_seed_same_weights_and_save_load_round_trip(di_agent, tmp_path):
    env = di_agent.env
    other = NI4C(env, seed=0).fit(**TINY)
    for (k, a), b in zip(
        di_agent.model.state_dict().items(), other.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), k
    different = NI4C(env, seed=1).fit(n_train=200, n_val=50, epochs=1, progress=False)
    # the identified input effect depends on the seed (the policy's learned part may be zeroed
    # by the final comparison with its seed, under either seed)
    assert not torch.equal(different.model.g.h.out.weight, other.model.g.h.out.weight)

    di_agent.save(tmp_path / "m")
    loaded = NI4C.load(tmp_path / "m", env)
    x = np.random.default_rng(0).uniform(-3, 3, (500, 2))
    assert np.array_equal(loaded.policy(x), di_agent.policy(x))
    assert loaded.samples_used == di_agent.samples_used
    assert loaded.learning_curves == di_agent.learning_curves
    cfg = json.loads((tmp_path / "m" / "config.json").read_text())
    assert cfg["fit"]["options"]["epochs"] == 8 and cfg["method"] == "ni4c"


def test_load_rejects_corrupt_and_mismatched_files(di_agent, tmp_path):
    di_agent.save(tmp_path / "m")
    with pytest.raises(ValueError, match="different system"):
        NI4C.load(tmp_path / "m", inverted_pendulum())
    (tmp_path / "m" / "model.pt").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not the ones config.json was written with"):
        NI4C.load(tmp_path / "m", di_agent.env)  # the config names the weights' sha256
    di_agent.save(tmp_path / "m")
    (tmp_path / "m" / "config.json").write_text("{broken")
    with pytest.raises(ValueError, match="corrupt NI4C config"):
        NI4C.load(tmp_path / "m", di_agent.env)
    # weights of a different architecture, in a file that names no hash (an older format)
    di_agent.save(tmp_path / "m")
    meta = json.loads((tmp_path / "m" / "config.json").read_text())
    del meta["files"]
    (tmp_path / "m" / "config.json").write_text(json.dumps(meta))
    NI4C(di_agent.env, seed=0, hidden=8).save(tmp_path / "small")
    (tmp_path / "m" / "model.pt").write_bytes((tmp_path / "small" / "model.pt").read_bytes())
    with pytest.raises(ValueError, match="hidden=64, but the weights have hidden 8"):
        NI4C.load(tmp_path / "m", di_agent.env)
    (tmp_path / "m" / "model.pt").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="corrupt or unreadable weights"):
        NI4C.load(tmp_path / "m", di_agent.env)
    # a pickled non-tensor object is refused by weights_only loading
    import pickle

    (tmp_path / "m" / "model.pt").write_bytes(pickle.dumps({"a": object}))
    with pytest.raises(ValueError):
        NI4C.load(tmp_path / "m", di_agent.env)


def test_nan_loss_names_stage_and_epoch_and_keeps_checkpoint(tmp_path):
    env = double_integrator()
    data = collect(env, 300, seed=0)
    val = collect(env, 100, seed=1)
    agent = NI4C(env, seed=0)

    def poisoned(r, w):  # the training step itself diverges in stage 2
        return (w * (r * r).sum(-1)).mean() * float("nan")

    with pytest.raises(TrainingDivergedError, match=r"stage2.*epoch 1/2"):
        agent.fit(dataset=data, val_dataset=val, epochs=2, checkpoint_dir=str(tmp_path),
                  quiet=True, stage2_loss=poisoned)
    assert (tmp_path / "stage1_best.pt").exists()
    state = torch.load(tmp_path / "stage1_best.pt", weights_only=True)
    assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())


def test_tensorboard_tags(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    env = double_integrator()
    NI4C(env, seed=0).fit(n_train=200, n_val=50, epochs=2, progress=False, log_dir=str(tmp_path))
    acc = EventAccumulator(str(tmp_path))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {
        "stage1/train_loss",
        "stage1/val_loss",
        "stage2/train_loss",
        "stage2/val_loss",
        "lr",
    } <= tags
    assert len(acc.Scalars("lr")) == 4
    assert any(p.is_dir() for p in tmp_path.iterdir())  # hparams run


def test_dataset_save_load_and_transitions_source(tmp_path):
    env = inverted_pendulum()
    d = collect(env, 400, seed=0, source="transitions", meta={"env_id": "custom"})
    assert d.meta["queries"] == 0 and d.meta["env_steps"] == 4 * 400
    exact = env.unwrapped.system.dynamics(d.x, d.u)
    rel = np.abs(d.fu - exact).max(axis=0) / np.abs(exact).max(axis=0)
    assert np.all(rel < 0.01)  # second-order estimator, dt = 0.01
    path = d.save(tmp_path / "train")
    back = Dataset.load(path)
    assert np.array_equal(back.x, d.x) and np.array_equal(back.f0, d.f0)
    assert back.meta["env_id"] == "custom" and back.meta["n"] == len(d)
    (tmp_path / "bad.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a valid"):
        Dataset.load(tmp_path / "bad.npz")
    agent = NI4C(env, seed=0, data="transitions", obs_noise=1e-4)
    agent.fit(n_train=300, n_val=100, epochs=2, progress=False)
    # env steps, not queries (the learned model's anchor f(x_eq, 0) is one more sample)
    assert agent.samples_used == 4 * 400 + agent.design.queries + 4
    assert agent.design.queries == 2 * 2 * (2 + 1)  # two held-input steps per FD point
    assert agent.policy(np.zeros((1, 2))).shape == (1, 1)


def test_cli_smoke(tmp_path, capsys):
    import ni4c_envs
    from ni4c_learn.cli import main

    env_id = ni4c_envs.ENV_IDS[0]
    out = tmp_path / "run"
    argv = [
        "--env",
        env_id,
        "--env-kwargs",
        "n=2",
        "--epochs",
        "1",
        "--n-train",
        "200",
        "--n-val",
        "50",
        "--seed",
        "3",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert str(out / "model") in text and "tensorboard" in text
    for rel in (
        "model/model.pt",
        "model/config.json",
        "config.json",
        "dataset/train.npz",
        "dataset/val.json",
        "checkpoints/stage1_done.pt",
    ):
        assert (out / rel).exists(), rel
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["env_kwargs"] == {"n": 2} and cfg["seed"] == 3 and cfg["options"]["epochs"] == 1
    assert main(argv + ["--resume"]) == 0
    assert "resumed stage 1" in capsys.readouterr().out


def _cli_argv(out, *extra):
    return ["--env", "NLinkPendulum-v0", "--env-kwargs", "n=2", "--epochs", "2", "--n-train",
            "200", "--n-val", "50", "--seed", "3", "--out", str(out), *extra]


def test_cli_resume_equals_an_uninterrupted_run_and_keeps_counts_and_curves(tmp_path, capsys):
    from ni4c_learn.cli import main

    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(_cli_argv(full)) == 0
    assert main(_cli_argv(cut)) == 0
    # the interrupted run: stage 1 had finished, stage 2 and the model are lost
    import shutil

    shutil.rmtree(cut / "model")
    (cut / "checkpoints" / "stage2_best.pt").unlink()
    capsys.readouterr()
    assert main(_cli_argv(cut, "--resume")) == 0
    text = capsys.readouterr().out
    assert "resumed stage 1" in text
    a = torch.load(full / "model" / "model.pt", weights_only=True)
    b = torch.load(cut / "model" / "model.pt", weights_only=True)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    ma, mb = (json.loads((d / "model" / "config.json").read_text()) for d in (full, cut))
    # data, the linear design's 2 (nx + nu) and the learned model's anchor f(x_eq, 0)
    assert mb["samples_used"] == ma["samples_used"] == 2 * (200 + 50) + 2 * (4 + 2) + 2
    assert mb["fitted"]["gain_r"] == ma["fitted"]["gain_r"]  # the choice made in stage 1 kept
    assert mb["learning_curves"] == ma["learning_curves"]
    assert f"samples used {ma['samples_used']}" in text


def test_cli_ctrl_c_keeps_the_dataset_and_exits_130(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    argv = _cli_argv(out, "--preset", "paper")
    argv[argv.index("--epochs") + 1] = "300"  # minutes of stage 1: still running at the signal
    proc = subprocess.Popen([sys.executable, "-m", "ni4c_learn.cli", *argv], cwd=root, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        # wait for the event (the run's config written: its data are saved, stage 1 starts),
        # or for the run to end; the generous limit only stops a hung run
        limit = time.monotonic() + 900
        while not (out / "config.json").exists() and proc.poll() is None:
            assert time.monotonic() < limit, "ni4c-train wrote no config.json in 900 s"
            time.sleep(0.05)
        assert proc.poll() is None, "ni4c-train ended before its stage 1"
        time.sleep(1.0)  # inside stage 1 (minutes of it at 300 epochs)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err
    assert (out / "dataset" / "train.npz").exists() and (out / "dataset" / "val.npz").exists()
    assert not (out / "model" / "model.pt").exists()


def test_cli_resume_refuses_other_settings_and_usage_errors_make_no_folders(tmp_path, capsys):
    from ni4c_learn.cli import main

    out = tmp_path / "run"
    assert main(_cli_argv(out, "--set", "weighting='none'")) == 0
    capsys.readouterr()
    assert main(_cli_argv(out, "--resume")) == 2  # without the --set: other options
    err = capsys.readouterr().err
    assert "cannot resume" in err and "options" in err
    argv = _cli_argv(out, "--resume", "--set", "weighting='none'")
    argv[argv.index("--seed") + 1] = "4"
    assert main(argv) == 2
    assert "seed: saved 3, requested 4" in capsys.readouterr().err
    bad = tmp_path / "bad"
    assert main(_cli_argv(bad, "--set", "no_such_option=1")) == 2
    assert "no_such_option" in capsys.readouterr().err and not bad.exists()
    with pytest.raises(SystemExit):
        main(_cli_argv(bad, "--seed=-1"))
    assert not bad.exists()


def test_fit_iterative_with_pluggable_roa():
    env = double_integrator()
    calls = []

    def roa_fn(env_, policy, n, seed, horizon, **kw):
        calls.append(n)
        return estimate_roa(env_, policy, n=n, seed=seed, horizon=horizon, region="train")

    agent = NI4C(env, seed=0)
    hist = agent.fit_iterative(
        rounds=2, n_per_round=300, n_val=100, epochs=3, roa_fn=roa_fn, roa_n=50, roa_horizon=5.0,
        quiet=True,
    )
    assert len(hist) == 2 and calls == [50, 50]
    assert hist[1]["n_samples"] == 600 and hist[0]["n_samples"] == 300
    assert all(0.0 <= h["roa_fraction"] <= 1.0 for h in hist)
    assert agent.samples_used > hist[0]["samples_used"]
    assert hist[0]["roa_steps"] > 0  # the ROA simulations count as samples spent learning
    assert len(agent.val_dataset) == 200  # validation grows with the data (100 per round)
    assert agent.config.stages.epochs == NI4C(env).config.stages.epochs != 3  # that fit's only


def test_fit_iterative_can_judge_its_rounds_on_the_learned_model():
    from test_design_search import _linear_env

    env = _linear_env(roa_region=[[-4, -4], [4, 4]])
    agent = NI4C(env, seed=0, swing_steps=0, safety_filter=0.0, select_starts=20,
                 select_horizon=2.0)
    hist = agent.fit_iterative(rounds=2, n_per_round=300, n_val=100, epochs=8, roa_fn="model",
                               roa_n=40, roa_horizon=10.0, quiet=True)
    # no plant steps: only the data's queries are spent (the design's and the anchor's too)
    assert [h["roa_steps"] for h in hist] == [0, 0]
    assert agent.samples_used == 2 * (600 + 200) + agent.design.queries + 2 * 2
    # the check is the ROA rule on the model as it stands: the same starts, the same verdict
    from ni4c_learn.algorithm2 import model_check
    from ni4c_learn.learned_plant import SETTLE, LearnedPlant

    plant = LearnedPlant(agent.model, agent.system)
    again = model_check(plant)(env, agent.policy, n=40, seed=agent.seed + 1, horizon=10.0)
    assert 0.0 < again.fraction == hist[1]["roa_fraction"] == plant.roa(
        agent.policy, 40, 10.0, agent.seed + 1, settle=SETTLE)
    with pytest.raises(ValueError, match="roa_fn must be a callable, 'model' or None"):
        agent.fit_iterative(rounds=1, roa_fn="plant")


def test_algorithm2_data_follow_the_roa_outside_the_training_box():
    env = double_integrator()
    sys_ = env.unwrapped.system
    agent = NI4C(env, seed=0)

    def everything_converges(env_, policy, n, seed, horizon, **kw):  # a stand-in ROA answer
        return estimate_roa(env_, lambda x: np.zeros((len(x), 1)), n=n, seed=seed,
                            horizon=0.01, region="roa", v_threshold=1e9)

    agent.fit_iterative(rounds=2, n_per_round=400, n_val=100, epochs=1, initial_scale=1.0,
                        roa_fn=everything_converges, roa_n=400, quiet=True)
    x = agent.dataset.x
    outside = ~((x >= sys_.train_region[0]) & (x <= sys_.train_region[1])).all(axis=1)
    assert outside.mean() > 0.2  # round 2 samples around ROA-box starts, beyond the train box
    assert sys_.in_bounds(x).all()  # but never outside X


def test_roa_box_fraction_draws_that_share_of_the_data_from_the_roa_box():
    env = double_integrator()
    sys_ = env.unwrapped.system
    train, roa = np.asarray(sys_.train_region), np.asarray(sys_.region("roa"))
    agent = NI4C(env, seed=0, roa_box_fraction=0.5, near_eq_fraction=0.2, x_box_fraction=0.0)
    data = agent.collect_data(4000, seed=3)
    inside_train = ((data.x >= train[0]) & (data.x <= train[1])).all(axis=1)
    inside_roa = ((data.x >= roa[0]) & (data.x <= roa[1])).all(axis=1)
    assert inside_roa.all() and data.meta["roa_box_fraction"] == 0.5
    # half the states are uniform in the ROA box, so a share of them falls outside the train box
    roa_volume_share = np.prod((train[1] - train[0]) / (roa[1] - roa[0]))
    expected_outside = 0.5 * (1.0 - roa_volume_share)
    assert abs((~inside_train).mean() - expected_outside) < 0.03
    base = NI4C(env, seed=0, near_eq_fraction=0.2, roa_box_fraction=0.0,
                x_box_fraction=0.0).collect_data(4000, seed=3)
    assert ((base.x >= train[0]) & (base.x <= train[1])).all()
    with pytest.raises(ValueError, match="roa_box_fraction"):
        NI4C(env, roa_box_fraction=0.9, near_eq_fraction=0.2)


def test_mc_dropout_samples_and_failure_probability():
    env = tracking_integrator()
    # the paper's policy network (the default's learned part may be zeroed, leaving nothing
    # for dropout to vary)
    agent = NI4C(env, seed=0, preset="paper", dropout=0.2).fit(n_train=300, n_val=100, epochs=3,
                                                                progress=False)
    x = np.random.default_rng(0).uniform(-1, 1, (7, 2))
    s = agent.policy_samples(x, n_mc=20)
    assert s.shape == (20, 7, 1)
    assert s.std(axis=0).max() > 0  # samples differ
    assert np.all(s >= -2.0) and np.all(s <= 2.0)
    assert np.array_equal(s, agent.policy_samples(x, n_mc=20))  # seeded
    p = agent.failure_probability(x, n_mc=10, horizon=2.0)
    assert p.shape == (7,) and np.all((p >= 0) & (p <= 1))
    far = np.array([[4.9, 0.0]])  # e' = 0.5 e + u with |u| <= 2 cannot recover from 4.9
    assert agent.failure_probability(far, n_mc=5, horizon=3.0)[0] == 1.0
    with pytest.raises(ValueError, match="dropout"):
        NI4C(env, seed=0).policy_samples(x)


def test_fit_restores_thread_and_subnormal_settings(di_agent):
    from ni4c_learn.training import denormals_flushed

    # fit trains on 1 thread with subnormals flushed (speed) and must leave the process as it
    # found it: 2 threads and flushing on before, so a fit that reset either would fail here
    assert not denormals_flushed()
    torch.set_flush_denormal(True)
    torch.set_num_threads(2)
    try:
        NI4C(di_agent.env, seed=0).fit(n_train=64, n_val=32, epochs=1, progress=False)
        assert denormals_flushed()
        assert torch.get_num_threads() == 2
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(1)
    NI4C(di_agent.env, seed=0).fit(n_train=64, n_val=32, epochs=1, progress=False)
    assert not denormals_flushed()


def test_plant_without_alpha_gets_one_from_the_black_box_design_and_keeps_it(tmp_path):
    from ni4c_envs import ControlEnv, ControlSystem

    def pendulum(x, u):
        return np.stack([x[:, 1], 9.81 * np.sin(x[:, 0]) - 0.1 * x[:, 1] + u[:, 0]], axis=1)

    system = ControlSystem(
        name="no-alpha", state_dim=2, action_dim=1, dt=0.01, f=pendulum, u_low=[-5.0],
        u_high=[5.0], state_bounds=[[-np.pi, -8.0], [np.pi, 8.0]], angle_indices=(0,),
        train_region=[[-1.0, -2.0], [1.0, 2.0]], roa_region=[[-2.0, -4.0], [2.0, 4.0]],
        Q=np.diag([1.0, 0.1]),
    )
    assert system.alpha is None
    env = ControlEnv(system)
    agent = NI4C(env, seed=0, preset="near-eq").fit(n_train=200, n_val=50, epochs=1, quiet=True)
    alpha = agent.fitted_.alpha
    assert alpha is not None and alpha > 0 and agent.model.fs.alpha == alpha
    # the linearisation's queries are counted: 2 (nx + nu) beyond the data's 2 per sample
    assert agent.samples_used == 2 * (200 + 50) + 2 * (2 + 1)
    agent.save(tmp_path / "m")
    assert NI4C.load(tmp_path / "m", env).model.fs.alpha == alpha
    # a given alpha is used as is, no queries spent on a design
    fixed = NI4C(env, seed=0, alpha=0.3, preset="near-eq").fit(n_train=200, n_val=50, epochs=1,
                                                                quiet=True)
    assert fixed.model.fs.alpha == 0.3 and fixed.samples_used == 2 * (200 + 50)


def test_policy_is_finite_and_bounded_for_huge_inputs(di_agent):
    sys_ = di_agent.env.unwrapped.system
    x = np.array([[1e30, -1e30], [1e300, 3.0], [-1e12, 1e15]])
    u = di_agent.policy(x)
    assert np.all(np.isfinite(u))
    assert np.all((u >= sys_.u_low) & (u <= sys_.u_high))
    with pytest.raises(ValueError, match="NaN or inf"):
        di_agent.policy(np.array([[np.inf, 0.0]]))


def test_load_warns_when_the_plant_constants_or_dt_changed(di_agent, tmp_path):
    import dataclasses

    from ni4c_envs import ControlEnv
    from ni4c_learn.persist import PlantMismatchWarning

    di_agent.save(tmp_path / "m")
    sys_ = di_agent.env.unwrapped.system
    slower = ControlEnv(dataclasses.replace(sys_, dt=0.02))
    with pytest.warns(PlantMismatchWarning, match="dt"):
        NI4C.load(tmp_path / "m", slower)
    heavier = ControlEnv(dataclasses.replace(sys_, params={**sys_.params, "mass": 2.0}))
    with pytest.warns(PlantMismatchWarning, match="params"):
        NI4C.load(tmp_path / "m", heavier)
    wider = ControlEnv(dataclasses.replace(sys_, u_low=sys_.u_low * 2, u_high=sys_.u_high * 2))
    with pytest.raises(ValueError, match="different system"):
        NI4C.load(tmp_path / "m", wider)


def test_refit_of_a_loaded_agent_leaves_the_original_run_alone(tmp_path):
    env = double_integrator()
    run, ckpt = tmp_path / "tb", tmp_path / "ckpt"
    agent = NI4C(env, seed=0).fit(n_train=200, n_val=50, epochs=2, quiet=True, log_dir=run,
                                  checkpoint_dir=ckpt)
    agent.save(tmp_path / "m")
    before = {p: p.stat().st_mtime_ns for p in [*run.rglob("*"), *ckpt.rglob("*")]}
    loaded = NI4C.load(tmp_path / "m", env)
    loaded.fit(n_train=200, n_val=50, epochs=1, quiet=True)
    after = {p: p.stat().st_mtime_ns for p in [*run.rglob("*"), *ckpt.rglob("*")]}
    assert after == before  # run-time folders are fit() arguments, never restored
    # curves continue after the loaded ones instead of restarting at step 0
    assert len(loaded.learning_curves["stage1/val_loss"]) == 3
    assert loaded.config.stages.epochs == NI4C(env).config.stages.epochs != 1  # that fit's only
