"""`benchmarks.experiments.failure_modes.excursions` on a plant whose trajectories are known in
closed form."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.experiments.failure_modes import excursions
from ni4c_envs.system import ControlSystem


def _rotor() -> ControlSystem:
    """θ' = ω, ω' = u on |ω| <= 10, |u| <= 1 (θ an angle: it may turn through ±π)."""
    return ControlSystem(
        name="rotor", state_dim=2, action_dim=1, dt=0.01,
        f=lambda x, u: np.stack([x[:, 1], u[:, 0]], axis=1),
        state_bounds=[[-np.pi, -10.0], [np.pi, 10.0]], train_region=[[-1.0, -1.0], [1.0, 1.0]],
        Q=np.eye(2), u_low=[-1.0], u_high=[1.0], alpha=1.0, angle_indices=[0])


def test_a_policy_that_lets_the_angle_turn_over_is_seen_swinging_through():
    system = _rotor()
    x0 = np.array([[0.5, 2.0], [-0.5, -2.0]])

    def coast(x):  # no input for the first pass: |ω| = 2 for 2.5 s turns θ through ±π
        return np.zeros((len(x), 1))

    def brake(x):  # saturated PD law: brakes at |u| = 1, stops short of ±π
        return np.clip(-4.0 * x[:, :1] - 4.0 * x[:, 1:], -1.0, 1.0)

    out_coast = excursions(system, coast, x0, 250)
    out_brake = excursions(system, brake, x0, 2000)
    assert out_coast["swung_through"] == [1.0]
    assert out_coast["at_input_bound"] == 0.0
    assert out_coast["peak_max"][1] == pytest.approx(2.0)  # ω held at 2
    assert out_coast["reasons"] == {"not_converged": 2}
    assert out_brake["swung_through"] == [0.0]
    assert out_brake["converged"] == 1.0 and out_brake["reasons"] == {"success": 2}
    assert 0.0 < out_brake["at_input_bound"] < 1.0  # saturated at first, then linear
    # saturated braking from ω = 2 at |u| = 1 carries θ 2 rad further: 0.5 + 2²/2
    assert out_brake["peak_max"][0] == pytest.approx(2.5, abs=0.02)
    assert out_brake["median_seconds_to_fail"] is None


def test_leaving_x_is_a_failure_with_its_time():
    system = _rotor()
    push = excursions(system, lambda x: np.ones((len(x), 1)), np.array([[0.0, 9.0]]), 500)
    assert push["reasons"] == {"left_X": 1}
    # ω = 9 + t leaves |ω| <= 10 after 1 s (the step whose state would exceed it)
    assert push["median_seconds_to_fail"] == pytest.approx(1.0, abs=0.02)
    assert push["at_input_bound"] == 1.0


def test_the_state_that_left_x_counts_and_a_bad_row_spoils_no_peak():
    system = _rotor()
    out = excursions(system, lambda x: np.ones((len(x), 1)),
                     np.array([[0.0, 9.0], [0.0, 0.0], [0.0, np.nan]]), 500)
    # row 0 leaves through |ω| > 10: its peak is that state's, beyond the bound
    assert out["peak_max"][1] > 10.0
    assert np.all(np.isfinite(out["peak_median"]))
