"""The registry of controller-learning methods, and the one protocol `ni4c-bench` calls them by.

Every registered method follows `Method` (below); the bench calls exactly that interface and
nothing else (no signature inspection). ``register_method("mine", MyMethod)`` makes a class that
follows it available to ``ni4c-bench --method mine``.
"""

from __future__ import annotations

import importlib
import inspect
import os
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Method", "register_method", "get_method", "available_methods", "check_method",
           "is_builtin"]


@runtime_checkable
class Method(Protocol):
    """What `ni4c-bench` requires of a registered method (a class, or a factory object).

    Construction
        ``factory(env, seed=0, **options)``: ``env`` a Gymnasium ni4c env (``env.unwrapped.system``
        is its `ni4c_envs.ControlSystem`), ``seed`` seeds everything the method draws, ``options``
        constructor options (a subset of `option_names`).
    ``fit(self, *, log_dir=None, quiet=False, **budget) -> self``
        Learn within ``budget`` (e.g. ``n_train``/``epochs``, ``total_timesteps``); ``log_dir`` is
        a TensorBoard folder to write to (None: no logs); ``quiet=True`` silences progress bars
        and prints (several workers share a terminal).
    ``policy(x) -> u``
        numpy ``(B, nx) -> (B, nu)`` in physical units.
    ``save(path)`` / classmethod ``load(path, env)``
        ``path`` is a file stem; ``save`` may write several files next to / under it; ``load``
        returns an object with ``policy`` equal to the saved one.
    Attributes after ``fit`` (and after ``load``)
        ``samples_used`` (black-box queries / env steps spent on the data it learns from),
        ``plant_samples`` (every true-plant sample: data plus selection/tuning simulation),
        ``fit_seconds`` (wall time of ``fit``), ``learning_curves`` (``dict[str, list[float]]``,
        may be empty).
    classmethod ``option_names() -> set[str]``
        The constructor options accepted (the bench validates budgets and sweeps against it).
    """

    samples_used: int
    plant_samples: int
    fit_seconds: float
    learning_curves: dict[str, list[float]]

    def fit(self, *, log_dir: str | None = None, quiet: bool = False, **budget: Any) -> Method:
        ...

    def policy(self, x: np.ndarray) -> np.ndarray:
        ...

    def save(self, path: str | os.PathLike) -> None:
        ...

    @classmethod
    def load(cls, path: str | os.PathLike, env: Any) -> Method:
        ...

    @classmethod
    def option_names(cls) -> set[str]:
        ...


_INSTANCE_METHODS = ("fit", "policy", "save")
_CLASS_METHODS = ("load", "option_names")


def check_method(factory: Any) -> None:
    """Raise `TypeError` naming what ``factory`` lacks of the `Method` protocol.

    ``load`` and ``option_names`` are required of every factory; ``fit``, ``policy`` and ``save``
    are checked on classes (a factory function's instances cannot be checked before it runs).
    """
    if not callable(factory):
        raise TypeError("a method must be callable as factory(env, seed=..., **options)")
    missing = [n for n in _CLASS_METHODS if not callable(getattr(factory, n, None))]
    if inspect.isclass(factory):
        missing += [n for n in _INSTANCE_METHODS if not callable(getattr(factory, n, None))]
    if missing:
        name = getattr(factory, "__qualname__", repr(factory))
        raise TypeError(f"{name} does not follow ni4c_learn.judge.methods.Method: missing "
                        f"{', '.join(missing)} (see the Method protocol's docstring)")


# ----------------------------------------------------------------------------- the registry
_BUILTIN = {
    "ni4c": "ni4c_learn:NI4C",
    "ni4c-paper": "ni4c_learn.agent:PaperNI4C",
    "lqr": "baselines.lqr:LQR",
    "ppo": "baselines.ppo:PPO",
}
_METHODS: dict[str, Callable[..., Any]] = {}


def register_method(name: str, factory: Callable[..., Any], overwrite: bool = False) -> None:
    """Make ``factory`` available to `ni4c-bench --method NAME`.

    Parameters
    ----------
    name : str
        Lower-case method name, e.g. ``"mymethod"``.
    factory : class or factory object
        Follows `Method` (checked by `check_method`: `TypeError` names what is missing).
    overwrite : bool
        Replace an existing registration instead of raising.
    """
    key = name.lower()
    if not key.replace("-", "_").isidentifier():
        raise ValueError(f"method name must be an identifier (hyphens allowed), got {name!r}")
    check_method(factory)
    if (key in _METHODS or key in _BUILTIN) and not overwrite:
        raise ValueError(f"method {key!r} is already registered; pass overwrite=True to replace it")
    _METHODS[key] = factory


def get_method(name: str) -> Callable[..., Any]:
    """The factory registered as ``name`` (built-ins are imported on first use)."""
    key = name.lower()
    if key not in _METHODS and key in _BUILTIN:
        module, attr = _BUILTIN[key].split(":")
        _METHODS[key] = getattr(importlib.import_module(module), attr)
    if key not in _METHODS:
        raise ValueError(f"unknown method {name!r}; available: {available_methods()}")
    return _METHODS[key]


def is_builtin(name: str) -> bool:
    """Whether ``name`` is a built-in that was not replaced (a worker can import it by name)."""
    key = name.lower()
    if key not in _BUILTIN:
        return False
    if key not in _METHODS:
        return True
    module, attr = _BUILTIN[key].split(":")
    return getattr(importlib.import_module(module), attr, None) is _METHODS[key]


def available_methods() -> list[str]:
    """Names accepted by `get_method`, built-ins first."""
    return list(_BUILTIN) + sorted(k for k in _METHODS if k not in _BUILTIN)
