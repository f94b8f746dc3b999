"""LQR and PPO baselines through the shared method interface."""

from __future__ import annotations

import ast
import builtins
import inspect
import io
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg
import torch
from stable_baselines3.common.callbacks import BaseCallback

import ni4c_envs  # noqa: F401  (registers the ids)
from baselines import LQR, PPO, get_method
from baselines.callbacks import ROACheckpoint
from baselines.ppo import PPO_DEFAULTS, RegionReset, ppo_settings
from ni4c_envs import ControlEnv, ControlSystem
from ni4c_learn.judge.linearize import linearize
from ni4c_learn.judge.roa import estimate_roa

torch.set_num_threads(1)

# issue 2 / settings.md: the 2-link upright linearisation
DW_DTHETA = np.array([[39.24, -19.62], [-39.24, 39.24]])
DW_DU = np.array([[4.0, -4.0], [-4.0, 8.0]])


def _known_2link() -> tuple[np.ndarray, np.ndarray]:
    A = np.zeros((4, 4))
    A[:2, 2:] = np.eye(2)
    A[2:, :2] = DW_DTHETA
    B = np.zeros((4, 2))
    B[2:] = DW_DU
    return A, B


@pytest.fixture(scope="module")
def pendulum():
    return gym.make("NLinkPendulum-v0")


@pytest.fixture(scope="module")
def fitted_lqr(pendulum):
    return LQR(pendulum, seed=0, r_grid=[1e-3, 1e-1], n_select=100, horizon=5.0).fit()


# ---------------------------------------------------------------------------------------- LQR
def test_finite_differences_match_known_linearisation(pendulum):
    base = pendulum.unwrapped
    q0 = base.query_count
    A, B, n_q = linearize(base.f, base.system.x_eq, base.system.u_eq)
    A_true, B_true = _known_2link()
    np.testing.assert_allclose(A, A_true, atol=1e-6)
    np.testing.assert_allclose(B, B_true, atol=1e-6)
    assert n_q == 2 * (4 + 2) and base.query_count - q0 == n_q


def test_lqr_gain_equals_care_solution(fitted_lqr):
    m = fitted_lqr
    A_true, B_true = _known_2link()
    np.testing.assert_allclose(m.A, A_true, atol=1e-6)
    np.testing.assert_allclose(m.B, B_true, atol=1e-6)
    assert m.samples_used == 12
    Q = m.system.Q
    P = scipy.linalg.solve_continuous_are(A_true, B_true, Q, m.R)
    K = np.linalg.solve(m.R, B_true.T @ P)
    np.testing.assert_allclose(m.K, K, rtol=1e-5, atol=1e-6)
    # closed loop Hurwitz, eigenvalues are those of A - BK
    assert np.all(np.real(m.eigenvalues) < 0)
    np.testing.assert_allclose(
        np.sort_complex(m.eigenvalues), np.sort_complex(np.linalg.eigvals(A_true - B_true @ K)),
        rtol=1e-6,
    )


def test_lqr_choice_of_r_is_best_roa(fitted_lqr):
    m = fitted_lqr
    rs, roas = m.learning_curves["select/r"], m.learning_curves["select/roa"]
    assert rs == [1e-3, 1e-1] and len(roas) == 2
    best = rs[int(np.argmax(roas))]
    np.testing.assert_allclose(m.R, best * np.eye(2))
    assert m.tuning_steps > 0 and m.fit_seconds > 0
    # the choice is reproduced by an independent ROA run on the selection sample
    again = LQR(m.env, R=best).fit()
    res = estimate_roa(
        m.env, again.policy, n=100, seed=m.seed + 10_007, horizon=5.0
    )
    assert res.fraction == pytest.approx(max(roas))


def test_lqr_stabilises_small_starts(pendulum, fitted_lqr):
    sysm = pendulum.unwrapped.system
    x0 = sysm.sample(np.random.default_rng(5), 200, "train") * 0.2
    res = estimate_roa(pendulum, fitted_lqr.policy, x0=x0, horizon=10.0)
    assert res.fraction == 1.0
    # and with the input off the same starts fall over (so the check means something)
    off = estimate_roa(pendulum, lambda x: np.zeros((len(x), 2)), x0=x0, horizon=10.0)
    assert off.fraction == 0.0


def test_lqr_control_law_wraps_and_clips(fitted_lqr):
    m = fitted_lqr
    x = np.array([[np.pi - 0.01, 0.0, 0.0, 0.0], [-np.pi + 0.01 + 2 * np.pi, 0.0, 0, 0]])
    u = m.policy(x)
    dx = np.array([[np.pi - 0.01, 0, 0, 0], [-np.pi + 0.01, 0, 0, 0]])
    expected = np.clip(-dx @ m.K.T, -10, 10)
    np.testing.assert_allclose(u, expected)
    assert (np.abs(u) <= 10).all() and (np.abs(u) == 10).any()
    small = np.array([0.01, -0.02, 0.03, 0.0])
    np.testing.assert_allclose(m.policy(small), -m.K @ small)
    with pytest.raises(ValueError, match="shape"):
        m.policy(np.zeros((3, 5)))


def test_lqr_fixed_r_and_bad_input(pendulum):
    m = LQR(pendulum, R=0.01).fit()
    np.testing.assert_allclose(m.R, 0.01 * np.eye(2))
    assert m.learning_curves == {}
    with pytest.raises(ValueError, match="positive definite"):
        LQR(pendulum, R=[1.0, -1.0])
    with pytest.raises(ValueError, match="r_grid"):
        LQR(pendulum, r_grid=[1.0, -2.0])
    with pytest.raises(ValueError, match=r"LQR: expected an ni4c ControlEnv \(env.unwrapped"):
        LQR(gym.make("Pendulum-v1"))
    with pytest.raises(RuntimeError, match="fit"):
        LQR(pendulum).policy(np.zeros(4))


def test_lqr_save_load_round_trip(tmp_path, pendulum, fitted_lqr):
    fitted_lqr.save(tmp_path / "model")
    meta = json.loads((tmp_path / "model" / "lqr.json").read_text())
    assert meta["method"] == "lqr" and meta["samples_used"] == 12
    loaded = LQR.load(tmp_path / "model", pendulum)
    for k in ("A", "B", "K", "R"):
        np.testing.assert_array_equal(getattr(loaded, k), getattr(fitted_lqr, k))
    x = pendulum.unwrapped.system.sample(np.random.default_rng(0), 50, "roa")
    np.testing.assert_array_equal(loaded.policy(x), fitted_lqr.policy(x))
    assert loaded.learning_curves == fitted_lqr.learning_curves
    with pytest.raises(ValueError, match="dims|shape"):
        LQR.load(tmp_path / "model", gym.make("NLinkPendulum-v0", n=3))
    with pytest.raises(ValueError, match="cannot read"):
        LQR.load(tmp_path / "missing", pendulum)


def test_lqr_tracking_env_designs_on_error_block_with_feedforward(tmp_path):
    env = gym.make("NLinkPendulumTrack-v0")
    sysm = env.unwrapped.system
    m = LQR(env, R=1e-3).fit()
    exo = [i for i in range(sysm.state_dim) if i not in sysm.error_indices]
    assert exo and np.all(m.K[:, exo] == 0.0)
    assert np.all(np.real(m.eigenvalues) < 0) and len(m.eigenvalues) == len(sysm.error_indices)
    # the feed-forward table holds the error at zero: f_e(0 error, phase, u_ff(phase)) = 0
    assert m.ff_index == exo[0] and m.ff_u.shape == (m.n_phase, 2)
    phases = np.linspace(-np.pi, np.pi, m.n_phase, endpoint=False)
    X = np.repeat(sysm.x_eq[None], m.n_phase, axis=0)
    X[:, m.ff_index] = phases
    resid = sysm.dynamics(X, m.ff_u)[:, list(sysm.error_indices)]
    assert np.abs(resid).max() < 1e-8
    assert m.samples_used == env.unwrapped.query_count  # every query counted
    # small tracking errors at any phase are driven to zero with it, not without it
    rng = np.random.default_rng(0)
    x0 = sysm.sample(rng, 100, "train") * 0.2
    x0[:, m.ff_index] = rng.uniform(-np.pi, np.pi, 100)
    assert estimate_roa(env, m.policy, x0=x0, horizon=10.0).fraction == 1.0
    plain = LQR(env, R=1e-3, feedforward=False).fit()
    assert plain.ff_u is None
    assert estimate_roa(env, plain.policy, x0=x0, horizon=10.0).fraction == 0.0
    m.save(tmp_path / "t")
    loaded = LQR.load(tmp_path / "t", env)
    np.testing.assert_array_equal(loaded.policy(x0), m.policy(x0))


def test_registry_returns_baselines():
    assert get_method("lqr") is LQR and get_method("ppo") is PPO


# ---------------------------------------------------------------------------------------- PPO
def test_ppo_smoke_fit_policy_save_load(tmp_path, pendulum):
    m = PPO(
        pendulum, seed=0, total_timesteps=2000, tensorboard_log=str(tmp_path / "tb"),
        select_every=1000, n_select=20, select_horizon=1.0,
    )
    m.fit()
    assert m.samples_used == 2000
    assert m.queries_used == 4 * 2000  # one RK4 step = 4 vector-field evaluations
    assert m.episodes > 0 and m.fit_seconds > 0
    curve = m.learning_curves["rollout/ep_rew_mean"]
    assert len(curve) == 2 and all(np.isfinite(curve)) and all(c < 0 for c in curve)
    assert list((tmp_path / "tb").rglob("events.out.tfevents*"))
    # checkpoint choice ran at 1000 and 2000 steps and kept one of them
    assert m.learning_curves["select/timesteps"] == [1000.0, 2000.0]
    assert m.selected_timesteps in (1000, 2000) and m.tuning_steps > 0
    hp = m.hyperparameters
    assert hp["n_steps"] == 1000 and hp["net_arch"] == {"pi": [64] * 3, "vf": [64] * 3}
    assert m.model.policy.activation_fn is torch.nn.ReLU

    x = pendulum.unwrapped.system.sample(np.random.default_rng(1), 64, "roa")
    u = m.policy(x)
    assert u.shape == (64, 2) and (np.abs(u) <= 10).all()
    # physical units: the network's [-1, 1] action scaled by the bound 10
    a, _ = m.model.predict(x.astype(np.float32), deterministic=True)
    np.testing.assert_allclose(u, 10.0 * np.clip(a, -1, 1), rtol=1e-6, atol=1e-6)
    assert m.policy(x[0]).shape == (2,)

    m.save(tmp_path / "model")
    loaded = PPO.load(tmp_path / "model", pendulum)
    np.testing.assert_array_equal(loaded.policy(x), u)
    assert loaded.samples_used == 2000 and loaded.learning_curves == m.learning_curves
    res = estimate_roa(pendulum, loaded.policy, n=50, seed=0, horizon=2.0)
    assert res.n == 50  # the estimator accepts it as any other policy
    with pytest.raises(ValueError, match="cannot read"):
        PPO.load(tmp_path / "missing", pendulum)


def test_ppo_episode_cap_and_roa_starts():
    # A plant whose roa_region is far wider than its train_region: starts must come from the former.
    sysm = ControlSystem(
        name="drift",
        state_dim=1,
        action_dim=1,
        dt=0.05,
        f=lambda x, u: 0.5 * x + u,
        state_bounds=[[-5.0], [5.0]],
        train_region=[[-0.1], [0.1]],
        roa_region=[[-4.0], [4.0]],
        Q=[1.0],
        alpha=0.5,
        u_low=[-1.0],
        u_high=[1.0],
    )
    env = gym.wrappers.TimeLimit(ControlEnv(sysm), 200)
    m = PPO(env, seed=1, total_timesteps=5000, max_episodes=4, select_every=None)
    train_env = m._train_env()
    starts = [train_env.reset(seed=i)[1]["state"][0] for i in range(20)]
    assert max(abs(s) for s in starts) > 0.5  # not from train_region
    assert train_env.action_space.low[0] == -1.0 and train_env.action_space.high[0] == 1.0
    m.fit()
    assert m.episodes == 4 and m.samples_used < 5000
    assert m.selected_timesteps is None and "select/roa" not in m.learning_curves
    # an explicit state still wins over the injected region
    obs, info = RegionReset(env).reset(options={"state": [0.05]})
    assert info["state"][0] == pytest.approx(0.05)


def test_ppo_defaults_and_bad_input():
    for env_id in ni4c_envs.ENV_IDS:
        assert env_id in PPO_DEFAULTS
    hp = ppo_settings("NLinkPendulum-v0", learning_rate=1e-3)
    assert hp["learning_rate"] == 1e-3 and hp["n_steps"] == 1000
    with pytest.raises(ValueError, match="env"):
        PPO(42)
    with pytest.raises(ValueError, match=r"PPO: expected an ni4c ControlEnv"):
        PPO(gym.make("Pendulum-v1"))
    with pytest.raises(ValueError, match="total_timesteps"):
        PPO("NLinkPendulum-v0", total_timesteps=0)
    with pytest.raises(RuntimeError, match="fit"):
        PPO("NLinkPendulum-v0").policy(np.zeros(4))
    with pytest.raises(ValueError, match="select_every"):
        PPO("NLinkPendulum-v0", select_every=0)
    with pytest.raises(ValueError, match="lr_schedule"):
        PPO("NLinkPendulum-v0", lr_schedule="cosine").fit(total_timesteps=10)


# ------------------------------------------------------------------------- shared method protocol
def _stable_env(episode_steps: int = 50) -> gym.Env:
    """1-D plant x' = -x + u: with u = 0 every start converges, with u = u_high = 1 none does
    (x settles at 1); starts within [-2, 2] never leave X = [-5, 5] under any bounded input."""
    sysm = ControlSystem(
        name="stable",
        state_dim=1,
        action_dim=1,
        dt=0.05,
        f=lambda x, u: -x + u,
        state_bounds=[[-5.0], [5.0]],
        train_region=[[-1.0], [1.0]],
        roa_region=[[-2.0], [2.0]],
        Q=[1.0],
        alpha=0.5,
        u_low=[-1.0],
        u_high=[1.0],
    )
    return gym.wrappers.TimeLimit(ControlEnv(sysm), episode_steps)


SMALL = {"n_steps": 200, "batch_size": 100}  # short rollouts: cheap PPO runs on the 1-D plant


@pytest.mark.parametrize("cls", [LQR, PPO])
def test_method_protocol_signatures(cls):
    P = inspect.Parameter
    init = list(inspect.signature(cls.__init__).parameters.values())
    assert [p.name for p in init[:3]] == ["self", "env", "seed"] and init[2].default == 0
    assert len(init) == 4 and init[3].kind is P.VAR_KEYWORD
    fit = inspect.signature(cls.fit).parameters
    assert fit["log_dir"].kind is P.KEYWORD_ONLY and fit["log_dir"].default is None
    assert fit["quiet"].kind is P.KEYWORD_ONLY and fit["quiet"].default is False
    assert list(fit.values())[-1].kind is P.VAR_KEYWORD
    assert set(inspect.signature(cls.load).parameters) >= {"path", "env"}
    assert isinstance(inspect.getattr_static(cls, "load"), classmethod)
    names = cls.option_names()
    assert isinstance(names, set) and all(isinstance(n, str) for n in names)
    assert {"env", "seed"}.isdisjoint(names)


def test_option_names_are_what_the_constructors_accept(pendulum):
    assert LQR.option_names() == {
        "R", "r_grid", "n_select", "horizon", "fd_step", "feedforward", "n_phase",
    }
    ppo_names = PPO.option_names()
    # run options (the bench's old keyword tensorboard_log included) and hyper-parameters
    assert {"total_timesteps", "max_episodes", "env_kwargs", "tensorboard_log", "verbose",
            "torch_threads", "select_every", "n_select", "select_horizon"} <= ppo_names
    assert set(ppo_settings("NLinkPendulum-v0")) | {"lr_schedule", "ortho_init"} <= ppo_names
    assert {"clip_range_vf", "target_kl", "use_sde"} <= ppo_names  # other SB3 PPO keywords
    with pytest.raises(ValueError, match=r"unknown LQR option\(s\) \['bogus'\]"):
        LQR(pendulum, bogus=1)
    with pytest.raises(ValueError, match=r"unknown PPO option\(s\) \['bogus'\].*select_every"):
        PPO(pendulum, bogus=1)
    with pytest.raises(ValueError, match=r"unknown LQR\.fit budget key\(s\) \['epochs'\]"):
        LQR(pendulum).fit(epochs=3)
    with pytest.raises(ValueError, match=r"unknown PPO\.fit budget key\(s\) \['epochs'\]"):
        PPO(pendulum).fit(epochs=3)


def test_plant_samples_count_tuning(fitted_lqr, tmp_path):
    m = fitted_lqr
    assert m.plant_samples == m.samples_used + m.tuning_steps
    assert m.plant_samples > m.samples_used and m.tuning_steps > 0
    env = _stable_env()
    p = PPO(env, seed=0, total_timesteps=400, select_every=200, n_select=20, select_horizon=1.0,
            **SMALL)
    p.fit(quiet=True)
    assert p.tuning_steps > 0
    assert p.plant_samples == p.samples_used + p.tuning_steps > p.samples_used
    p.save(tmp_path / "p")
    assert PPO.load(tmp_path / "p", env).plant_samples == p.plant_samples
    fixed = LQR(m.env, R=0.01).fit()
    assert fixed.plant_samples == fixed.samples_used  # no R search: nothing simulated


def test_lqr_log_dir_records_the_r_search(tmp_path, pendulum):
    m = LQR(pendulum, r_grid=[1e-2, 1e-1], n_select=20, horizon=2.0)
    m.fit(log_dir=str(tmp_path / "tb"), quiet=True)
    assert list((tmp_path / "tb").rglob("events.out.tfevents*"))
    assert m.learning_curves["select/r"] == [1e-2, 1e-1]


def test_ppo_log_dir_and_quiet(tmp_path, capsys):
    env = _stable_env()
    p = PPO(env, seed=0, total_timesteps=200, select_every=None, verbose=1, **SMALL)
    p.fit(log_dir=str(tmp_path / "tb"), quiet=True)
    assert list((tmp_path / "tb").rglob("events.out.tfevents*"))
    assert capsys.readouterr().out == ""
    p.fit(total_timesteps=200)  # not quiet: SB3's verbose=1 output
    assert capsys.readouterr().out != ""
    with pytest.raises(ValueError, match="disagree"):
        p.fit(log_dir="a", tensorboard_log="b")


def test_ppo_max_episodes_stop_is_exact():
    # Episodes of the stable plant never terminate early: each is exactly 50 steps.
    m = PPO(_stable_env(50), seed=0, total_timesteps=5000, max_episodes=3, select_every=None)
    m.fit(quiet=True)
    assert m.episodes == 3 and m.samples_used == 3 * 50
    m2 = PPO(_stable_env(50), seed=0, total_timesteps=5000, select_every=None)
    m2.fit(max_episodes=2, quiet=True)  # the fit budget overrides the constructor's cap
    assert m2.episodes == 2 and m2.samples_used == 2 * 50 and m2.max_episodes == 2


def test_ppo_linear_lr_schedule_is_sb3s():
    from stable_baselines3.common.utils import LinearSchedule

    m = PPO(_stable_env(), seed=0, lr_schedule="linear", learning_rate=1e-3, select_every=None)
    m.model = m._build()
    assert isinstance(m.model.learning_rate, LinearSchedule)
    assert m.model.lr_schedule(1.0) == pytest.approx(1e-3)
    assert m.model.lr_schedule(0.25) == pytest.approx(0.25e-3)


class _Count(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def _on_step(self) -> bool:
        self.calls += 1
        return True


def test_roa_checkpoint_keeps_the_best_weights():
    env = _stable_env()
    m = PPO(env, seed=0, select_every=None)
    m.model = m._build()
    count = _Count()
    n, horizon = 40, 10.0  # 200 steps: Vbar from 100 decays below 1e-3 when x -> 0
    cb = ROACheckpoint(env, m.policy, select_every=1000, n_select=n, seed=3, horizon=horizon,
                       callback_on_new_best=count)
    cb.init_callback(m.model)
    head = m.model.policy.action_net

    def act(a: float) -> None:  # deterministic PPO action a everywhere
        with torch.no_grad():
            head.weight.zero_()
            head.bias.fill_(a)

    act(5.0)  # clipped to 1 -> u = u_high: no start converges
    cb.evaluate(1000)
    act(0.0)  # u = 0: every start converges
    cb.evaluate(2000)
    good = {k: v.clone() for k, v in m.model.policy.state_dict().items()}
    act(5.0)
    m.model.num_timesteps = 3000
    cb.on_training_end()  # judges the final (bad) policy, then restores the best
    roa = cb.curves["select/roa"]
    assert cb.curves["select/timesteps"] == [1000.0, 2000.0, 3000.0]
    assert roa[1] == 1.0 and roa[0] == roa[2] == 0.0
    assert cb.best_timesteps == 2000 and cb.best_score == cb.scores[1]
    for k, v in m.model.policy.state_dict().items():
        torch.testing.assert_close(v, good[k])
    assert count.calls == 2  # new bests at 1000 (first) and 2000
    steps = round(horizon / env.unwrapped.system.dt)
    assert cb.tuning_steps == 3 * n * steps  # nobody leaves X: every start runs the horizon


def test_ppo_fit_selects_the_best_checkpoint_on_the_selection_sample():
    env = _stable_env()
    m = PPO(env, seed=0, total_timesteps=600, select_every=200, n_select=50,
            select_horizon=10.0, **SMALL)
    m.fit(quiet=True)
    ts, roas = m.learning_curves["select/timesteps"], m.learning_curves["select/roa"]
    assert ts == [200.0, 400.0, 600.0]
    assert m.selected_timesteps in (200, 400, 600)
    assert roas[ts.index(float(m.selected_timesteps))] == max(roas)
    # the kept policy reproduces the best estimate on the selection sample
    res = estimate_roa(env, m.policy, n=50, seed=m.seed + 10_007, horizon=10.0)
    assert res.fraction == pytest.approx(max(roas))


BASELINES = Path(__file__).resolve().parents[1] / "baselines"


def test_ppo_settings_read_no_file(monkeypatch):
    envs = {env_id: gym.make(env_id) for env_id in PPO_DEFAULTS}

    def refuse(*args, **kwargs):
        raise AssertionError(f"PPO's settings read a file: {args[:1]}")

    for owner, name in ((builtins, "open"), (io, "open"), (Path, "open"), (Path, "read_text"),
                        (Path, "read_bytes")):
        monkeypatch.setattr(owner, name, refuse)
    for env_id, env in envs.items():
        m = PPO(env, seed=0)
        assert m.hyperparameters == ppo_settings(env_id)
        assert {k: m.hyperparameters[k] for k in PPO_DEFAULTS[env_id]} == PPO_DEFAULTS[env_id]
        assert m.option_names() >= set(PPO_DEFAULTS[env_id])


def test_no_library_code_names_a_file_under_benchmarks():
    for path in sorted(BASELINES.glob("*.py")):
        tree = ast.parse(path.read_text())
        docstrings = {
            id(node.body[0].value) for node in ast.walk(tree)
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and node.body and isinstance(node.body[0], ast.Expr)
            and isinstance(node.body[0].value, ast.Constant)
        }
        literals = [
            node.value for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str)
            and id(node) not in docstrings
        ]
        assert not [v for v in literals if "benchmarks" in v or "ppo_search" in v], path.name


def test_the_ppo_search_records_cover_every_plant_with_defaults():
    # the evidence behind PPO_DEFAULTS stays in the repository, one or more records per plant
    records = json.loads(
        (BASELINES.parent / "benchmarks" / "results" / "ppo_search.json").read_text()
    )
    assert {r["env_id"] for r in records} >= set(PPO_DEFAULTS)
    source = "".join(p.read_text() for p in BASELINES.glob("*.py"))
    assert "final_ep_rew_mean" not in source and "selected_at" not in source  # no copy in code
