"""The registry of controller-learning methods, and the one protocol `ni4c-bench` calls them by.

Every registered method follows `Method` (below); the bench calls exactly that interface and
nothing else (no signature inspection). ``register_method("mine", MyMethod)`` makes a class that
follows it available to ``ni4c-bench --method mine``.

Transitional adapter
--------------------
The built-ins (``ni4c``: `ni4c_learn.NI4C`, ``lqr``: `baselines.lqr.LQR`, ``ppo``:
`baselines.ppo.PPO`) are being moved to this protocol by their owners. Until a built-in class
implements it natively (its ``fit`` takes the keyword-only ``log_dir`` and ``quiet`` and the class
has ``option_names``), `get_method` returns it wrapped in a small adapter (`_BuiltinAdapter`)
that maps ``log_dir`` / ``quiet`` to the class's current arguments (NI4C: ``tensorboard`` /
``progress``; PPO: ``tensorboard_log``; LQR writes no logs and prints nothing) and adds
``plant_samples`` and ``option_names``. Once a class implements the protocol it is returned
as is; the adapter is then dead code to delete.
"""

from __future__ import annotations

import importlib
import inspect
import os
from collections.abc import Callable
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

__all__ = ["Method", "register_method", "get_method", "available_methods", "check_method"]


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
        raise TypeError(f"{name} does not follow baselines.registry.Method: missing "
                        f"{', '.join(missing)} (see the Method protocol's docstring)")


# ------------------------------------------------------------------ the transitional adapter
def _native(cls: type) -> bool:
    """Whether a built-in class already implements the protocol (then it is not wrapped)."""
    try:
        params = inspect.signature(cls.fit).parameters
    except (TypeError, ValueError):
        return False
    kw_only = {n for n, p in params.items() if p.kind is p.KEYWORD_ONLY}
    return {"log_dir", "quiet"} <= kw_only and callable(getattr(cls, "option_names", None))


def _init_names(cls: type) -> set[str]:
    params = inspect.signature(cls.__init__).parameters
    return {n for n, p in params.items()
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)} - {"self", "env", "seed",
                                                                      "env_or_id"}


class _BuiltinAdapter:
    """Wraps a built-in whose class does not yet follow `Method` (see the module docstring)."""

    inner_path: ClassVar[str] = ""

    def __init__(self, env: Any, seed: int = 0, **options: Any) -> None:
        self._inner = self.inner_class()(env, seed=seed, **options)

    @classmethod
    def inner_class(cls) -> type:
        module, attr = cls.inner_path.split(":")
        return getattr(importlib.import_module(module), attr)

    @classmethod
    def _wrap(cls, inner: Any) -> _BuiltinAdapter:
        obj = cls.__new__(cls)
        obj._inner = inner
        return obj

    def __getattr__(self, name: str) -> Any:
        if name == "_inner":  # not yet set (unpickling)
            raise AttributeError(name)
        return getattr(self._inner, name)

    def _fit_kwargs(self, log_dir: str | None, quiet: bool) -> dict[str, Any]:
        return {}

    def fit(self, *, log_dir: str | None = None, quiet: bool = False, **budget: Any) -> Any:
        self._inner.fit(**budget, **self._fit_kwargs(log_dir, quiet))
        return self

    def policy(self, x: np.ndarray) -> np.ndarray:
        return self._inner.policy(x)

    def save(self, path: str | os.PathLike) -> None:
        self._inner.save(path)

    @classmethod
    def load(cls, path: str | os.PathLike, env: Any) -> _BuiltinAdapter:
        return cls._wrap(cls.inner_class().load(path, env))

    @classmethod
    def option_names(cls) -> set[str]:
        return _init_names(cls.inner_class())

    @property
    def plant_samples(self) -> int:
        inner = self._inner
        own = getattr(inner, "plant_samples", None)
        if own is not None:
            return int(own)
        return int(inner.samples_used) + int(getattr(inner, "tuning_steps", 0) or 0)


class _NI4CAdapter(_BuiltinAdapter):
    inner_path = "ni4c_learn:NI4C"

    def _fit_kwargs(self, log_dir: str | None, quiet: bool) -> dict[str, Any]:
        kw: dict[str, Any] = {"tensorboard": log_dir}
        if quiet:
            kw["progress"] = False
        return kw

    @classmethod
    def option_names(cls) -> set[str]:
        from ni4c_learn import NI4CConfig

        return set(NI4CConfig.field_names())


class _PPOAdapter(_BuiltinAdapter):
    inner_path = "baselines.ppo:PPO"

    def _fit_kwargs(self, log_dir: str | None, quiet: bool) -> dict[str, Any]:
        return {"tensorboard_log": log_dir} if log_dir is not None else {}

    @classmethod
    def option_names(cls) -> set[str]:
        from baselines import ppo

        hp = set(ppo.PPO_COMMON) | set(ppo._BASE) | set(ppo._POLICY_KEYS)
        for d in ppo.PPO_DEFAULTS.values():
            hp |= set(d)
        return (_init_names(ppo.PPO) - {"env_kwargs"}) | hp | {"lr_schedule"}


class _LQRAdapter(_BuiltinAdapter):
    inner_path = "baselines.lqr:LQR"


# ----------------------------------------------------------------------------- the registry
_BUILTIN: dict[str, type[_BuiltinAdapter]] = {
    "ni4c": _NI4CAdapter,
    "lqr": _LQRAdapter,
    "ppo": _PPOAdapter,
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
    if not key.isidentifier():
        raise ValueError(f"method name must be an identifier, got {name!r}")
    check_method(factory)
    if (key in _METHODS or key in _BUILTIN) and not overwrite:
        raise ValueError(f"method {key!r} is already registered; pass overwrite=True to replace it")
    _METHODS[key] = factory


def get_method(name: str) -> Callable[..., Any]:
    """The factory registered as ``name`` (built-ins are imported on first use).

    A built-in whose class does not yet implement `Method` comes wrapped in its adapter.
    """
    key = name.lower()
    if key not in _METHODS and key in _BUILTIN:
        adapter = _BUILTIN[key]
        cls = adapter.inner_class()
        _METHODS[key] = cls if _native(cls) else adapter
    if key not in _METHODS:
        raise ValueError(f"unknown method {name!r}; available: {available_methods()}")
    return _METHODS[key]


def is_builtin(name: str) -> bool:
    """Whether ``name`` is a built-in (importable by name in any worker) and not overridden."""
    key = name.lower()
    return key in _BUILTIN and (key not in _METHODS or _METHODS[key] is _BUILTIN[key]
                                or _native_builtin(key))


def _native_builtin(key: str) -> bool:
    try:
        return _METHODS[key] is _BUILTIN[key].inner_class()
    except Exception:  # noqa: BLE001
        return False


def available_methods() -> list[str]:
    """Names accepted by `get_method`, built-ins first."""
    return list(_BUILTIN) + sorted(k for k in _METHODS if k not in _BUILTIN)
