"""Left/right mirrored copies of the BC rollouts (the paper's bilateral-symmetry augmentation).

Every logged step is mirrored in physics, not in feature space: the logged physics state
(qpos, qvel, act) is reflected (:mod:`npmp_studio.clips.mirror`), placed in a
:class:`~npmp_studio.sim.TrackingEnv` of the mirrored reference at the same clip step, and
observed there, so the proprioception (sensors, contacts, end effectors) and the reference
features are exactly what the walker would see in the mirrored situation. The expert's mean
action (the cloning target) and the executed action are mirrored through the servos' target
angles. The joint ranges are not exactly symmetric (e.g. the humeri), so a mirrored angle or
control beyond its range is clipped: the mirror of a pose at a limit is the nearest pose the
humanoid can take.
"""

from __future__ import annotations

import numpy as np

from npmp_studio.clips.catalog import mirrored_copy
from npmp_studio.clips.mirror import mirror_controls, mirror_qpos, mirror_qvel
from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.datasets.features import split_observation
from npmp_studio.sim import ReferenceFeatures, TrackingEnv


def mirror_states(body, states: np.ndarray) -> np.ndarray:
    """(N, nq + nv + na) physics states -> their mirror images."""
    nq, nv = body.nq, body.nv
    return np.concatenate(
        [mirror_qpos(body, states[:, :nq]), mirror_qvel(body, states[:, nq : nq + nv]), mirror_controls(body, states[:, nq + nv :])],
        axis=1,
    )


def mirror_bc(reference: ReferenceTrajectory, arrays: dict[str, np.ndarray], nominal_controls: np.ndarray) -> dict[str, np.ndarray]:
    """The mirrored copy of one clip's BC arrays (as :class:`npmp_studio.datasets.bc.Rollouts`).

    ``nominal_controls`` (S, 56): the expert's nominal controls, the "last control" an episode
    starting at step k > 0 was placed with (see ``start_on_nominal``)."""
    env = TrackingEnv(ReferenceFeatures.from_trajectory(mirrored_copy(reference)))
    body = env.body
    nq, nv = body.nq, body.nv
    states = mirror_states(body, arrays["state"].astype(float))
    mean_action = mirror_controls(body, arrays["mean_action"].astype(float))
    action = mirror_controls(body, arrays["action"].astype(float))
    nominal = mirror_controls(body, nominal_controls.astype(float))
    proprio, features = [], []
    first_of_episode = set(int(s) for s in arrays["episode_start"])
    for i, state in enumerate(states):
        step = int(arrays["time_step"][i])
        if i in first_of_episode:
            last = nominal[step - 1] if step > 0 else np.zeros(body.model.nu)
        else:
            last = action[i - 1]
        env.place(state[:nq], state[nq : nq + nv], state[nq + nv :], step, last)
        own, ref = split_observation(env)
        proprio.append(own)
        features.append(ref)
    out = dict(arrays)
    out.update(
        proprio=np.asarray(proprio, np.float32),
        reference=np.asarray(features, np.float32),
        state=states.astype(np.float32),
        mean_action=mean_action.astype(np.float32),
        action=action.astype(np.float32),
    )
    return out
