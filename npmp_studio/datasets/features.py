"""What the NPMP sees of an environment step: proprioception s_t and the reference features.

Both are the :class:`npmp_studio.sim.TrackingEnv` observation split in two: the proprioceptive
features (224 numbers, the decoder's and experts' state) and the reference features (the next
K = 5 reference frames relative to the current body, 1085 numbers, the encoder's input).
"""

from __future__ import annotations

import numpy as np

from npmp_studio.sim import TrackingEnv


def split_observation(env: TrackingEnv) -> tuple[np.ndarray, np.ndarray]:
    """(proprioception, reference features) of the environment's current step, float32."""
    observation = env.observation()
    proprio = set(env.config.proprioception)
    own = [v for k, v in observation.items() if k in proprio]
    ref = [v for k, v in observation.items() if k not in proprio]
    return np.concatenate(own).astype(np.float32), np.concatenate(ref).astype(np.float32)


def physics_state(env: TrackingEnv) -> np.ndarray:
    """(nq + nv + na,) qpos, qvel, act: the expert's state."""
    return np.concatenate([env.data.qpos, env.data.qvel, env.data.act])


def feature_sizes(env: TrackingEnv) -> tuple[int, int]:
    """(proprioception size, reference-feature size) of the environment's configuration."""
    sizes = env.observation_sizes()
    proprio = sum(sizes[name] for name in env.config.proprioception)
    return proprio, sum(sizes.values()) - proprio
