"""Colour each body of the shown humanoid by how far it is from the reference at this frame
(:mod:`npmp_studio.analysis.body_error`: green under 5 cm, yellow, red from 30 cm).

A body's colour is sent only when its quantised error level changes, so a steady rollout costs
no traffic; turning the colouring off puts the bodies' own colours back.

Usage::

    colouring = BodyColouring(scene, body.model)
    colouring.apply(sim_qpos, ref_qpos)     # (nq,) each; colours the bodies
    colouring.restore()                     # the material colours again
"""

from __future__ import annotations

import mujoco
import numpy as np

from npmp_studio.analysis.body_error import ErrorColourScale, body_position_errors_cm, error_colours, error_levels
from npmp_studio.app.scene import HumanoidScene


def legend_markdown(scale: ErrorColourScale = ErrorColourScale()) -> str:
    return (f"Body colour = position error vs the reference: green < {scale.good_cm:g} cm, "
            f"yellow, red >= {scale.bad_cm:g} cm")


class BodyColouring:
    """Error colours on the bodies of one :class:`HumanoidScene` (not thread-safe: call it under
    the tab's lock)."""

    def __init__(self, scene: HumanoidScene, model: mujoco.MjModel, scale: ErrorColourScale = ErrorColourScale()) -> None:
        self._scene = scene
        self._model = model
        self._data = mujoco.MjData(model)
        self.scale = scale
        self._own = scene.body_colours()
        """{body id: its material colour}, to restore."""
        self._levels: np.ndarray | None = None
        self.errors_cm: np.ndarray | None = None
        """(B,) errors of the last ``apply``, in ``scene.body_ids`` order."""

    @property
    def active(self) -> bool:
        return self._levels is not None

    def apply(self, qpos: np.ndarray, reference_qpos: np.ndarray) -> None:
        """Colour the bodies by the error between ``qpos`` and ``reference_qpos`` (nq,)."""
        ids = self._scene.body_ids
        errors = body_position_errors_cm(self._model, qpos, reference_qpos, ids, data=self._data)
        levels = error_levels(errors, self.scale)
        colours = error_colours(errors, self.scale)
        changed = {int(body_id): tuple(int(c) for c in colours[k]) for k, body_id in enumerate(ids)
                   if self._levels is None or levels[k] != self._levels[k]}
        if changed:
            self._scene.set_body_colours(changed)
        self._levels, self.errors_cm = levels, errors

    def restore(self) -> None:
        """Give every body its own colour back (no-op when not coloured)."""
        if self._levels is None:
            return
        self._scene.set_body_colours(self._own)
        self._levels = self.errors_cm = None
