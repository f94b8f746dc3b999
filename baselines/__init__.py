"""Baseline controllers judged by the same ROA estimator as NI4C: `LQR` and `PPO`.

``from baselines import LQR, PPO`` (imported lazily: PPO pulls in stable-baselines3 and torch).
Add your own method with ``register_method("name", factory)``; ``get_method("lqr")`` returns the
class the bench uses. Both baselines follow `ni4c_learn.judge.methods.Method`:
``Method(env, seed=0, **options)`` (``Method.option_names()`` lists the options),
``fit(*, log_dir=None, quiet=False, **budget)``, ``policy``, ``save`` / ``load`` (pickle-free
files) and ``samples_used``, ``plant_samples``, ``fit_seconds``, ``learning_curves``.
`baselines.callbacks` holds PPO's SB3 callbacks, `baselines.ppo_files` its file format,
`baselines.lqr_files` LQR's, `baselines.model_files` what both folders share (the plant's
signature, typed JSON fields, the files' sha256, the folder written as one unit).
"""

from __future__ import annotations

from typing import Any

from ni4c_learn.judge.methods import available_methods, get_method, register_method

__all__ = ["LQR", "PPO", "register_method", "get_method", "available_methods"]


def __getattr__(name: str) -> Any:
    if name == "LQR":
        from baselines.lqr import LQR

        return LQR
    if name == "PPO":
        from baselines.ppo import PPO

        return PPO
    raise AttributeError(f"module 'baselines' has no attribute {name!r}")
