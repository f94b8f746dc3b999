"""A small registry of controller-learning methods, so `ni4c-bench` treats every method alike.

A method is a class (or factory) called as ``Method(env, seed=0, **kwargs)`` whose instances have
``fit(**fit_kwargs)``, ``policy(x) -> u`` (numpy, (B, nx) -> (B, nu), physical units),
``save(path)``, a classmethod ``load(path, env)``, and after ``fit`` the attributes
``samples_used`` (black-box queries or env steps spent on learning) and ``learning_curves``
(``dict[str, list[float]]``, may be empty).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

__all__ = ["register_method", "get_method", "available_methods"]

_BUILTIN = {
    "ni4c": "ni4c_learn:NI4C",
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
    factory : callable
        ``factory(env, seed=0, **kwargs)`` returning an object with the method interface.
    overwrite : bool
        Replace an existing registration instead of raising.
    """
    key = name.lower()
    if not key.isidentifier():
        raise ValueError(f"method name must be an identifier, got {name!r}")
    if not callable(factory):
        raise ValueError("factory must be callable as factory(env, seed=..., **kwargs)")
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


def available_methods() -> list[str]:
    """Names accepted by `get_method`, built-ins first."""
    return list(_BUILTIN) + sorted(k for k in _METHODS if k not in _BUILTIN)
