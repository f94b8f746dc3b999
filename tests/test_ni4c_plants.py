"""Small user-defined plants (``ControlEnv(ControlSystem(...))``) for the NI4C tests."""

from __future__ import annotations

import numpy as np
import pytest

from ni4c_envs import ControlEnv, ControlSystem


def double_integrator(u_low=-1.0, u_high=1.0, u_eq=0.0) -> ControlEnv:
    """x = (p, v), p' = v, v' = u - u_eq (so that u_eq is the equilibrium input)."""

    def f(x, u):
        return np.stack([x[:, 1], u[:, 0] - u_eq], axis=1)

    return ControlEnv(
        ControlSystem(
            name="double_integrator",
            state_dim=2,
            action_dim=1,
            dt=0.05,
            f=f,
            state_bounds=[[-5, -5], [5, 5]],
            train_region=[[-1, -1], [1, 1]],
            Q=[1.0, 0.5],
            alpha=0.5,
            u_low=u_low,
            u_high=u_high,
            u_eq=u_eq,
        )
    )


def inverted_pendulum(umax: float = 3.0) -> ControlEnv:
    """x = (theta, omega) from upright, theta'' = sin(theta) * 9.81 - 0.1 omega + 4 u."""

    def f(x, u):
        return np.stack([x[:, 1], 9.81 * np.sin(x[:, 0]) - 0.1 * x[:, 1] + 4.0 * u[:, 0]], axis=1)

    return ControlEnv(
        ControlSystem(
            name="inverted_pendulum",
            state_dim=2,
            action_dim=1,
            dt=0.01,
            f=f,
            state_bounds=[[-np.pi, -8], [np.pi, 8]],
            train_region=[[-1, -3], [1, 3]],
            Q=[1.0, 0.1],
            alpha=0.5,
            u_low=-umax,
            u_high=umax,
            angle_indices=[0],
        )
    )


def tracking_integrator() -> ControlEnv:
    """An exogenous phase coordinate: x = (e, phase), e' = -0.2 e + sin(phase) * 0 + u, phase' = 1.

    V acts only on e (error_indices=[0]); the policy sees both.
    """

    def f(x, u):
        return np.stack(
            [0.5 * x[:, 0] + 0.3 * np.sin(x[:, 1]) * x[:, 0] + u[:, 0], np.ones(len(x))], axis=1
        )

    return ControlEnv(
        ControlSystem(
            name="tracking_integrator",
            state_dim=2,
            action_dim=1,
            dt=0.05,
            f=f,
            state_bounds=[[-5, -np.pi], [5, np.pi]],
            train_region=[[-1, -np.pi], [1, np.pi]],
            Q=[1.0],
            alpha=0.5,
            u_low=-2.0,
            u_high=2.0,
            angle_indices=[1],
            error_indices=[0],
        )
    )


def zero_row_plant() -> ControlEnv:
    """Vehicle-like: row 2 of f(x, 0) is identically zero (heading rate without steering)."""

    def f(x, u):
        return np.stack([np.sin(x[:, 1]), 2.0 * np.tan(u[:, 0])], axis=1)

    return ControlEnv(
        ControlSystem(
            name="zero_row",
            state_dim=2,
            action_dim=1,
            dt=0.05,
            f=f,
            state_bounds=[[-3, -np.pi], [3, np.pi]],
            train_region=[[-1, -0.8], [1, 0.8]],
            Q=[0.96, 0.04],
            alpha=0.05,
            u_low=-np.pi / 6,
            u_high=np.pi / 6,
            angle_indices=[1],
        )
    )


@pytest.mark.parametrize(
    "make", [double_integrator, inverted_pendulum, tracking_integrator, zero_row_plant]
)
def test_helper_plants_are_valid(make):
    env = make()
    sys_ = env.unwrapped.system
    assert np.allclose(sys_.dynamics(sys_.x_eq, sys_.u_eq)[list(sys_.error_indices)], 0.0)
