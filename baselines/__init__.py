"""Baseline controllers judged by the same ROA estimator as NI4C: `LQR` and `PPO`.

``from baselines import LQR, PPO`` (imported lazily: PPO pulls in stable-baselines3 and torch).
Add your own method with ``register_method("name", factory)``; ``get_method("lqr")`` returns the
class the bench uses.
"""

from __future__ import annotations

from typing import Any

from baselines.registry import available_methods, get_method, register_method

__all__ = ["LQR", "PPO", "register_method", "get_method", "available_methods"]


def __getattr__(name: str) -> Any:
    if name == "LQR":
        from baselines.lqr import LQR

        return LQR
    if name == "PPO":
        from baselines.ppo import PPO

        return PPO
    raise AttributeError(f"module 'baselines' has no attribute {name!r}")
