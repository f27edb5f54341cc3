"""The iLQR tracker: its chained derivatives and that a solve improves the plan."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import require_data
from npmp_studio.experts.ilqr import ILQRConfig, Tracker
from npmp_studio.humanoid import load_humanoid
from npmp_studio.references.dynamics import accelerations
from npmp_studio.references.feedforward import activations


@pytest.fixture(scope="module")
def tracker():
    require_data()
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_REFERENCES

    library = ClipLibrary(DEFAULT_REFERENCES)
    reference = library.load("amc_walk_1")
    extras = library.extras("amc_walk_1")
    ctrl, act0 = extras["ctrl"].astype(float), extras["act0"].astype(float)
    body = load_humanoid()
    qvel, _ = accelerations(body, reference.qpos, reference.dt_s)
    acts = activations(body, ctrl, act0)
    config = ILQRConfig(horizon=4, iterations_per_step=1)
    state = np.concatenate([reference.qpos[0], qvel[0], act0])
    return Tracker(body, reference.qpos, qvel, ctrl, acts, config), state, ctrl


def test_chained_control_derivative_matches_finite_differences(tracker):
    solver, state, ctrl = tracker
    control = np.clip(ctrl[0], -0.95, 0.95)
    base, _, b_matrix = solver.step(state, control, True)
    for index in (0, 17, 40):
        bumped = control.copy()
        bumped[index] += 1e-4
        moved, _, _ = solver.step(state, bumped, False)
        column = solver._difference(moved, base) / 1e-4
        np.testing.assert_allclose(b_matrix[:, index], column, rtol=0.05, atol=1e-2)


def test_one_solve_lowers_the_tracking_cost(tracker):
    solver, state, ctrl = tracker
    plan = ctrl[: solver.config.horizon].copy()
    _, _, _, before = solver.rollout(state, plan, 0, False)
    improved, gain, after = solver.optimise(state, plan, 0)
    assert after <= before
    assert improved.shape == plan.shape and np.all(np.abs(improved) <= 1.0)
    assert gain.shape == (56, solver.nx)
