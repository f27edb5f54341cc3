"""A "follow" checkbox that keeps a client's camera on the humanoid's pelvis.

Usage::

    follow = FollowCamera(client.gui, client.camera)
    follow.update(root_position)          # (3,) each clock tick
"""

from __future__ import annotations

import numpy as np
import viser


class FollowCamera:
    """Moves the camera with the root, keeping the user's viewing offset and orientation."""

    def __init__(
        self, gui: viser.GuiApi, camera: viser.CameraHandle | None, *, initial: bool = False
    ) -> None:
        self._camera = camera
        self.checkbox = gui.add_checkbox(
            "Follow", initial_value=initial, hint="Keep the camera on the pelvis",
            disabled=camera is None,
        )

    @property
    def enabled(self) -> bool:
        return bool(self.checkbox.value)

    def update(self, root_position: np.ndarray) -> None:
        """Look at ``root_position`` (3,) m from the same offset, when following."""
        camera = self._camera
        if not self.enabled or camera is None or camera.update_timestamp == 0.0:
            return  # not following, or the browser has not reported its camera yet
        target = np.asarray(root_position, dtype=float)
        offset = camera.position - camera.look_at
        if np.allclose(camera.look_at, target, atol=1e-4):
            return
        # Moving the position translates look_at with it, so one message moves both.
        camera.position = target + offset
