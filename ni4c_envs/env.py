"""`ControlEnv` and `ControlVectorEnv`: any `ControlSystem` as a Gymnasium environment."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ni4c_envs.system import ControlSystem, as_batch, rk4_step, wrap_angles

__all__ = ["ControlEnv", "ControlVectorEnv", "PlantEnv", "PlantVectorEnv", "control_env"]

DEFAULT_HORIZON = 200  # the paper's RL episode length (steps); also the registered limit


def control_env(env: Any, need_f: bool = True) -> tuple[Any, ControlSystem]:
    """``(env.unwrapped, its ControlSystem)`` of an ni4c env, or a ValueError naming what lacks.

    The one check that an object is a plant of this suite: ``env.unwrapped.system`` is a
    `ControlSystem` and, with ``need_f``, ``env.unwrapped.f`` is its black-box vector field.
    A bare `ControlSystem` is accepted where ``need_f`` is False (the judge simulates it)."""
    if isinstance(env, ControlSystem) and not need_f:
        return env, env
    base = getattr(env, "unwrapped", env)
    system = getattr(base, "system", None)
    if not isinstance(system, ControlSystem) or (need_f and not callable(getattr(base, "f", None))):
        wanted = "env.unwrapped.system and env.unwrapped.f" if need_f else (
            "a ControlSystem, or env.unwrapped.system")
        raise ValueError(f"expected an ni4c ControlEnv ({wanted}), got {type(env).__name__}")
    return base, system


def _spaces(system: ControlSystem) -> tuple[spaces.Box, spaces.Box]:
    low, high = system.state_bounds.copy()
    for i in system.angle_indices:
        low[i], high[i] = -np.pi, np.pi
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError(
            f"{system.name}: state_bounds must be finite outside angle coordinates "
            "(the observation space is the box X)"
        )
    obs = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
    act = spaces.Box(
        system.u_low.astype(np.float32), system.u_high.astype(np.float32), dtype=np.float32
    )
    return obs, act


class _ControlCore:
    """What the single and the vector env share: black-box queries, reward, termination."""

    system: ControlSystem
    query_count: int
    penalty_horizon: int

    def _init_core(self, system: ControlSystem, penalty_horizon: int) -> None:
        if not isinstance(system, ControlSystem):
            raise TypeError(f"system must be a ControlSystem, got {type(system).__name__}")
        if int(penalty_horizon) < 1:
            raise ValueError(f"penalty_horizon must be >= 1, got {penalty_horizon}")
        self.system = system
        self.query_count = 0
        self.penalty_horizon = int(penalty_horizon)
        self.terminal_penalty = system.worst_step_cost() * system.dt * self.penalty_horizon

    def f(self, x: Any, u: Any) -> np.ndarray:
        """The controlled vector field ``f(x, u) = dx/dt`` (black-box query, counted).

        Parameters
        ----------
        x : array_like, shape (nx,) or (B, nx)
        u : array_like, shape (nu,) or (B, nu)

        Returns
        -------
        numpy.ndarray, shape (nx,) or (B, nx)
            Each evaluated state adds one to ``query_count``.
        """
        out = self.system.dynamics(x, u)
        self.query_count += 1 if out.ndim == 1 else out.shape[0]
        return out

    def _counted_f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        self.query_count += x.shape[0]
        return self.system.checked_f(x, u)

    def _advance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """RK4 over one dt with ``u`` held; every stage counts as a query."""
        x_next = rk4_step(self._counted_f, x, u, self.system.dt)
        return wrap_angles(x_next, self.system.angle_indices)

    def _reward(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        sys = self.system
        du = u - sys.u_eq
        cost = sys.lyapunov(x) + np.einsum("bi,ij,bj->b", du, sys.R, du)
        return -cost * sys.dt

    def _observe(self, x: np.ndarray) -> np.ndarray:
        """The state as float32, clipped to the Box (only a terminal state ever needs the clip)."""
        obs_space = getattr(self, "single_observation_space", None) or self.observation_space
        return np.clip(x, obs_space.low, obs_space.high).astype(np.float32)

    def _parse_actions(self, action: Any, batch: int) -> np.ndarray:
        u = np.asarray(action, dtype=np.float64).reshape(batch, -1) if np.ndim(action) else None
        if u is None or u.shape[1] != self.system.action_dim:
            raise ValueError(
                f"action must have shape ({self.system.action_dim},) per env, "
                f"got {np.shape(action)}"
            )
        if not np.isfinite(u).all():
            raise ValueError("action contains NaN or inf")
        return self.system.clip_action(u)

    def _initial_states(self, rng: np.random.Generator, n: int, options: dict | None) -> np.ndarray:
        options = options or {}
        unknown = set(options) - {"state", "region"}
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; expected 'state' or 'region'"
            )
        if "state" in options:
            x0, _ = as_batch(options["state"], self.system.state_dim, "options['state']")
            if x0.shape[0] not in (1, n):
                raise ValueError(
                    f"options['state'] must have shape ({self.system.state_dim},) or "
                    f"({n}, {self.system.state_dim}), got {np.shape(options['state'])}"
                )
            return wrap_angles(np.repeat(x0, n // x0.shape[0], axis=0), self.system.angle_indices)
        return self.system.sample(rng, n, options.get("region", "train"))


class ControlEnv(_ControlCore, gym.Env):
    """A Gymnasium environment around any :class:`~ni4c_envs.ControlSystem`.

    ## Description
    Continuous-time plant ``dx/dt = f(x, u)`` sampled every ``system.dt`` seconds: the action is
    held over the step (zero-order hold) and the state advanced by one classical RK4 step;
    angle coordinates are wrapped to [-pi, pi) afterwards.

    ## Action Space
    ``Box(u_low, u_high)`` in physical units; actions outside are clipped to the bound.

    ## Observation Space
    The state as ``float32`` in ``Box(X)`` (angles in [-pi, pi]). The exact float64 state is
    ``info["state"]``. On the step that leaves X the observation is clipped to the Box.

    ## Rewards
    ``-(e^T Q e + (u - u_eq)^T R (u - u_eq)) * dt`` with ``e`` the error coordinates. Leaving X
    terminates with an extra ``-worst_cost * dt * penalty_horizon`` (the cost of sitting at the
    worst state of X with the worst input for a whole episode), so failing early never pays.

    ## Starting State
    Uniform in ``train_region`` (``self.np_random``). ``options={"region": "roa"}`` draws from
    ``roa_region``; ``options={"state": x0}`` starts exactly at ``x0``.

    ## Episode End
    Terminated when the state leaves X (or becomes non-finite); truncation by the registered
    ``max_episode_steps`` (200).

    ## Arguments
    ``system`` (ControlSystem), ``render_mode`` (``None`` or ``"rgb_array"``),
    ``penalty_horizon`` (steps used to size the terminal penalty, default 200).

    ## Black-box API
    ``env.unwrapped.f(x, u)`` evaluates the vector field (batched); ``query_count`` counts every
    evaluated state, the four RK4 stages of a step included. ``env.unwrapped.system`` is the
    description.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        system: ControlSystem,
        render_mode: str | None = None,
        penalty_horizon: int = DEFAULT_HORIZON,
    ) -> None:
        self._init_core(system, penalty_horizon)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / system.dt))}
        self.observation_space, self.action_space = _spaces(system)
        self.state: np.ndarray | None = None
        self._renderer = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.state = self._initial_states(self.np_random, 1, options)[0]
        return self._observe(self.state), {"state": self.state.copy()}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        u = self._parse_actions(action, 1)
        x_next = self._advance(self.state[None, :], u)
        reward = float(self._reward(self.state[None, :], u)[0])
        terminated = not bool(self.system.in_bounds(x_next)[0])
        if terminated:
            reward -= self.terminal_penalty
            x_next = np.nan_to_num(x_next, nan=1e300, posinf=1e300, neginf=-1e300)
        self.state = x_next[0]
        info = {"state": self.state.copy(), "action": u[0]}
        return self._observe(self.state), reward, terminated, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if self.state is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            from ni4c_envs.rendering import Renderer

            self._renderer = Renderer(self.system, self.draw)
        return self._renderer(self.state)

    def draw(self, ax: Any, state: np.ndarray) -> None:
        """Draw ``state`` on a matplotlib axes; plants override this with a picture of themselves.

        The default draws each coordinate as a bar relative to its bound in X.
        """
        from ni4c_envs.rendering import draw_state_bars

        draw_state_bars(ax, self.system, state)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class ControlVectorEnv(_ControlCore, VectorEnv):
    """``num_envs`` copies of a `ControlSystem` stepped together in one numpy call.

    Same dynamics, reward, termination and reset options as `ControlEnv` (``options["state"]``
    may be ``(num_envs, nx)``). Autoreset: Gymnasium's next-step mode, as in its CartPole
    vector env: the step after an episode ends resets that sub-env and returns reward 0.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        system: ControlSystem,
        num_envs: int = 1,
        max_episode_steps: int = DEFAULT_HORIZON,
        penalty_horizon: int = DEFAULT_HORIZON,
        render_mode: str | None = None,
    ) -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if render_mode is not None:
            raise ValueError("the vector env does not render; use ControlEnv for rgb_array")
        self._init_core(system, penalty_horizon)
        self.num_envs = int(num_envs)
        self.max_episode_steps = int(max_episode_steps)
        self.render_mode = None
        self.single_observation_space, self.single_action_space = _spaces(system)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.state = np.zeros((self.num_envs, system.state_dim))
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self.prev_done = np.zeros(self.num_envs, dtype=bool)
        self._reset_options: dict | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._reset_options = {k: v for k, v in (options or {}).items() if k == "region"}
        self.state = self._initial_states(self.np_random, self.num_envs, options)
        self.steps[:] = 0
        self.prev_done[:] = False
        return self._observe(self.state), {"state": self.state.copy()}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        u = self._parse_actions(actions, self.num_envs)
        x_next = self._advance(self.state, u)
        reward = self._reward(self.state, u)
        terminated = ~self.system.in_bounds(x_next)
        reward[terminated] -= self.terminal_penalty
        x_next = np.nan_to_num(x_next, nan=1e300, posinf=1e300, neginf=-1e300)
        self.steps += 1
        truncated = (self.steps >= self.max_episode_steps) & ~terminated

        done = self.prev_done
        if done.any():
            x_next[done] = self._initial_states(
                self.np_random, int(done.sum()), self._reset_options
            )
            self.steps[done] = 0
            reward[done] = 0.0
            terminated[done] = False
            truncated[done] = False
        self.prev_done = terminated | truncated
        self.state = x_next
        return self._observe(x_next), reward, terminated, truncated, {"state": x_next.copy()}


def _plant_factory(cls: type) -> Callable[..., ControlSystem]:
    make = getattr(cls, "make_system", None)
    if make is None:
        raise TypeError(
            f"{cls.__name__} must set make_system = staticmethod(<the plant's make_*_system>)"
        )
    return make


class PlantEnv(ControlEnv):
    """A registered plant's env: the `ControlEnv` of ``make_system(**kwargs)``.

    A plant module sets ``make_system = staticmethod(make_<plant>_system)`` on its subclass
    (and overrides `draw`); every keyword other than ``render_mode`` and ``penalty_horizon``
    is a physical constant that goes to ``make_system``, where invalid values raise.

    Parameters
    ----------
    render_mode : {None, "rgb_array"}
    penalty_horizon : int, keyword-only
        Steps used to size the terminal penalty (see `ControlEnv`).
    **kwargs
        The plant's constants, passed to ``make_system``.
    """

    make_system: ClassVar[Callable[..., ControlSystem]]

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        penalty_horizon: int = DEFAULT_HORIZON,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            _plant_factory(type(self))(**kwargs),
            render_mode=render_mode,
            penalty_horizon=penalty_horizon,
        )


class PlantVectorEnv(ControlVectorEnv):
    """A registered plant's batched env: ``num_envs`` copies of ``make_system(**kwargs)``.

    The ``vector_entry_point`` of every registered id is a subclass that only sets
    ``make_system = staticmethod(make_<plant>_system)``; keywords are those of the plant's
    `PlantEnv` plus ``num_envs`` and ``max_episode_steps``.

    Parameters
    ----------
    num_envs : int
        Number of copies stepped together.
    max_episode_steps : int
        Truncation limit of every sub-env (default 200, the registered limit).
    render_mode : None
        The vector env does not render.
    penalty_horizon, **kwargs
        As for `PlantEnv`.
    """

    make_system: ClassVar[Callable[..., ControlSystem]]

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int = DEFAULT_HORIZON,
        render_mode: str | None = None,
        *,
        penalty_horizon: int = DEFAULT_HORIZON,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            _plant_factory(type(self))(**kwargs),
            num_envs=num_envs,
            max_episode_steps=max_episode_steps,
            penalty_horizon=penalty_horizon,
            render_mode=render_mode,
        )
