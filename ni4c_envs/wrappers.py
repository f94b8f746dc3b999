"""Wrappers that expose the black-box queries NI4C's data needs."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["ZeroInputQuery"]


class ZeroInputQuery(gym.Wrapper):
    """Adds ``f0(x) = f(x, 0)``, the autonomous vector field, to any ni4c env.

    The query goes through ``env.unwrapped.f`` and so counts in ``env.unwrapped.query_count``.
    Reachable through the wrapper stack with ``env.get_wrapper_attr("f0")``.

    Examples
    --------
    >>> import gymnasium as gym, ni4c_envs
    >>> from ni4c_envs.wrappers import ZeroInputQuery
    >>> env = ZeroInputQuery(gym.make("NLinkPendulum-v0", n=2))
    >>> env.f0([[0.1, 0.0, 0.0, 0.0]]).shape
    (1, 4)
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        if not hasattr(env.unwrapped, "system") or not hasattr(env.unwrapped, "f"):
            raise TypeError("ZeroInputQuery needs an ni4c ControlEnv (env.unwrapped.f and .system)")

    def f0(self, x: Any) -> np.ndarray:
        """``f(x, 0)`` for (nx,) or (B, nx) states; counted as black-box queries."""
        base = self.env.unwrapped
        x_arr = np.asarray(x, dtype=np.float64)
        zeros = np.zeros(x_arr.shape[:-1] + (base.system.action_dim,))
        return base.f(x_arr, zeros)
