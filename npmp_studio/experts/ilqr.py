"""Receding-horizon iLQR that tracks a reference with the position-controlled humanoid.

State ``x = (qpos, qvel, act)``, differenced in the tangent space (``nx = 2 nv + na``); control
``u``: the 56 actuator commands in [-1, 1], one per control step (6 physics steps). Dynamics
derivatives come from ``mjd_transitionFD`` at every physics step, chained over the 6 substeps.
The cost is quadratic (Gauss-Newton) in the deviation from the reference and in the control's
deviation from the feed-forward nominal; controls at their bounds are held (their rows are
dropped from the backward pass, as in box-DDP). Weights follow what worked on this machine
(shared experts notes, third probe) and are configurable.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import mujoco
import numpy as np

from npmp_studio.experts.feedback import SOLE_BODIES, SOLE_RADIUS_M, sole_points
from npmp_studio.humanoid import CONTROL_DT_S, PHYSICS_DT_S, Humanoid


@dataclass(frozen=True)
class ILQRConfig:
    horizon: int = 16
    """Control steps (0.48 s)."""
    iterations_per_step: int = 2
    root_horizontal: float = 300.0
    """The termination error counts world body positions, so drift of the root in the plane ends
    episodes; 300 (was 30) took cmu_007_04 from 0.50 to 0.70 mean reward and from 75% to 0% falls
    under noise 0.05 (docs/RESULTS.md)."""
    root_height: float = 300.0
    root_orientation: float = 100.0
    joints: float = 3.0
    root_linear_velocity: float = 10.0
    root_angular_velocity: float = 0.3
    joint_velocities: float = 0.01
    control: float = 0.3
    """Weight of the control's deviation from the feed-forward nominal."""
    body_positions: float = 10.0
    """Weight on the world positions of the 31 bodies dm_control's termination error counts
    (Gauss-Newton term through their Jacobians; 0 turns it off). The failing experts' nominals
    came within 0.01-0.1 of the termination threshold through body-position drift the
    state-space cost let through; on cmu_007_05 this term took the MPC's mean reward from 0.50
    to 0.84 and the feedback expert's falls under noise 0.05 from 85% to 0% (docs/RESULTS.md)."""
    swing_clearance: float = 0.0
    """Weight (per m^2) holding each sole point (toe spheres, heel capsules' ends) of a swing foot at
    least ``swing_clearance_margin`` above where the reference has it: a one-sided (hinge) term
    through the point's vertical Jacobian. A foot swings where every sole point of it (heel and
    toes) is higher than ``swing_clearance_from`` in the reference; a stance foot's raised heel or
    toes are left alone. The feedback experts' noisy walks fell when a low swing toe scuffed the
    floor (docs/RESULTS.md, "Swing-foot clearance"); this asks the nominal itself for the margin.
    0: off."""
    swing_clearance_margin: float = 0.03
    swing_clearance_from: float = 0.01
    terminal_factor: float = 3.0
    regularisation: float = 1e-3
    fd_eps: float = 1e-6


class Tracker:
    """iLQR over a reference ``qpos (T, nq)``, ``qvel (T, nv)``, feed-forward ``ctrl (T, nu)``."""

    def __init__(self, body: Humanoid, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray,
                 acts: np.ndarray, config: ILQRConfig = ILQRConfig(),
                 nominal_jacobians: tuple[np.ndarray, np.ndarray] | None = None,
                 jacobian_refresh_steps: int | None = None):
        """``nominal_jacobians``: control-step ``(A (S, nx, nx), B (S, nx, nu))`` along an expert's
        nominal, indexed by reference frame, for the backward pass instead of finite differences
        at every solve: the rollouts keep the true dynamics, a solve costs a fraction of a second
        instead of seconds. Measured on the shipped decoder's one-shot runs 0.3 s past the reach
        of the clip's time-indexed law (docs/RESULTS.md, "Re-planning"): it saved 5 of 37 there, the
        finite-difference solves 12 of 12 (on the first 12); far from the nominal its Jacobians
        are not the body's.

        ``jacobian_refresh_steps`` (n): each solve linearises only the first n steps of its
        horizon afresh; the later steps reuse the Jacobians of the previous solve's plan at the
        same reference frames (a receding horizon shares all but one of them), and a frame new to
        the horizon is linearised once. None: finite differences at every step of every rollout
        (what the shipped experts were made with). Measured as above: n = 2 solves ~5x faster and
        saved 1 of 6 where the full solves saved 6 of 6. Not in :class:`ILQRConfig`, whose fields key
        the experts' caches."""
        self.body, self.config = body, config
        self.nominal_jacobians = nominal_jacobians
        self.jacobian_refresh_steps = jacobian_refresh_steps
        self._reused: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.model = copy.deepcopy(body.model)
        self.data = mujoco.MjData(self.model)
        self.ref_qpos, self.ref_qvel, self.ref_ctrl, self.ref_act = qpos, qvel, ctrl, acts
        self.nv, self.na, self.nu = self.model.nv, self.model.na, self.model.nu
        self.nx = 2 * self.nv + self.na
        self.substeps = int(round(CONTROL_DT_S / PHYSICS_DT_S))
        weights = np.zeros(self.nx)
        weights[0:2] = config.root_horizontal
        weights[2] = config.root_height
        weights[3:6] = config.root_orientation
        weights[6 : self.nv] = config.joints
        weights[self.nv : self.nv + 3] = config.root_linear_velocity
        weights[self.nv + 3 : self.nv + 6] = config.root_angular_velocity
        weights[self.nv + 6 : 2 * self.nv] = config.joint_velocities
        self.state_weights = weights
        self.tracked = body.tracking_body_ids
        self.ref_bodies = self._reference_body_positions() if config.body_positions > 0 else None
        self.ref_soles, self.ref_swing = self._reference_sole_heights() if config.swing_clearance > 0 else (None, None)
        self._jacp = np.zeros((3, self.nv))
        self._a = np.zeros((self.nx, self.nx))
        self._b = np.zeros((self.nx, self.nu))

    # -- state helpers -------------------------------------------------------------------
    def _set(self, state: np.ndarray) -> None:
        nq = self.model.nq
        self.data.qpos[:] = state[:nq]
        self.data.qvel[:] = state[nq : nq + self.nv]
        self.data.act[:] = state[nq + self.nv :]

    def _get(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel, self.data.act])

    def deviation(self, state: np.ndarray, k: int) -> np.ndarray:
        """(nx,) state minus the reference at frame ``k`` (tangent space)."""
        nq = self.model.nq
        k = min(k, len(self.ref_qpos) - 1)
        dq = np.zeros(self.nv)
        mujoco.mj_differentiatePos(self.model, dq, 1.0, self.ref_qpos[k], state[:nq])
        return np.concatenate([dq, state[nq : nq + self.nv] - self.ref_qvel[k], state[nq + self.nv :] - self.ref_act[k]])

    def step(self, state: np.ndarray, control: np.ndarray, linearise: bool):
        """One control step from ``state``; with ``linearise`` also its (A, B)."""
        self._set(state)
        self.data.ctrl[:] = control
        if not linearise:
            mujoco.mj_step(self.model, self.data, self.substeps)
            return self._get(), None, None
        a_total, b_total = np.eye(self.nx), np.zeros((self.nx, self.nu))
        for _ in range(self.substeps):
            mujoco.mjd_transitionFD(self.model, self.data, self.config.fd_eps, 0, self._a, self._b, None, None)
            a_total = self._a @ a_total
            b_total = self._a @ b_total + self._b
            mujoco.mj_step(self.model, self.data)
        return self._get(), a_total, b_total

    # -- cost ------------------------------------------------------------------------------
    def _reference_body_positions(self) -> np.ndarray:
        """(T, 31, 3) world positions of the tracked bodies along the reference."""
        out = np.zeros((len(self.ref_qpos), len(self.tracked), 3))
        for k, qpos in enumerate(self.ref_qpos):
            self.data.qpos[:] = qpos
            mujoco.mj_kinematics(self.model, self.data)
            out[k] = self.data.xpos[self.tracked]
        return out

    def _reference_sole_heights(self) -> tuple[np.ndarray, np.ndarray]:
        """(T, P) lowest heights of the sole points along the reference, and (T, P) whether each
        point's foot swings there (all of that foot's points above ``swing_clearance_from``)."""
        left = {mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name) for name in SOLE_BODIES[:2]}
        rows = []
        for qpos in self.ref_qpos:
            self.data.qpos[:] = qpos
            mujoco.mj_kinematics(self.model, self.data)
            points = sole_points(self.model, self.data)
            rows.append([point[2] - SOLE_RADIUS_M for _, point in points])
        heights = np.array(rows)
        on_left = np.array([part in left for part, _ in points])
        high = heights > self.config.swing_clearance_from
        swing = np.where(on_left, high[:, on_left].all(axis=1, keepdims=True), high[:, ~on_left].all(axis=1, keepdims=True))
        return heights, swing

    def _clearance_terms(self, state, k, weight):
        """Cost, gradient and Gauss-Newton Hessian of the sole points below their swing targets."""
        cfg = self.config
        frame = min(k, len(self.ref_soles) - 1)
        reference, swing = self.ref_soles[frame], self.ref_swing[frame]
        if not swing.any():
            return 0.0, 0.0, 0.0
        self.data.qpos[:] = state[: self.model.nq]
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        cost, grad, hess = 0.0, np.zeros(self.nv), np.zeros((self.nv, self.nv))
        for (part, point), ref_height, swinging in zip(sole_points(self.model, self.data), reference, swing):
            shortfall = ref_height + cfg.swing_clearance_margin - (point[2] - SOLE_RADIUS_M)
            if not swinging or shortfall <= 0.0:
                continue
            mujoco.mj_jac(self.model, self.data, self._jacp, None, point, part)
            row = self._jacp[2]
            cost += 0.5 * weight * shortfall**2
            grad -= weight * shortfall * row
            hess += weight * np.outer(row, row)
        return cost, grad, hess

    def _body_terms(self, state, k, weight):
        """Cost, gradient and Gauss-Newton Hessian of the tracked bodies' position error."""
        self.data.qpos[:] = state[: self.model.nq]
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        residual = self.data.xpos[self.tracked] - self.ref_bodies[min(k, len(self.ref_bodies) - 1)]
        jac = np.zeros((3 * len(self.tracked), self.nv))
        for i, body_id in enumerate(self.tracked):
            mujoco.mj_jacBody(self.model, self.data, self._jacp, None, body_id)
            jac[3 * i : 3 * i + 3] = self._jacp
        r = residual.ravel()
        return 0.5 * weight * r @ r, weight * jac.T @ r, weight * jac.T @ jac

    def _cost_terms(self, state, control, k, terminal=False):
        dx = self.deviation(state, k)
        factor = self.config.terminal_factor if terminal else 1.0
        w = self.state_weights * factor
        cost = 0.5 * dx @ (w * dx)
        lx, lxx = w * dx, np.diag(w)
        if self.ref_bodies is not None:
            body_cost, body_grad, body_hess = self._body_terms(state, k, self.config.body_positions * factor)
            cost += body_cost
            lx[: self.nv] += body_grad
            lxx[: self.nv, : self.nv] += body_hess
        if self.ref_soles is not None:
            sole_cost, sole_grad, sole_hess = self._clearance_terms(state, k, self.config.swing_clearance * factor)
            cost += sole_cost
            lx[: self.nv] += sole_grad
            lxx[: self.nv, : self.nv] += sole_hess
        if control is None:
            return cost, lx, lxx, None, None
        du = control - self.ref_ctrl[min(k, len(self.ref_ctrl) - 1)]
        cost += 0.5 * self.config.control * du @ du
        return cost, lx, lxx, self.config.control * du, self.config.control * np.eye(self.nu)

    def rollout(self, state, controls, k0, linearise):
        states, a_list, b_list, cost = [state], [], [], 0.0
        for t, u in enumerate(controls):
            c, *_ = self._cost_terms(states[-1], u, k0 + t)
            cost += c
            reuse = self.jacobian_refresh_steps is not None and t >= self.jacobian_refresh_steps and (k0 + t) in self._reused
            if linearise and reuse:
                nxt, _, _ = self.step(states[-1], u, False)
                a, b = self._reused[k0 + t]
            elif linearise and self.nominal_jacobians is not None:
                nxt, _, _ = self.step(states[-1], u, False)
                frame = min(k0 + t, len(self.nominal_jacobians[0]) - 1)
                a, b = self.nominal_jacobians[0][frame], self.nominal_jacobians[1][frame]
            else:
                nxt, a, b = self.step(states[-1], u, linearise)
            states.append(nxt)
            a_list.append(a)
            b_list.append(b)
        cost += self._cost_terms(states[-1], None, k0 + len(controls), terminal=True)[0]
        return states, a_list, b_list, cost

    # -- iLQR ------------------------------------------------------------------------------
    def optimise(self, state, controls, k0):
        """Improve ``controls (H, nu)`` from ``state`` at reference frame ``k0``.

        Returns the new controls, the first step's feedback gain ``(nu, nx)`` and the cost.
        """
        cfg = self.config
        states, a_list, b_list, cost = self.rollout(state, controls, k0, True)
        gain0 = np.zeros((self.nu, self.nx))
        for _ in range(cfg.iterations_per_step):
            horizon = len(controls)
            _, vx, vxx, _, _ = self._cost_terms(states[-1], None, k0 + horizon, terminal=True)
            ks, gains = [None] * horizon, [None] * horizon
            for t in range(horizon - 1, -1, -1):
                _, lx, lxx, lu, luu = self._cost_terms(states[t], controls[t], k0 + t)
                a, b = a_list[t], b_list[t]
                qx = lx + a.T @ vx
                qu = lu + b.T @ vx
                qxx = lxx + a.T @ vxx @ a
                quu = luu + b.T @ vxx @ b + cfg.regularisation * np.eye(self.nu)
                qux = b.T @ vxx @ a
                u = controls[t]
                clamped = ((u >= 1.0 - 1e-6) & (qu < 0)) | ((u <= -1.0 + 1e-6) & (qu > 0))
                free = ~clamped
                k = np.zeros(self.nu)
                gain = np.zeros((self.nu, self.nx))
                if free.any():
                    quu_free = quu[np.ix_(free, free)]
                    k[free] = -np.linalg.solve(quu_free, qu[free])
                    gain[free] = -np.linalg.solve(quu_free, qux[free])
                ks[t], gains[t] = k, gain
                vx = qx + gain.T @ quu @ k + gain.T @ qu + qux.T @ k
                vxx = qxx + gain.T @ quu @ gain + gain.T @ qux + qux.T @ gain
                vxx = 0.5 * (vxx + vxx.T)
            improved = False
            for alpha in (1.0, 0.5, 0.25, 0.1):
                new_controls = np.zeros_like(controls)
                x = state
                new_cost = 0.0
                new_states = [state]
                for t in range(horizon):
                    dx = self._difference(x, states[t])
                    u = np.clip(controls[t] + alpha * ks[t] + gains[t] @ dx, -1.0, 1.0)
                    new_controls[t] = u
                    new_cost += self._cost_terms(x, u, k0 + t)[0]
                    x, _, _ = self.step(x, u, False)
                    new_states.append(x)
                new_cost += self._cost_terms(x, None, k0 + horizon, terminal=True)[0]
                if new_cost < cost:
                    controls, cost, improved = new_controls, new_cost, True
                    gain0 = gains[0]
                    break
            if not improved:
                break
            if self.jacobian_refresh_steps is not None:  # the new plan's states, the same Jacobians but the first steps'
                self._reused = {k0 + t: (a_list[t], b_list[t]) for t in range(len(controls))}
            states, a_list, b_list, cost = self.rollout(state, controls, k0, True)
        if self.jacobian_refresh_steps is not None:
            self._reused = {k0 + t: (a_list[t], b_list[t]) for t in range(len(controls))}
        return controls, gain0, cost

    def _difference(self, x, y):
        """x - y in the tangent space."""
        nq = self.model.nq
        dq = np.zeros(self.nv)
        mujoco.mj_differentiatePos(self.model, dq, 1.0, y[:nq], x[:nq])
        return np.concatenate([dq, x[nq:] - y[nq:]])
