"""The expert's time-indexed feedback law around what the MPC executed, and its evaluation.

``mu_E(s, t) = a*_t - K_t (s - s*_t)``: ``s*_t, a*_t`` the MPC's executed states and controls,
``K_t`` a time-varying LQR gain from the dynamics linearised along them (``mjd_transitionFD``
chained over the substeps). This is the policy that is evaluated under action noise, rolled
out for the BC data and differentiated for LFPC (``J_t = -K_t``).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import mujoco
import numpy as np

from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.humanoid import CONTROL_DT_S, PHYSICS_DT_S, Humanoid, load_humanoid
from npmp_studio.sim import ReferenceFeatures, TrackingEnv


@dataclass(frozen=True)
class FeedbackConfig:
    """LQR weights on the tangent-space state (qpos, qvel, act) and on the controls.

    Low state weights gave the best gains in the shared notes' probe."""

    position: float = 1.0
    orientation: float = 1.0
    joints: float = 0.3
    velocity: float = 0.01
    control: float = 1.0
    risk: float = 0.0
    """Risk sensitivity of the Riccati recursion to the action noise, in [0, 1): 0 is plain LQR;
    otherwise each step's cost-to-go is that of the risk-sensitive (LEQG) recursion with the
    noise covariance ``B B^T`` scaled to ``risk`` times the largest the step admits
    (:func:`lqr_gains`)."""
    clearance: float = 0.0
    """Weight on the height of each sole point (toe spheres, heel capsules' ends) that is off the
    floor in the nominal but within ``clearance_height`` of it, per m^2, tapering to 0 at that
    height (:func:`swing_clearance_costs`): noisy rollouts fell when a swing toe scuffed the
    floor, which the joint-space weights do not single out. 0: off (the gains need no states)."""
    clearance_height: float = 0.05
    clearance_velocity: float = 0.01
    """The same points' vertical velocity, weighted this share of ``clearance``."""
    clearance_single_support: bool = False
    """Weight a foot's soles only while the other foot touches the floor (a swing), not in
    flights, take-offs and landings, where holding both feet's heights fights the impact."""
    stance: float = 0.0
    """Weight on the height of each sole point whose body touches the floor in the nominal state
    (per m^2, ``J_z^T J_z`` as for the clearance; ``clearance_velocity`` of it on the vertical
    velocity): the deepmimic stealthy walk's noisy rollouts fell when a foot that the nominal has
    down had not landed yet. 0: off."""
    balance: float = 0.0
    """Weight (per m^2) on the horizontal deviation of the capture point, the centre of mass
    plus its velocity times ``sqrt(z / g)`` (``z`` its nominal height): the quantity that says
    whether a perturbed body can still be caught over its feet, which the joint-space weights
    leave implicit (the experts issue asks for balance to be weighed explicitly;
    :func:`balance_costs`). 0: off."""


def linearise(body: Humanoid, states: np.ndarray, controls: np.ndarray, eps: float = 1e-6, centered: bool = False):
    """(S, nx, nx) and (S, nx, nu) control-step Jacobians along an executed trajectory.

    ``eps`` and ``centered`` are ``mjd_transitionFD``'s: a larger centred step averages the
    dynamics over a neighbourhood of the nominal (a contact about to be made or broken included)."""
    model = copy.deepcopy(body.model)
    data = mujoco.MjData(model)
    nq, nv, na, nu = model.nq, model.nv, model.na, model.nu
    nx = 2 * nv + na
    substeps = int(round(CONTROL_DT_S / PHYSICS_DT_S))
    a_step, b_step = np.zeros((nx, nx)), np.zeros((nx, nu))
    a_out, b_out = np.zeros((len(controls), nx, nx)), np.zeros((len(controls), nx, nu))
    for t, control in enumerate(controls):
        data.qpos[:], data.qvel[:], data.act[:] = states[t, :nq], states[t, nq : nq + nv], states[t, nq + nv :]
        data.ctrl[:] = control
        a_total, b_total = np.eye(nx), np.zeros((nx, nu))
        for _ in range(substeps):
            mujoco.mjd_transitionFD(model, data, eps, int(centered), a_step, b_step, None, None)
            a_total = a_step @ a_total
            b_total = a_step @ b_total + b_step
            mujoco.mj_step(model, data)
        a_out[t], b_out[t] = a_total, b_total
    return a_out, b_out


def sanitise_jacobians(a: np.ndarray, b: np.ndarray, factor: float = 5.0) -> tuple[np.ndarray, np.ndarray, int]:
    """Replace the steps whose finite-difference Jacobian straddled a contact change.

    A perturbation of 1e-6 that makes or breaks a contact inside the 6 substeps gives entries of
    1e4-1e6 (a regular step peaks near 100); one such step made the Riccati recursion hand out
    gains of 4e4 and the policy fell under any noise. A step whose peak ``|A|`` exceeds
    ``factor`` times the trajectory's median peak takes the nearest regular step's (A, B).
    Returns the cleaned copies and how many steps were replaced."""
    peak = np.abs(a).max(axis=(1, 2))
    regular = peak <= factor * np.median(peak)
    kept = np.flatnonzero(regular)
    a, b = a.copy(), b.copy()
    for t in np.flatnonzero(~regular):
        nearest = kept[np.argmin(np.abs(kept - t))]
        a[t], b[t] = a[nearest], b[nearest]
    return a, b, int((~regular).sum())


SOLE_BODIES = ("walker/lfoot", "walker/ltoes", "walker/rfoot", "walker/rtoes")
SOLE_RADIUS_M = 0.03
"""The toe spheres' and foot capsules' radius in the 2020 CMU humanoid."""


def sole_points(model: mujoco.MjModel, data: mujoco.MjData) -> list[tuple[int, np.ndarray]]:
    """(body id, world centre) of each sole sphere: the toes' spheres and both ends of each foot
    capsule (the duplicate ``*_ch`` capsules skipped); a point's lowest height is its centre's z
    less :data:`SOLE_RADIUS_M`."""
    bodies = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name in SOLE_BODIES}
    points = []
    for geom in range(model.ngeom):
        body = int(model.geom_bodyid[geom])
        if body not in bodies or model.geom(geom).name.endswith("_ch"):
            continue
        centre = data.geom_xpos[geom].copy()
        if model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            half_axis = data.geom_xmat[geom].reshape(3, 3)[:, 2] * model.geom_size[geom, 1]
            points.extend([(body, centre + half_axis), (body, centre - half_axis)])
        else:
            points.append((body, centre))
    return points


def swing_clearance_costs(body: Humanoid, states: np.ndarray, config: FeedbackConfig) -> np.ndarray:
    """(S, nx, nx) state costs that keep swing feet off the floor, one per nominal state.

    For each sole point whose body (a foot's heel or its toes: each counts alone, so the toes of a
    foot on its heel are held up too) is not touching the floor in the nominal state and whose lowest
    height ``h`` is below ``clearance_height``: ``w J_z^T J_z`` on the positions and
    ``clearance_velocity w J_z^T J_z`` on the velocities, ``J_z`` the point's vertical Jacobian
    and ``w = clearance (1 - h / clearance_height)``: with the default root weight (1 per m^2) a
    centimetre of a low swing foot's height costs what ``sqrt(w)`` centimetres of the root's
    displacement do. Each point of a body that touches the floor there gets ``w = stance``."""
    model = copy.deepcopy(body.model)
    data = mujoco.MjData(model)
    nq, nv, na = model.nq, model.nv, model.na
    floor = int(np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE)[0])
    costs = np.zeros((len(states), 2 * nv + na, 2 * nv + na))
    jacobian = np.zeros((3, nv))
    left, right = ({mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name in names}
                   for names in (SOLE_BODIES[:2], SOLE_BODIES[2:]))
    other_foot = {**{body: right for body in left}, **{body: left for body in right}}
    for t, state in enumerate(states):
        data.qpos[:], data.qvel[:], data.act[:] = state[:nq], state[nq : nq + nv], state[nq + nv :]
        mujoco.mj_forward(model, data)
        touching = {int(model.geom_bodyid[c.geom2 if c.geom1 == floor else c.geom1])
                    for c in data.contact[: data.ncon] if floor in (c.geom1, c.geom2)}
        for part, point in sole_points(model, data):
            height = point[2] - SOLE_RADIUS_M
            if part in touching:
                weight = config.stance
            elif height > config.clearance_height or (config.clearance_single_support and not touching & other_foot[part]):
                continue
            else:
                weight = config.clearance * (1.0 - max(height, 0.0) / config.clearance_height)
            if weight == 0.0:
                continue
            mujoco.mj_jac(model, data, jacobian, None, point, part)
            outer = np.outer(jacobian[2], jacobian[2])
            costs[t, :nv, :nv] += weight * outer
            costs[t, nv : 2 * nv, nv : 2 * nv] += config.clearance_velocity * weight * outer
    return costs


def balance_costs(body: Humanoid, states: np.ndarray, weight: float) -> np.ndarray:
    """(S, nx, nx) state costs ``weight v^T v`` per nominal state, ``v`` the (2, nx) linear map
    from a tangent-state deviation to the capture point's horizontal deviation:
    ``J_com dq + sqrt(z / g) J_com dqvel`` (``J_com`` the walker's centre-of-mass Jacobian, x and
    y rows). The change of ``J_com`` and of the height with the state is left out: first order."""
    model = copy.deepcopy(body.model)
    data = mujoco.MjData(model)
    nq, nv, na = model.nq, model.nv, model.na
    root = 1  # the walker's root body: its subtree is the whole walker (body 0 is the world)
    costs = np.zeros((len(states), 2 * nv + na, 2 * nv + na))
    jacobian = np.zeros((3, nv))
    gravity = float(np.linalg.norm(model.opt.gravity))
    for t, state in enumerate(states):
        data.qpos[:], data.qvel[:], data.act[:] = state[:nq], state[nq : nq + nv], state[nq + nv :]
        mujoco.mj_forward(model, data)
        mujoco.mj_jacSubtreeCom(model, data, jacobian, root)
        lag = np.sqrt(max(float(data.subtree_com[root][2]), 1e-3) / gravity)
        v = np.zeros((2, 2 * nv + na))
        v[:, :nv], v[:, nv : 2 * nv] = jacobian[:2], lag * jacobian[:2]
        costs[t] = weight * v.T @ v
    return costs


def lqr_gains(body: Humanoid, a: np.ndarray, b: np.ndarray, config: FeedbackConfig = FeedbackConfig(),
              states: np.ndarray | None = None) -> np.ndarray:
    """(S, nu, nx) time-varying LQR gains by the backward Riccati recursion.

    ``states``: the nominal states the steps start from (S or S + 1 of them), needed when
    ``config.clearance``, ``stance`` or ``balance`` > 0 (:func:`swing_clearance_costs` and
    :func:`balance_costs` add to each step's state cost).

    With ``config.risk`` > 0 the cost-to-go ``P`` a step hands back is first inflated as the
    risk-sensitive recursion does for noise ``w ~ N(0, s B B^T)`` entering with the controls:
    ``P~ = P (I - s B B^T P)^-1`` (Jacobson 1973; by Woodbury ``P + s P B (I - s B^T P B)^-1 B^T
    P``), defined while ``s lambda_max(B^T P B) < 1``; ``s`` is ``risk`` times that bound, step by
    step. The gains then stiffen most in the directions the action noise pushes hardest."""
    if not 0.0 <= config.risk < 1.0:
        raise ValueError(f"FeedbackConfig.risk must be in [0, 1), got {config.risk}")
    if config.clearance < 0.0 or config.stance < 0.0 or config.clearance_height <= 0.0 or config.clearance_velocity < 0.0:
        raise ValueError(f"FeedbackConfig clearance and stance weights must be >= 0 and its height > 0, got {config}")
    if config.balance < 0.0:
        raise ValueError(f"FeedbackConfig.balance must be >= 0, got {config.balance}")
    extra = None
    if config.clearance > 0.0 or config.stance > 0.0 or config.balance > 0.0:
        if states is None or len(states) < len(a):
            raise ValueError("FeedbackConfig.clearance, .stance or .balance > 0 needs the nominal states the steps start from")
        extra = np.zeros((len(a), a.shape[1], a.shape[1]))
        if config.clearance > 0.0 or config.stance > 0.0:
            extra += swing_clearance_costs(body, states[: len(a)], config)
        if config.balance > 0.0:
            extra += balance_costs(body, states[: len(a)], config.balance)
    nv = body.nv
    weights = np.zeros(a.shape[1])
    weights[0:3] = config.position
    weights[3:6] = config.orientation
    weights[6:nv] = config.joints
    weights[nv : 2 * nv] = config.velocity
    q, r = np.diag(weights), config.control * np.eye(b.shape[2])
    step_cost = (lambda t: q) if extra is None else (lambda t: q + extra[t])
    p = step_cost(len(a) - 1)
    gains = np.zeros((len(a), b.shape[2], a.shape[1]))
    identity = np.eye(b.shape[2])
    for t in range(len(a) - 1, -1, -1):
        if config.risk > 0.0:
            bpb = b[t].T @ p @ b[t]
            scale = config.risk / np.linalg.eigvalsh(0.5 * (bpb + bpb.T))[-1]
            p = p + scale * p @ b[t] @ np.linalg.solve(identity - scale * bpb, b[t].T @ p)
            p = 0.5 * (p + p.T)
        gains[t] = np.linalg.solve(r + b[t].T @ p @ b[t], b[t].T @ p @ a[t])
        p = step_cost(t) + a[t].T @ p @ (a[t] - b[t] @ gains[t])
        p = 0.5 * (p + p.T)
    return gains


@dataclass
class FeedbackPolicy:
    states: np.ndarray
    controls: np.ndarray
    gains: np.ndarray

    def action(self, model: mujoco.MjModel, data: mujoco.MjData, t: int) -> np.ndarray:
        """``a*_t - K_t (s - s*_t)``, clipped to [-1, 1]."""
        nq, nv = model.nq, model.nv
        dq = np.zeros(nv)
        mujoco.mj_differentiatePos(model, dq, 1.0, self.states[t, :nq], data.qpos)
        deviation = np.concatenate([dq, data.qvel - self.states[t, nq : nq + nv], data.act - self.states[t, nq + nv :]])
        return np.clip(self.controls[t] - self.gains[t] @ deviation, -1.0, 1.0)


@dataclass(frozen=True)
class NoiseResult:
    fall_rate: float
    mean_reward: float
    normalized_length: float


def evaluate(reference: ReferenceTrajectory, policy: FeedbackPolicy | None, controls: np.ndarray, start_state: np.ndarray,
             noise_std: float, rollouts: int, seed: int = 0, feedback: bool = True) -> NoiseResult:
    """Roll out the feedback policy (or the open-loop controls) under i.i.d. action noise."""
    body = load_humanoid()
    env = TrackingEnv(ReferenceFeatures.from_trajectory(reference))
    nq, nv = body.nq, body.nv
    falls, rewards, lengths = 0, [], []
    steps = min(len(controls), env.last_step)
    for k in range(rollouts):
        rng = np.random.default_rng(seed + k)
        env.reset(0)
        env.data.qpos[:], env.data.qvel[:], env.data.act[:] = start_state[:nq], start_state[nq : nq + nv], start_state[nq + nv :]
        mujoco.mj_forward(env.model, env.data)
        survived = 0
        for t in range(steps):
            action = policy.action(env.model, env.data, t) if feedback else controls[t]
            result = env.step(np.clip(action + noise_std * rng.standard_normal(len(action)), -1.0, 1.0))
            rewards.append(result.reward)
            if result.failed:
                falls += 1
                break
            survived = t + 1
        lengths.append(survived / steps)
    return NoiseResult(falls / rollouts, float(np.mean(rewards)), float(np.mean(lengths)))
