"""The simulated body: dm_control's 2020 position-controlled CMU humanoid on a flat floor.

Every stage imports the body from here; nothing else builds or indexes the model.
"""

from npmp_studio.humanoid.model import (
    CONTROL_DT_S,
    PHYSICS_DT_S,
    Humanoid,
    load_humanoid,
)

__all__ = ["CONTROL_DT_S", "PHYSICS_DT_S", "Humanoid", "load_humanoid"]
