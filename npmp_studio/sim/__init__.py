"""Simulation: the humanoid tracking a reference clip, its observations and its reward.

``TrackingEnv`` steps the position-controlled 2020 CMU humanoid with plain MuJoCo and agrees
with dm_control's ``MultiClipMocapTracking`` task (``comic`` reward) on reward, termination and
observations; ``ReferenceFeatures`` is the clip it follows; the feature table is in
:mod:`npmp_studio.sim.observations`.
"""

from npmp_studio.sim.env import SimState, StepResult, TrackingConfig, TrackingEnv
from npmp_studio.sim.observations import (
    MOCAPACT_REFERENCE,
    PROPRIOCEPTION,
    PROPRIOCEPTION_TABLE,
    REFERENCE_TABLE,
    FeatureSpec,
    Observer,
)
from npmp_studio.sim.reference import ReferenceFeatures
from npmp_studio.sim.reward import RewardConfig, RewardTerms, comic_reward, termination_error

__all__ = [
    "FeatureSpec",
    "MOCAPACT_REFERENCE",
    "Observer",
    "PROPRIOCEPTION",
    "PROPRIOCEPTION_TABLE",
    "REFERENCE_TABLE",
    "ReferenceFeatures",
    "RewardConfig",
    "RewardTerms",
    "SimState",
    "StepResult",
    "TrackingConfig",
    "TrackingEnv",
    "comic_reward",
    "termination_error",
]
