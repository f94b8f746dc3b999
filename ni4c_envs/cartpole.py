"""Inverted pendulum on a cart (``CartPole-NI4C-v0``), equations derived with Kane's method.

The equations of motion are derived once per process with
:class:`sympy.physics.mechanics.KanesMethod` for symbolic parameters ``(M, m, l, g)``, solved
for the accelerations, and turned into broadcasting numpy code with :func:`sympy.lambdify`.
The runtime vector field therefore comes straight from the derivation; it evaluates a whole
``(B, 4)`` batch with a handful of elementwise numpy operations.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from ni4c_envs.env import PlantEnv, PlantVectorEnv
from ni4c_envs.system import ControlSystem

__all__ = [
    "make_cartpole_system",
    "derive_cartpole_equations",
    "cartpole_energy",
    "CartPoleEnv",
    "CartPoleVectorEnv",
]

DEFAULT_Q = (0.0001, 1.0, 0.0001, 0.004)


@lru_cache(maxsize=1)
def derive_cartpole_equations() -> dict[str, Any]:
    """Derive the cart-pole accelerations symbolically with Kane's method (cached).

    Cart of mass ``M`` at horizontal position ``x`` driven by a horizontal force ``F``; a point
    mass ``m`` at distance ``l`` on a massless rod hinged at the cart; ``theta`` is measured from
    the upright, positive when the pole leans towards ``+x``; gravity ``g`` points down. No
    friction. The bob is at ``(x + l sin(theta), l cos(theta))``.

    Returns
    -------
    dict
        ``"symbols"``: the tuple ``(theta, omega, F, M, m, l, g)``; ``"mass_matrix"`` and
        ``"forcing"``: Kane's dynamic equations ``mass_matrix @ [v', omega'] = forcing``;
        ``"accelerations"``: simplified ``(x'', theta'')`` expressions; ``"numeric"``: a
        broadcasting numpy function ``(theta, omega, F, M, m, l, g) -> (x'', theta'')``.
    """
    import sympy as sp
    from sympy.physics import mechanics as me

    x, theta = me.dynamicsymbols("x theta")
    v, omega = me.dynamicsymbols("v omega")
    M, m, ell, g, F = sp.symbols("M m l g F", real=True)
    t = me.dynamicsymbols._t

    N = me.ReferenceFrame("N")  # N.x: along the track, N.y: up
    origin = me.Point("O")
    origin.set_vel(N, 0)
    C = origin.locatenew("C", x * N.x)
    C.set_vel(N, v * N.x)
    A = N.orientnew("A", "Axis", (-theta, N.z))  # A.y along the pole, theta > 0 leans to +x
    A.set_ang_vel(N, -omega * N.z)
    P = C.locatenew("P", ell * A.y)
    P.v2pt_theory(C, N, A)

    cart = me.Particle("cart", C, M)
    bob = me.Particle("bob", P, m)
    loads = [(C, F * N.x - M * g * N.y), (P, -m * g * N.y)]
    kane = me.KanesMethod(
        N, q_ind=[x, theta], u_ind=[v, omega], kd_eqs=[x.diff(t) - v, theta.diff(t) - omega]
    )
    kane.kanes_equations([cart, bob], loads)

    th, om = sp.symbols("theta omega", real=True)
    subs = {theta: th, omega: om, x: sp.Symbol("x"), v: sp.Symbol("v")}
    mass = me.msubs(kane.mass_matrix, subs)
    forcing = me.msubs(kane.forcing, subs)
    acc = mass.LUsolve(forcing)
    acc = [sp.simplify(sp.trigsimp(a)) for a in acc]
    args = (th, om, F, M, m, ell, g)
    numeric = sp.lambdify(args, acc, modules="numpy", cse=True)
    return {
        "symbols": args,
        "mass_matrix": mass,
        "forcing": forcing,
        "accelerations": tuple(acc),
        "numeric": numeric,
    }


def _positive(value: Any, name: str) -> float:
    val = float(value)
    if not (np.isfinite(val) and val > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return val


def make_cartpole_system(
    cart_mass: float = 1.0,
    pole_mass: float = 0.1,
    pole_length: float = 1.0,
    g: float = 9.81,
    dt: float = 0.01,
    force_max: float = 50.0,
    Q: Any = None,
    alpha: float = 0.5,
) -> ControlSystem:
    """The cart-pole as a :class:`~ni4c_envs.ControlSystem`.

    State ``[x, theta, v, omega]``: cart position (m), pole angle from upright (rad, wrapped to
    [-pi, pi), positive leaning towards ``+x``), cart velocity (m/s), pole angular velocity
    (rad/s). Action: horizontal force on the cart (N), ``|u| <= force_max``.

    Parameters
    ----------
    cart_mass : float
        Cart mass ``M`` (kg), > 0.
    pole_mass : float
        Point mass ``m`` at the pole tip (kg), > 0. The rod is massless.
    pole_length : float
        Hinge-to-mass distance ``l`` (m), > 0.
    g : float
        Gravitational acceleration (m/s^2), >= 0.
    dt : float
        Control period (s).
    force_max : float
        Force bound (N), > 0.
    Q : array_like, optional
        Lyapunov weight (4x4 or its diagonal). Default ``diag(0.0001, 1.0, 0.0001, 0.004)``.
    alpha : float
        Decay rate of the stable hypothesis, > 0. Default 0.5.

    Returns
    -------
    ControlSystem
        With X: ``|x| <= 5, |v| <= 10, |omega| <= 10`` (theta free), train region
        ``|x| <= 1, |theta| <= pi/6, |v| <= 1, |omega| <= 1`` and ROA region
        ``|x| <= 2.5, |theta| <= pi/2, |v| <= 2.5, |omega| <= 5``.

    Raises
    ------
    ValueError
        Non-positive masses, length or force bound, negative ``g``; a ``Q`` that is not
        positive definite or ``alpha <= 0`` (checked by `ControlSystem`).
    """
    M = _positive(cart_mass, "cart_mass")
    m = _positive(pole_mass, "pole_mass")
    length = _positive(pole_length, "pole_length")
    umax = _positive(force_max, "force_max")
    grav = float(g)
    if not (np.isfinite(grav) and grav >= 0):
        raise ValueError(f"g must be a finite number >= 0, got {g!r}")
    accel = derive_cartpole_equations()["numeric"]

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        th, om = x[:, 1], x[:, 3]
        xdd, thdd = accel(th, om, u[:, 0], M, m, length, grav)
        out = np.empty_like(x)
        out[:, 0] = x[:, 2]
        out[:, 1] = om
        out[:, 2] = xdd
        out[:, 3] = thdd
        return out

    inf = np.inf
    return ControlSystem(
        name="cartpole",
        state_dim=4,
        action_dim=1,
        dt=dt,
        f=f,
        state_bounds=[[-5.0, -inf, -10.0, -10.0], [5.0, inf, 10.0, 10.0]],
        train_region=[[-1.0, -np.pi / 6, -1.0, -1.0], [1.0, np.pi / 6, 1.0, 1.0]],
        roa_region=[[-2.5, -np.pi / 2, -2.5, -5.0], [2.5, np.pi / 2, 2.5, 5.0]],
        Q=DEFAULT_Q if Q is None else Q,
        alpha=alpha,
        u_low=[-umax],
        u_high=[umax],
        angle_indices=(1,),
        state_names=("x", "theta", "v", "omega"),
        action_names=("force",),
        roa_exempt={"pole_only": (0, 2)},  # the pole-only ROA: cart position and velocity
        params={"cart_mass": M, "pole_mass": m, "pole_length": length, "g": grav,
                "force_max": umax},
    )


def cartpole_energy(system: ControlSystem, x: np.ndarray) -> np.ndarray:
    """Total mechanical energy of (B, 4) states (J); potential zero at the hinge height.

    Uses ``system.params`` (documentation/test helper, not for learners).
    """
    p = system.params
    M, m, length, g = p["cart_mass"], p["pole_mass"], p["pole_length"], p["g"]
    x = np.atleast_2d(x)
    th, v, om = x[:, 1], x[:, 2], x[:, 3]
    bob_vx = v + length * np.cos(th) * om
    bob_vy = -length * np.sin(th) * om
    kinetic = 0.5 * M * v**2 + 0.5 * m * (bob_vx**2 + bob_vy**2)
    return kinetic + m * g * length * np.cos(th)


class CartPoleEnv(PlantEnv):
    """Balance an inverted pendulum on a laterally sliding cart.

    ## Description
    A cart of mass ``M`` moves without friction along a horizontal track; a point mass ``m``
    sits at distance ``l`` on a massless rod hinged to the cart. A horizontal force on the cart
    must bring the pole to the upright and keep it there (the paper's "pendulum on cart
    balancing"). The equations come from `sympy.physics.mechanics.KanesMethod`::

        (M + m) x'' + m l cos(theta) theta'' - m l sin(theta) theta'^2 = F
        m l cos(theta) x'' + m l^2 theta'' - m g l sin(theta) = 0

    Unlike Gymnasium's ``CartPole-v1`` the action is a continuous force, the pole may start
    anywhere in the ROA box (up to horizontal), and the episode does not end when the pole
    falls: only leaving the cart position / velocity box does.

    ## Action Space
    ``Box(-force_max, force_max, (1,), float32)``, the force on the cart in newtons.
    Actions outside the bound are clipped.

    | Num | Action | Min  | Max | Unit |
    |-----|--------|------|-----|------|
    | 0   | force  | -50  | 50  | N    |

    ## Observation Space
    ``Box((4,), float32)``, the state:

    | Num | Observation                      | Min  | Max | Unit  |
    |-----|----------------------------------|------|-----|-------|
    | 0   | cart position `x`                | -5   | 5   | m     |
    | 1   | pole angle from upright `theta`  | -pi  | pi  | rad   |
    | 2   | cart velocity `v`                | -10  | 10  | m/s   |
    | 3   | pole angular velocity `omega`    | -10  | 10  | rad/s |

    ``theta`` is wrapped to [-pi, pi) after every step; positive ``theta`` leans towards ``+x``.

    ## Rewards
    ``-(x^T Q x + R u^2) * dt`` with ``Q = diag(0.0001, 1.0, 0.0001, 0.004)`` and
    ``R = 1e-3 / force_max^2``. Leaving X adds a terminal penalty of the worst running cost over
    X times the 200-step horizon, so failing early never pays.

    ## Starting State
    Uniform in the train region ``|x| <= 1, |theta| <= pi/6, |v| <= 1, |omega| <= 1``;
    ``reset(options={"region": "roa"})`` draws from ``|x| <= 2.5, |theta| <= pi/2, |v| <= 2.5,
    |omega| <= 5``; ``options={"state": x0}`` starts at ``x0``.

    ## Episode End
    Terminated when ``|x| > 5``, ``|v| > 10`` or ``|omega| > 10``. Truncated after 200 steps
    (2 s) by the registered ``TimeLimit``.

    ## Arguments
    ```python
    gym.make("CartPole-NI4C-v0", cart_mass=1.0, pole_mass=0.1, pole_length=1.0, g=9.81,
             dt=0.01, force_max=50.0, Q=None, alpha=0.5, render_mode=None)
    ```
    See :func:`make_cartpole_system`. ``render_mode="rgb_array"`` draws track, cart and pole.

    ## Version History
    * v0: initial version (NI4C reproduction).
    """

    make_system = staticmethod(make_cartpole_system)

    def draw(self, ax: Any, state: np.ndarray) -> None:
        """Draw the track, the cart and the pole for ``state`` on a matplotlib axes."""
        from matplotlib.patches import Circle, Rectangle

        length = self.system.params["pole_length"]
        xmax = self.system.state_bounds[1, 0]
        x, th = float(state[0]), float(state[1])
        cart_w, cart_h = 0.6, 0.3
        ax.plot([-xmax - cart_w, xmax + cart_w], [-cart_h / 2, -cart_h / 2], color="0.3", lw=2)
        for edge in (-xmax, xmax):
            ax.plot([edge, edge], [-cart_h / 2, cart_h / 2], color="tab:red", lw=1.5)
        ax.add_patch(
            Rectangle((x - cart_w / 2, -cart_h / 2), cart_w, cart_h, color="tab:blue", zorder=2)
        )
        tip = (x + length * np.sin(th), length * np.cos(th))
        ax.plot([x, tip[0]], [0.0, tip[1]], color="tab:brown", lw=3, zorder=3)
        ax.add_patch(Circle(tip, 0.06 * max(length, 0.5), color="k", zorder=4))
        span = xmax + cart_w + 0.2
        ax.set_xlim(-span, span)
        ax.set_ylim(-span * 0.6, span * 0.6)
        ax.set_aspect("equal")
        ax.set_axis_off()


class CartPoleVectorEnv(PlantVectorEnv):
    """``num_envs`` cart-poles stepped in one batched numpy call (see `CartPoleEnv`)."""

    make_system = staticmethod(make_cartpole_system)
