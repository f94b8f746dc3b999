"""PPO's settings: the paper's budget, the fixed network, the per-plant hyper-parameters, and
their translation into stable-baselines3 keywords (`baselines.ppo.PPO` uses them; re-exported
there).

The per-plant values (`PPO_DEFAULTS`) are constants of this module: the library reads no file
to get them. They were chosen by the one-seed search
``python -m benchmarks.experiments.ppo_search``, whose records (one per configuration and plant:
overrides, budget, ROA fraction, rewards) are kept in the repository as
``benchmarks/results/ppo_search.json``, the evidence behind them; rerunning the search appends
to that file and changes nothing here.
"""

from __future__ import annotations

import inspect
from typing import Any

__all__ = ["PAPER_EPISODES", "PAPER_EPISODE_STEPS", "PAPER_TIMESTEPS", "PPO_COMMON", "PPO_BASE",
           "PPO_DEFAULTS", "POLICY_KEYS", "ACTIVATIONS", "ppo_settings", "hyperparameter_names",
           "sb3_arguments"]

PAPER_EPISODES = 3000
PAPER_EPISODE_STEPS = 200
PAPER_TIMESTEPS = PAPER_EPISODES * PAPER_EPISODE_STEPS

# Fixed by the paper for every system.
PPO_COMMON: dict[str, Any] = {
    "n_steps": 1000,
    "net_arch": {"pi": [64, 64, 64], "vf": [64, 64, 64]},
    "activation_fn": "relu",
}

# Per-plant hyper-parameters (SB3 PPO keyword arguments), chosen by the one-seed search
# ``python -m benchmarks.experiments.ppo_search`` (records: benchmarks/results/ppo_search.json).
# The 2-link pendulum keeps gamma 0.995 / gae 0.98 (the only values that pass its strict energy
# test, with the checkpoint choice by ROA); the cart-pole has gamma 0.99 / gae 0.95 (the 2-link
# values drive the cart out of X); the vehicle a narrower initial policy (log_std_init -0.5); the
# track gamma 0.99 / gae 0.95 (closest on the loose test; none passes there below the paper
# budget).
PPO_BASE: dict[str, Any] = {
    "learning_rate": 3e-4,
    "batch_size": 100,
    "n_epochs": 10,
    "gamma": 0.995,
    "gae_lambda": 0.98,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "log_std_init": 0.0,
}
PPO_DEFAULTS: dict[str, dict[str, Any]] = {
    "NLinkPendulum-v0": dict(PPO_BASE),
    "NLinkPendulumTrack-v0": {**PPO_BASE, "gamma": 0.99, "gae_lambda": 0.95},
    "CartPole-NI4C-v0": {**PPO_BASE, "gamma": 0.99, "gae_lambda": 0.95},
    "VehiclePath-v0": {**PPO_BASE, "log_std_init": -0.5},
}


# Hyper-parameters that go to SB3's policy (``policy_kwargs``), not to the PPO constructor.
POLICY_KEYS = frozenset({"log_std_init", "net_arch", "activation_fn", "ortho_init"})
# SB3 PPO keywords `baselines.ppo.PPO` sets itself (or that cannot be stored as JSON).
_SB3_RESERVED = {
    "self", "policy", "env", "tensorboard_log", "policy_kwargs", "verbose", "seed", "device",
    "_init_setup_model", "rollout_buffer_class", "rollout_buffer_kwargs",
}


def ppo_settings(env_id: str | None, **overrides: Any) -> dict[str, Any]:
    """The hyper-parameters PPO uses on ``env_id``.

    Parameters
    ----------
    env_id : str or None
        A registered env id; an id without an entry in `PPO_DEFAULTS` (or None) gets `PPO_BASE`.
    **overrides
        Hyper-parameters that replace the defaults.

    Returns
    -------
    dict
        `PPO_COMMON`, then the per-plant defaults, then ``overrides``.
    """
    out = dict(PPO_COMMON)
    out.update(PPO_DEFAULTS.get(env_id or "", PPO_BASE))
    out.update(overrides)
    return out


def hyperparameter_names() -> set[str]:
    """Every hyper-parameter name PPO accepts.

    Returns
    -------
    set of str
        SB3 PPO's constructor keywords (less those PPO sets itself), the policy's keywords
        (`POLICY_KEYS`), the keys of `PPO_COMMON` / `PPO_BASE` and ``lr_schedule``.
    """
    from stable_baselines3 import PPO as SB3PPO

    sb3 = set(inspect.signature(SB3PPO.__init__).parameters) - _SB3_RESERVED
    return sb3 | set(PPO_COMMON) | set(PPO_BASE) | POLICY_KEYS | {"lr_schedule"}


# The names ``activation_fn`` may take.
ACTIVATIONS = ("elu", "relu", "tanh")


def _activation(name: str) -> Any:
    import torch

    acts = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "elu": torch.nn.ELU}
    if name not in acts:
        raise ValueError(f"activation_fn must be one of {sorted(acts)}, got {name!r}")
    return acts[name]


def sb3_arguments(hyperparameters: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split resolved hyper-parameters (`ppo_settings`) into SB3's arguments.

    Parameters
    ----------
    hyperparameters : dict
        Must hold ``net_arch`` and ``activation_fn`` (a name of ``"relu"``, ``"tanh"``,
        ``"elu"``); ``lr_schedule`` is ``"constant"`` (default) or ``"linear"`` (SB3's
        `LinearSchedule` from ``learning_rate`` to 0).

    Returns
    -------
    policy_kwargs : dict
        ``net_arch``, the activation class and the other `POLICY_KEYS` present.
    ppo_kwargs : dict
        The remaining SB3 PPO keywords (``learning_rate`` a schedule with ``"linear"``).

    Raises
    ------
    ValueError
        An unknown activation or learning-rate schedule.
    """
    hp = dict(hyperparameters)
    policy_kwargs = {
        "net_arch": hp.pop("net_arch"),
        "activation_fn": _activation(hp.pop("activation_fn")),
    }
    for key in list(hp):
        if key in POLICY_KEYS:
            policy_kwargs[key] = hp.pop(key)
    schedule = hp.pop("lr_schedule", "constant")
    if schedule == "linear":
        from stable_baselines3.common.utils import LinearSchedule

        hp["learning_rate"] = LinearSchedule(float(hp["learning_rate"]), 0.0, 1.0)
    elif schedule != "constant":
        raise ValueError(f"lr_schedule must be 'constant' or 'linear', got {schedule!r}")
    return policy_kwargs, hp
