"""Wheeled-vehicle path following (``VehiclePath-v0``): a kinematic bicycle in path-error form.

Kinematics (world frame, front-axle reference point ``(X, Y)``, body heading ``psi``, speed
``v`` of the front wheel, steering angle ``delta``, wheelbase ``L``)::

    X' = v cos(psi + delta),   Y' = v sin(psi + delta),   psi' = v sin(delta) / L

(the last from the rear wheel rolling without side slip). Relative to a path with signed
curvature ``kappa`` (a straight line for ``kappa = 0``, else a circle of radius ``1/|kappa|``,
``kappa > 0`` turning left), with ``d_e`` the signed distance of the front axle to the nearest
path point (positive to the left of the path) and ``theta_e = psi - (path tangent angle)``::

    d_e'     = v sin(theta_e + delta)
    theta_e' = v sin(delta) / L - v kappa cos(theta_e + delta) / (1 - kappa d_e)

Derivation for the circle (centre ``c``, radius ``R = 1/kappa``, front axle at distance
``r = R - d_e`` from ``c`` at polar angle ``phi``, tangent angle ``phi + pi/2``):
``r' = v cos(psi + delta - phi) = -v sin(theta_e + delta)`` and
``phi' = v sin(psi + delta - phi) / r = v kappa cos(theta_e + delta) / (1 - kappa d_e)``;
``theta_e' = psi' - phi'``. The straight line is the limit ``kappa -> 0``. On the path
(``d_e = 0``) the equilibrium is ``theta_e + delta = 0`` and ``sin(delta) = kappa L``, i.e.
``u_eq = arcsin(kappa L)`` and ``x_eq = [0, -u_eq]``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ni4c_envs.env import PlantEnv, PlantVectorEnv
from ni4c_envs.system import ControlSystem

__all__ = ["make_vehicle_path_system", "VehiclePathEnv", "VehiclePathVectorEnv"]

DEFAULT_Q = (0.96, 0.04)
CROSSTRACK_MAX = 3.0  # X: |d_e| <= 3 m
HEADING_MAX = np.pi / 2  # X: |theta_e| <= pi/2 (beyond: driving away from the path)
EQ_STEER_FRACTION = 0.5  # |u_eq| may use at most this fraction of the steering bound


def _positive(value: Any, name: str) -> float:
    val = float(value)
    if not (np.isfinite(val) and val > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return val


def make_vehicle_path_system(
    speed: float = 2.0,
    wheelbase: float = 1.0,
    curvature: float = 0.0,
    steer_max: float = np.pi / 6,
    dt: float = 0.01,
    Q: Any = None,
    alpha: float = 0.05,
) -> ControlSystem:
    """Path-following error dynamics of a kinematic bicycle as a `ControlSystem`.

    State ``[d_e, theta_e]``: crosstrack error of the front axle (m, positive left of the path)
    and heading error to the path tangent (rad, *not* wrapped). Action: steering angle
    ``delta`` (rad), ``|delta| <= steer_max``.

    Parameters
    ----------
    speed : float
        Front-wheel speed ``v`` (m/s), > 0 (forward driving).
    wheelbase : float
        Front-to-rear axle distance ``L`` (m), > 0.
    curvature : float
        Signed path curvature ``kappa`` (1/m): 0 is a straight line, ``kappa > 0`` a circle of
        radius ``1/kappa`` turning left, ``kappa < 0`` turning right. It must keep the
        equilibrium steering ``|arcsin(kappa L)|`` within half the steering bound and the circle
        radius above the crosstrack bound (``3 |kappa| < 1``).
    steer_max : float
        Steering bound (rad), in (0, pi/2).
    dt : float
        Control period (s).
    Q : array_like, optional
        Lyapunov weight (2x2 or its diagonal). Default ``diag(0.96, 0.04)``.
    alpha : float
        Decay rate of the stable hypothesis, > 0. Default 0.05.

    Returns
    -------
    ControlSystem
        X: ``|d_e| <= 3, |theta_e| <= pi/2``; train region ``|d_e| <= 1`` and
        ``|theta_e - theta_eq| <= pi/4`` (centred on ``x_eq``); ``x_eq = [0, -u_eq]``,
        ``u_eq = arcsin(kappa L)``.

    Raises
    ------
    ValueError
        Non-positive speed or wheelbase, a steering bound outside (0, pi/2), a curvature that
        violates the conditions above; a bad ``Q`` or ``alpha`` (via `ControlSystem`).
    """
    v = _positive(speed, "speed")
    L = _positive(wheelbase, "wheelbase")
    smax = _positive(steer_max, "steer_max")
    if smax >= np.pi / 2:
        raise ValueError(f"steer_max must lie in (0, pi/2), got {steer_max!r}")
    kappa = float(curvature)
    if not np.isfinite(kappa):
        raise ValueError(f"curvature must be finite, got {curvature!r}")
    if abs(kappa) * CROSSTRACK_MAX >= 1.0:
        raise ValueError(
            f"curvature must satisfy |curvature| * {CROSSTRACK_MAX} < 1 (path radius larger than "
            f"the crosstrack bound), got {kappa}"
        )
    if abs(kappa) * L >= 1.0 or np.arcsin(abs(kappa) * L) > EQ_STEER_FRACTION * smax:
        raise ValueError(
            f"curvature must keep the equilibrium steering arcsin(|curvature| * wheelbase) within "
            f"{EQ_STEER_FRACTION} * steer_max = {EQ_STEER_FRACTION * smax:.4f} rad, i.e. "
            f"|curvature| <= {np.sin(EQ_STEER_FRACTION * smax) / L:.4f}; got {kappa}"
        )
    u_eq = float(np.arcsin(kappa * L))
    x_eq = np.array([0.0, -u_eq])

    if kappa == 0.0:

        def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
            delta = u[:, 0]
            out = np.empty_like(x)
            out[:, 0] = v * np.sin(x[:, 1] + delta)
            out[:, 1] = (v / L) * np.sin(delta)
            return out

    else:

        def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
            delta = u[:, 0]
            a = x[:, 1] + delta
            out = np.empty_like(x)
            out[:, 0] = v * np.sin(a)
            out[:, 1] = (v / L) * np.sin(delta) - v * kappa * np.cos(a) / (1.0 - kappa * x[:, 0])
            return out

    half_train = np.array([1.0, np.pi / 4])
    return ControlSystem(
        name="vehicle_path",
        state_dim=2,
        action_dim=1,
        dt=dt,
        f=f,
        state_bounds=[[-CROSSTRACK_MAX, -HEADING_MAX], [CROSSTRACK_MAX, HEADING_MAX]],
        train_region=[x_eq - half_train, x_eq + half_train],
        Q=DEFAULT_Q if Q is None else Q,
        alpha=alpha,
        u_low=[-smax],
        u_high=[smax],
        x_eq=x_eq,
        u_eq=[u_eq],
        angle_indices=(),
        state_names=("d_e", "theta_e"),
        action_names=("steering",),
        params={"speed": v, "wheelbase": L, "curvature": kappa, "steer_max": smax},
    )


class VehiclePathEnv(PlantEnv):
    """Steer a kinematic bicycle onto a straight or circular path.

    ## Description
    A kinematic bicycle (the paper's "wheeled vehicle path tracking", after Park et al. 2011)
    drives at constant front-wheel speed ``v``; the controller sets the steering angle. The
    state is the path error of the front axle::

        d_e'     = v sin(theta_e + delta)
        theta_e' = v sin(delta) / L - v kappa cos(theta_e + delta) / (1 - kappa d_e)

    with ``kappa`` the path curvature (0: straight line). The input enters non-affinely. For a
    curved path the equilibrium is ``x_eq = [0, -u_eq]``, ``u_eq = arcsin(kappa L)``.

    ## Action Space
    ``Box(-steer_max, steer_max, (1,), float32)``: the steering angle in radians; actions
    outside are clipped.

    | Num | Action          | Min   | Max  | Unit |
    |-----|-----------------|-------|------|------|
    | 0   | steering `delta`| -pi/6 | pi/6 | rad  |

    ## Observation Space
    ``Box((2,), float32)``:

    | Num | Observation                                    | Min   | Max  | Unit |
    |-----|------------------------------------------------|-------|------|------|
    | 0   | crosstrack error `d_e` (positive: left of path)| -3    | 3    | m    |
    | 1   | heading error `theta_e` to the path tangent    | -pi/2 | pi/2 | rad  |

    ``theta_e`` is not wrapped: ``|theta_e| > pi/2`` means driving away from the path.

    ## Rewards
    ``-(e^T Q e + R (delta - u_eq)^2) * dt`` with ``e = x - x_eq``, ``Q = diag(0.96, 0.04)``
    and ``R = 1e-3 / steer_max^2``. Leaving X adds the terminal penalty described in
    `ni4c_envs.ControlEnv`.

    ## Starting State
    Uniform in the train region ``|d_e| <= 1, |theta_e - theta_eq| <= pi/4``;
    ``options={"region": "roa"}`` draws from X; ``options={"state": x0}`` starts at ``x0``.

    ## Episode End
    Terminated when ``|d_e| > 3`` or ``|theta_e| > pi/2``; truncated after 200 steps (2 s).

    ## Arguments
    ```python
    gym.make("VehiclePath-v0", speed=2.0, wheelbase=1.0, curvature=0.0, steer_max=pi/6,
             dt=0.01, Q=None, alpha=0.05, render_mode=None)
    ```
    See :func:`make_vehicle_path_system`. ``render_mode="rgb_array"`` draws the path (in the
    frame of the nearest path point), the vehicle body and its steered front wheel.

    ## Version History
    * v0: initial version (NI4C reproduction).
    """

    make_system = staticmethod(make_vehicle_path_system)

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(render_mode=render_mode, **kwargs)
        self.last_action = self.system.u_eq.copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        out = super().reset(seed=seed, options=options)
        self.last_action = self.system.u_eq.copy()
        return out

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        out = super().step(action)
        self.last_action = np.array(out[4]["action"], dtype=np.float64)
        return out

    def draw(self, ax: Any, state: np.ndarray) -> None:
        """Draw path, vehicle body and steered front wheel, in the nearest path point's frame.

        The nearest path point is the origin with the path tangent along ``+x`` and its left
        normal along ``+y``; the steering shown is the last applied action.
        """
        p = self.system.params
        L, kappa = p["wheelbase"], p["curvature"]
        d_e, th_e = float(state[0]), float(state[1])
        span = CROSSTRACK_MAX + 1.5 * L
        s = np.linspace(-2 * span, 2 * span, 400)
        if kappa == 0.0:
            ax.plot(s, np.zeros_like(s), "--", color="0.4", lw=1.5)
        else:
            radius = 1.0 / kappa
            phi = s * kappa - np.pi / 2  # arc length s from the origin
            ax.plot(radius * np.cos(phi), radius + radius * np.sin(phi), "--", color="0.4", lw=1.5)
        front = np.array([0.0, d_e])
        heading = np.array([np.cos(th_e), np.sin(th_e)])
        rear = front - L * heading
        ax.plot([rear[0], front[0]], [rear[1], front[1]], color="tab:blue", lw=6,
                solid_capstyle="round", zorder=2)
        wheel = 0.35 * L
        for centre, ang, colour in (
            (rear, th_e, "k"),
            (front, th_e + float(np.ravel(self.last_action)[0]), "tab:red"),
        ):
            dirn = 0.5 * wheel * np.array([np.cos(ang), np.sin(ang)])
            ax.plot([centre[0] - dirn[0], centre[0] + dirn[0]],
                    [centre[1] - dirn[1], centre[1] + dirn[1]], color=colour, lw=4, zorder=3)
        ax.plot([0.0, 0.0], [0.0, d_e], ":", color="tab:green", lw=1.2)
        ax.set_xlim(-span, span)
        ax.set_ylim(-span, span)
        ax.set_aspect("equal")
        ax.set_axis_off()


class VehiclePathVectorEnv(PlantVectorEnv):
    """``num_envs`` vehicles stepped in one batched numpy call (see `VehiclePathEnv`)."""

    make_system = staticmethod(make_vehicle_path_system)
