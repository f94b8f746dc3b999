"""The design choice on the learned plant (`ni4c_learn.design_search`), held-input stability, the
seeded policy's variants and the tracking feed-forward."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import ni4c_envs  # noqa: F401
from ni4c_envs import ControlEnv, ControlSystem
from ni4c_learn import NI4C
from ni4c_learn.design import design_weight, held_input_radius, redesign
from ni4c_learn.design_search import FINALISTS, ROUND, STEP, choose_design, search_designs
from ni4c_learn.judge.linearize import phase_lookup
from ni4c_learn.judge.rollout import rollout
from ni4c_learn.learned_plant import LearnedPlant
from ni4c_learn.policy import PolicyFunction

A_TRUE = np.array([[0.0, 1.0], [2.0, -0.5]])  # unstable, |u| <= 3: a bounded basin
B_TRUE = np.array([[0.0], [1.0]])


def _linear_env(**system_options) -> ControlEnv:
    """The unstable linear plant of these tests (``system_options``: more ControlSystem fields;
    the learned plant, refine, shield and swing tests use it too)."""
    return ControlEnv(ControlSystem(
        name="linear", state_dim=2, action_dim=1, dt=0.01,
        f=lambda x, u: x @ A_TRUE.T + u @ B_TRUE.T,
        u_low=[-3.0], u_high=[3.0], state_bounds=[[-4, -4], [4, 4]],
        train_region=[[-2, -2], [2, 2]], Q=np.diag([1.0, 0.1]), **system_options,
    ))


def _true_roa(plant: LearnedPlant, system: ControlSystem, policy, n: int, horizon: float,
              seed: int) -> float:
    """The ROA rule on the true plant from the learned plant's starts (the same ROA box)."""
    x0 = plant.starts(n, seed)
    return float(rollout(system, policy, x0, plant.n_steps(horizon)).success.mean())


def _saturated(K: np.ndarray):
    return lambda x: np.clip(-x @ K.T, -3, 3)


def test_held_input_radius_is_the_sampled_loops_for_a_scalar_plant():
    a, b, k, dt = 2.0, 1.0, 5.0, 0.1
    ad, bd = np.exp(a * dt), (np.exp(a * dt) - 1.0) / a * b
    rho = held_input_radius(np.array([[a]]), np.array([[b]]), np.array([[k]]), dt)
    assert rho == pytest.approx(abs(ad - bd * k), rel=1e-10)
    # a gain stable in continuous time (a − bk < 0) can be unstable once held over dt
    assert held_input_radius(np.array([[a]]), np.array([[b]]), np.array([[50.0]]), dt) > 1.0


@pytest.fixture(scope="module")
def linear_agent():
    torch.set_num_threads(1)
    env = _linear_env()
    agent = NI4C(env, seed=0, select_starts=100, select_horizon=3.0, swing_steps=0,
                 safety_filter=0.0)
    agent.fit(n_train=2000, n_val=300, epochs=12, quiet=True)
    return env, agent


def test_design_choice_ranks_like_the_true_plant(linear_agent):
    env, agent = linear_agent
    system = env.unwrapped.system
    choice = agent.design_choice
    assert choice is agent.fitted_.design_choice
    with pytest.raises(AttributeError):
        agent.design_choice = {}  # read-only: the fit's record lives in fitted_
    assert choice["r"] == agent.fitted_.gain_r == agent.design.r
    assert agent.config.design.gain_r is None  # the input config is never changed by a fit
    # every score is the model's ROA of the seeded policy of that r; recompute on the plant
    plant = LearnedPlant(agent.model, system)
    true = {}
    for key, score in choice["model_roa"].items():
        K = redesign(agent.design, system, float(key)).K
        true[key] = _true_roa(plant, system, _saturated(K), choice["screen_starts"], 3.0,
                              agent.seed + 11)
        assert abs(score - true[key]) < 0.12, (key, score, true[key])
    if choice["q"] is None:  # a grid design won: it is (nearly) the grid's best on the plant
        assert true[f"{choice['r']:g}"] >= max(true.values()) - 0.05
    assert choice["starts"] == 100


def test_an_all_seed_batch_skips_the_learned_part_and_gives_the_same_actions(linear_agent):
    """``learned`` all zero (the design choice's batches) returns the seed law without
    evaluating π's net: bit for bit the seed rows of a batch that does evaluate it."""
    env, agent = linear_agent
    pi = agent.model.pi
    kept = {k: v.clone() for k, v in pi.m.out.state_dict().items()}
    x = np.random.default_rng(4).uniform(-0.5, 0.5, size=(40, 2))
    # a gain of the variants that leaves the law unsaturated there (the fit's saturates at once)
    gains = torch.tensor([[[2.5, 0.5]]]).expand(40, -1, -1)
    mixed = torch.tensor([1.0, 0.0]).repeat(20)[:, None]
    gen = torch.Generator().manual_seed(0)
    try:
        with torch.no_grad():  # a learned part that moves every trained row
            pi.m.out.weight.normal_(0.0, 2.0, generator=gen)
            pi.m.out.bias.normal_(0.0, 2.0, generator=gen)
        calls = []
        hook = pi.m.register_forward_hook(lambda *_: calls.append(1))
        try:
            seed_only = agent.policy(x, gain=gains, learned=torch.zeros(40, 1))
            assert not calls  # the net was not evaluated
            both = agent.policy(x, gain=gains, learned=mixed)
            assert calls
        finally:
            hook.remove()
    finally:
        pi.m.out.load_state_dict(kept)
    assert np.abs(seed_only).max() < 2.5  # inside the bound: the learned part can show
    np.testing.assert_array_equal(seed_only[1::2], both[1::2])
    assert np.abs(seed_only[0::2] - both[0::2]).max() > 0.05  # the learned part matters there
    pi.seeded = False
    try:
        with pytest.raises(ValueError, match="seeded"):
            pi(torch.zeros(1, 2), gain=gains[:1])
    finally:
        pi.seeded = True


def test_tracking_policy_holds_the_error_at_zero_along_the_reference(tmp_path):
    env = gym.make("NLinkPendulumTrack-v0")
    system = env.unwrapped.system
    agent = NI4C(env, seed=0, select_starts=20, select_horizon=0.5, swing_steps=0)
    agent.fit(n_train=300, n_val=100, epochs=2, quiet=True)
    table, j = agent.design.ff_table, agent.design.ff_index
    assert j == 4 and table.shape == (128, 2)
    phases = np.linspace(-3.0, 3.0, 13)
    x = np.repeat(system.x_eq[None], len(phases), axis=0)
    x[:, j] = phases
    u = agent.policy(x)
    np.testing.assert_allclose(u, phase_lookup(table, phases), rtol=1e-4, atol=1e-4)
    # with that input the error does not move: the reference is followed exactly
    err = list(system.error_indices)
    assert np.abs(system.f(x, u)[:, err]).max() < 1e-2
    # and it is kept: from e = 0 the loop stays near the reference for 2 s
    res = rollout(system, agent.policy, x, 200, v_threshold=1e-4)
    assert res.success.all()
    # a file written before the feedforward option existed: its weights say it had the table
    import json

    agent.save(tmp_path / "m")
    cfg_file = tmp_path / "m" / "config.json"
    meta = json.loads(cfg_file.read_text())
    del meta["options"]["feedforward"]
    cfg_file.write_text(json.dumps(meta))
    back = NI4C.load(tmp_path / "m", env)
    assert back.fitted_.safety_filter == agent.fitted_.safety_filter
    np.testing.assert_allclose(back.policy(x), u, rtol=1e-6, atol=1e-6)


def test_models_saved_before_the_learned_model_still_load_as_they_were_made():
    from pathlib import Path

    # a tracking-task model written in format 2, before the drift net and the fitted record
    folder = Path(__file__).resolve().parent / "data" / "track_model_format2"
    env = gym.make("NLinkPendulumTrack-v0")
    agent = NI4C.load(folder, env)
    cfg = agent.config
    assert (cfg.design.gain_choice, cfg.design.feedforward,
            cfg.lyapunov.lyapunov_trained) == ("region", False, False)
    assert agent.model.f0 is None and agent.model.pi.phase_index is None
    x = env.unwrapped.system.x_eq[None]
    np.testing.assert_allclose(agent.policy(x), env.unwrapped.system.u_eq[None])


def test_an_mlp_policy_under_the_default_preset_has_no_model_choice():
    env = _linear_env()
    agent = NI4C(env, seed=0, policy="mlp").fit(n_train=200, n_val=50, epochs=1, quiet=True)
    assert agent.model.f0 is None and agent.design_choice is None
    # no learned plant to judge the filter on: the fit turns it off, the input keeps it
    assert agent.fitted_.safety_filter == 0.0 and agent.config.refine.safety_filter == 0.1


def test_search_designs_draws_in_its_ranges_and_around_its_elites():
    rng = np.random.default_rng(0)
    far = search_designs(rng, 3, 2000)
    r = np.array([d[0] for d in far])
    q = np.array([d[1] for d in far])
    assert q.shape == (2000, 3)
    assert r.min() >= 1e-4 and r.max() <= 1e2 and q.min() >= 1e-2 and q.max() <= 1e2
    assert np.log10(r).std() > 1.5  # spread over the decades, not clustered
    assert search_designs(np.random.default_rng(0), 3, 2000) == far  # seeded
    # one elite: steps of STEP decades around it
    near = search_designs(rng, 3, 2000, elites=[(0.1, [4.0, 1.0, 0.25])])
    steps = np.log10(np.array([d[1] for d in near]) / np.array([4.0, 1.0, 0.25]))
    assert np.abs(np.median(steps, 0)).max() < 0.02
    np.testing.assert_allclose(steps.std(0), STEP, rtol=0.1)
    assert np.log10(np.array([d[0] for d in near]) / 0.1).std() == pytest.approx(STEP, rel=0.1)
    # several: their mean and spread per coordinate (the system's Q, q = None, is all ones)
    two = search_designs(rng, 2, 4000, elites=[(1.0, [1.0, 100.0]), (100.0, None)])
    lr, lq = np.log10([d[0] for d in two]), np.log10([d[1] for d in two])
    assert np.median(lr) == pytest.approx(1.0, abs=0.05) and lr.std() == pytest.approx(1.0, rel=0.1)
    assert np.median(lq[:, 1]) == pytest.approx(1.0, abs=0.05)
    np.testing.assert_allclose(lq.std(0), [STEP, 1.0], rtol=0.1)


def test_a_given_state_cost_gives_python_controls_lqr_gain():
    import control

    env = _linear_env()
    system = env.unwrapped.system
    with pytest.raises(ValueError, match="gain_q needs gain_r"):
        NI4C(env, gain_q=[1.0, 1.0])
    with pytest.raises(ValueError, match="gain_q must be"):
        NI4C(env, gain_r=1.0, gain_q=[1.0, -2.0])
    with pytest.raises(ValueError, match="one weight per error coordinate"):
        design_weight(system, [1.0, 2.0, 3.0])
    agent = NI4C(env, seed=0, gain_r=0.1, gain_q=[4.0, 0.25])
    agent.prepare_design()
    Qd = np.diag([2.0, 0.5]) @ system.Q @ np.diag([2.0, 0.5])
    np.testing.assert_allclose(design_weight(system, [4.0, 0.25]), Qd)
    K, S, _ = control.lqr(A_TRUE, B_TRUE, Qd, 0.1 * np.diag([1.0 / 9.0]))
    np.testing.assert_allclose(agent.design.K, K, rtol=1e-3)  # A, B from the black box
    assert agent.design.r == 0.1
    assert agent.fitted_.gain_q == agent.config.design.gain_q == [4.0, 0.25]
    assert agent.fitted_.gain_r == 0.1


def test_design_search_keeps_its_best_design_and_the_model_is_built_for_it(linear_agent,
                                                                          tmp_path):
    env, agent = linear_agent
    system = env.unwrapped.system
    choice = agent.design_choice
    search = choice["search"]
    # 40 drawn (one per 50 samples): ROUND over the family, then rounds of ROUND around the
    # ELITES best; a design unstable with the input held over dt is replaced
    assert agent.config.search_for(2000) == 40 and len(search) == 40
    assert [c["round"] for c in search] == [0] * ROUND + [1] * ROUND + [2] * (40 - 2 * ROUND)
    for c in search:
        Kc = redesign(agent.design, system, c["r"], Q=design_weight(system, c["q"])).K
        assert held_input_radius(agent.design.A, agent.design.B, Kc, system.dt) < 1.0
    screened = {(float(r), None): v for r, v in choice["model_roa"].items()}
    screened.update({(c["r"], tuple(c["q"])): c["model_roa"] for c in search})
    finalists = choice["finalists"]  # the best screened, scored again on all starts
    assert choice["screen_starts"] == 20 and choice["starts"] == 100
    assert len(finalists) == FINALISTS
    fifth = sorted(screened.values())[-FINALISTS]
    for c in finalists:
        key = (c["r"], None if c["q"] is None else tuple(c["q"]))
        key = min(screened, key=lambda k: abs(k[0] - key[0]) + (k[1] != key[1])) if (
            key[1] is None) else key  # grid keys went through "%g"
        assert screened[key] >= fifth
    chosen = [c["model_roa"] for c in finalists if (c["r"], c["q"]) == (choice["r"], choice["q"])]
    assert chosen and chosen[0] == max(c["model_roa"] for c in finalists)
    # the policy's gain is the chosen design's, and the fit records it (not in the input config)
    fitted = agent.fitted_
    assert (fitted.gain_r, fitted.gain_q) == (choice["r"], choice["q"])
    assert (agent.config.design.gain_r, agent.config.design.gain_q) == (None, None)
    built = agent.structure.design
    assert (built.gain_r, built.gain_q) == (choice["r"], choice["q"])
    K = redesign(agent.design, system, choice["r"], Q=design_weight(system, choice["q"])).K
    np.testing.assert_allclose(agent.model.pi.gain.numpy(), K, rtol=1e-5, atol=1e-6)
    # every searched design's model score is its true-plant score, up to the model's error
    plant = LearnedPlant(agent.model, system)
    for c in search:
        Kc = redesign(agent.design, system, c["r"], Q=design_weight(system, c["q"])).K
        true = _true_roa(plant, system, _saturated(Kc), choice["screen_starts"], 3.0,
                         agent.seed + 11)
        assert abs(c["model_roa"] - true) < 0.12, (c, true)
    agent.save(tmp_path / "m")
    back = NI4C.load(tmp_path / "m", env)
    assert (back.fitted_.gain_r, back.fitted_.gain_q) == (fitted.gain_r, fitted.gain_q)
    assert back.design_choice["finalists"] == choice["finalists"]
    assert back.config.design.gain_q is None
    x = np.random.default_rng(2).uniform(-2, 2, size=(16, 2))
    np.testing.assert_allclose(back.policy(x), agent.policy(x), atol=1e-6)


def test_a_search_screens_on_a_share_of_the_starts_and_rescores_its_finalists(linear_agent):
    env, agent = linear_agent
    system = env.unwrapped.system
    plant = LearnedPlant(agent.model, system)
    variants = PolicyFunction(agent.model.pi, system)
    gain = agent.model.pi.gain.clone()
    r, q, record = choose_design(agent.design, plant, variants, 3, 160, 3.0, search=20)
    assert torch.equal(agent.model.pi.gain, gain)  # the search never touches π's own gain
    # a first round of ROUND over the family, then the 4 left around its elites; all on
    # 160 // 8 starts, the FINALISTS best of them again on all 160 (the starts of seed + 11)
    assert record["screen_starts"] == 20
    assert [c["round"] for c in record["search"]] == [0] * ROUND + [1] * (20 - ROUND)
    assert len(record["finalists"]) == FINALISTS
    for c in record["finalists"]:
        K = redesign(agent.design, system, c["r"], Q=design_weight(system, c["q"])).K
        alone = plant.variants_roa(variants, torch.as_tensor(K[None], dtype=torch.float32),
                                   torch.zeros(1), 160, 3.0, 3 + 11)[0]
        assert c["model_roa"] == alone
    best = max(c["model_roa"] for c in record["finalists"])
    assert any((c["r"], c["q"]) == (r, q) and c["model_roa"] == best
               for c in record["finalists"])
    assert choose_design(agent.design, plant, variants, 3, 160, 3.0, search=20)[:2] == (r, q)
    # no search: the r grid alone, on all starts, and its best r wins
    r0, q0, grid = choose_design(agent.design, plant, variants, 3, 40, 3.0)
    assert q0 is None and grid["search"] == [] and grid["screen_starts"] == 40
    assert grid["model_roa"][f"{r0:g}"] == max(grid["model_roa"].values())
    assert len(grid["finalists"]) == len(grid["model_roa"])


def test_design_search_budget_grows_with_the_square_of_the_designs_parameters():
    from ni4c_learn.config import NI4CConfig

    tc = NI4CConfig().replace(design_search="auto")
    # d = ne + 1 parameters (r, one weight per error coordinate): (d/5)² times the base of one
    # per 50 samples (at most 192) once d > 5; fewer coordinates keep the base
    assert [tc.search_for(10_000, ne) for ne in (1, 2, 4)] == [192, 192, 192]
    assert tc.search_for(10_000, 6) == round(192 * (7 / 5) ** 2) == 376
    assert tc.search_for(2_000) == 40 and tc.search_for(2_000, 6) == round(40 * 1.96)
    assert NI4CConfig().replace(design_search=7).search_for(10_000, 6) == 7  # taken as given
    assert NI4CConfig().replace(design_search=None).design.design_search == "auto"


def test_a_fit_on_a_six_coordinate_plant_searches_the_larger_budget():
    torch.set_num_threads(1)
    a = np.kron(np.eye(3), A_TRUE)  # three unstable 2-state blocks, one input each
    b = np.kron(np.eye(3), B_TRUE)
    env = ControlEnv(ControlSystem(
        name="linear6", state_dim=6, action_dim=3, dt=0.01,
        f=lambda x, u: x @ a.T + u @ b.T, u_low=[-3.0] * 3, u_high=[3.0] * 3,
        state_bounds=[[-4] * 6, [4] * 6], train_region=[[-2] * 6, [2] * 6],
        Q=np.diag([1.0, 0.1] * 3),
    ))
    agent = NI4C(env, seed=0, select_starts=20, select_horizon=1.0, swing_steps=0,
                 safety_filter=0.0)
    agent.fit(n_train=600, n_val=100, epochs=2, quiet=True)
    search = agent.design_choice["search"]
    assert len(search) == agent.config.search_for(600, 6) == 24
    assert agent.config.search_for(600, 4) == 12 < len(search)
    assert all(len(c["q"]) == 6 for c in search)
