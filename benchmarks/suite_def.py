"""What ``ni4c-bench --suite paper`` runs: plants, methods, studies and their per-level settings.

Kept free of heavy imports (the argument parser reads it). The runner is `benchmarks.suite`, the
studies are in `benchmarks.studies`.

The paper suite
    Head-to-head ``ni4c-paper``, ``ni4c``, ``lqr``, ``ppo`` on the six shipped plants (the
    2-link and 3-link pendulum, the cart-pole, the vehicle straight and on a curve of curvature
    0.1, the 2-link tracking task), at ``--budget`` (default the paper's) and ``--seeds`` (default
    0,1,2), every cell judged on the same ``--n-eval`` starts per plant (10,000 at the paper
    budget); then the studies (`STUDY_NAMES`) on the first of ``--seeds``.

Default ``--out``: ``benchmarks/results/paper`` at the paper budget (the committed record), and
``results/paper-<budget>`` at the smoke levels, so that a quick run never mixes with the record.
"""

from __future__ import annotations

import copy
from typing import Any

__all__ = ["SUITE_NAMES", "PAPER_PLANTS", "PAPER_METHODS", "PAPER_SEEDS", "STUDY_NAMES",
           "suite_plants_methods", "suite_default_out", "study_settings"]

SUITE_NAMES = ("paper",)

PAPER_PLANTS: list[tuple[str, dict[str, Any]]] = [
    ("NLinkPendulum-v0", {"n": 2}),
    ("NLinkPendulum-v0", {"n": 3}),
    ("CartPole-NI4C-v0", {}),
    ("VehiclePath-v0", {}),
    ("VehiclePath-v0", {"curvature": 0.1}),
    ("NLinkPendulumTrack-v0", {}),
]
PAPER_METHODS = ["ni4c-paper", "ni4c", "lqr", "ppo"]
PAPER_SEEDS = (0, 1, 2)  # the default --seeds at the paper budget

STUDY_NAMES = ("sample_efficiency", "random_weights", "alpha", "depth", "algorithm2",
               "mc_dropout", "tracking")

TWO_LINK = ("NLinkPendulum-v0", {"n": 2})
CART_POLE = ("CartPole-NI4C-v0", {})
VEHICLE = ("VehiclePath-v0", {})
TRACK = ("NLinkPendulumTrack-v0", {})

# Per-level study settings. "paper" follows the paper (sec. IV); "quick" and "tiny" shrink every
# number so the whole suite is a smoke run (minutes / seconds); their numbers mean nothing.
_STUDIES: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {
        # NI4C: n_train samples (n_val = n_train / 2, two queries each); PPO: env steps
        "sample_efficiency": {"plants": [TWO_LINK, CART_POLE],
                              "ni4c_methods": ["ni4c-paper", "ni4c"],
                              "ni4c_n_train": [1_000, 3_000, 10_000, 30_000],
                              "ppo_steps": [50_000, 100_000, 200_000, 400_000, 600_000]},
        "random_weights": {"seeds": [0, 1, 2], "grid": 21, "starts": 24, "seconds": 20.0},
        # alpha as multiples of the plant's own (the paper's) alpha; 1.0 is the head-to-head cell
        "alpha": {"method": "ni4c-paper", "factors": [0.25, 1.0, 4.0], "plants": "all"},
        "depth": {"method": "ni4c-paper", "depths": [2, 3], "plants": [TWO_LINK, VEHICLE]},
        "algorithm2": {"rounds": 3, "n_per_round": 5_000, "n_val": 2_000, "epochs": 100,
                       "initial_scale": 0.3, "roa_n": 1_000, "roa_horizon": 10.0},
        "mc_dropout": {"p": 0.2, "n_mc": 50, "grid": 41, "n_train": 5_000, "n_val": 2_000,
                       "epochs": 100, "initial_scale": 0.3},
        "tracking": {"methods": ["ni4c-paper", "ni4c", "lqr", "ppo"], "seconds": 6.0},
    },
    "quick": {
        "sample_efficiency": {"plants": [TWO_LINK, CART_POLE],
                              "ni4c_methods": ["ni4c-paper", "ni4c"],
                              "ni4c_n_train": [300, 1_000, 2_000],
                              "ppo_steps": [10_000, 30_000]},
        "random_weights": {"seeds": [0, 1], "grid": 15, "starts": 12, "seconds": 10.0},
        "alpha": {"method": "ni4c-paper", "factors": [0.25, 1.0, 4.0], "plants": "all"},
        "depth": {"method": "ni4c-paper", "depths": [2, 3], "plants": [TWO_LINK, VEHICLE]},
        "algorithm2": {"rounds": 2, "n_per_round": 1_000, "n_val": 500, "epochs": 20,
                       "initial_scale": 0.3, "roa_n": 300, "roa_horizon": 10.0},
        "mc_dropout": {"p": 0.2, "n_mc": 20, "grid": 21, "n_train": 1_000, "n_val": 500,
                       "epochs": 20, "initial_scale": 0.3},
        "tracking": {"methods": ["ni4c-paper", "ni4c", "lqr", "ppo"], "seconds": 6.0},
    },
    "tiny": {
        "sample_efficiency": {"plants": [TWO_LINK, CART_POLE], "ni4c_methods": ["ni4c"],
                              "ni4c_n_train": [100, 300], "ppo_steps": [512]},
        "random_weights": {"seeds": [0], "grid": 9, "starts": 6, "seconds": 4.0},
        "alpha": {"method": "ni4c-paper", "factors": [0.25, 1.0], "plants": "all"},
        "depth": {"method": "ni4c-paper", "depths": [2, 3], "plants": [TWO_LINK]},
        "algorithm2": {"rounds": 2, "n_per_round": 200, "n_val": 100, "epochs": 2,
                       "initial_scale": 0.3, "roa_n": 50, "roa_horizon": 2.0},
        "mc_dropout": {"p": 0.2, "n_mc": 4, "grid": 5, "n_train": 200, "n_val": 100,
                       "epochs": 2, "initial_scale": 0.3},
        "tracking": {"methods": ["ni4c-paper", "ni4c", "lqr"], "seconds": 1.0},
    },
}


def suite_plants_methods(name: str) -> tuple[list[tuple[str, dict[str, Any]]], list[str]]:
    """The head-to-head plants ``[(env_id, kwargs), ...]`` and methods of suite ``name``."""
    if name != "paper":
        raise ValueError(f"unknown suite {name!r}; known: {SUITE_NAMES}")
    return copy.deepcopy(PAPER_PLANTS), list(PAPER_METHODS)


def suite_default_out(name: str, level: str) -> str:
    """Default ``--out`` of a suite run (see the module docstring)."""
    return "benchmarks/results/paper" if level == "paper" else f"results/{name}-{level}"


def study_settings(name: str, level: str) -> dict[str, Any]:
    """The settings of study ``name`` at budget ``level`` (a fresh copy)."""
    return copy.deepcopy(_STUDIES[level][name])
