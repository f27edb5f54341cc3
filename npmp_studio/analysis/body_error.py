"""How far each body of a simulated humanoid is from where its reference has it, by MuJoCo's
forward kinematics of the two ``qpos``; and a green-to-red colour for each error.

Pure functions (each call uses its own ``MjData`` unless given one), so the app can colour a
frame from any thread and the tests can check them on hand-made poses.

Usage::

    errors_cm = body_position_errors_cm(body.model, sim_qpos, ref_qpos, body_ids)   # (B,)
    rgb = error_colours(errors_cm)                                                    # (B, 3) uint8
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class ErrorColourScale:
    """Green up to ``good_cm``, red from ``bad_cm``, through yellow in between."""

    good_cm: float = 5.0
    bad_cm: float = 30.0
    good_rgb: tuple[int, int, int] = (40, 170, 60)
    middle_rgb: tuple[int, int, int] = (235, 200, 40)
    bad_rgb: tuple[int, int, int] = (215, 40, 35)
    levels: int = 12
    """Colours are quantised to this many steps between good and bad, so a viewer resends a
    body's colour only when its error moves by a step (~2 cm), not on every frame."""


def body_positions_m(model: mujoco.MjModel, qpos: np.ndarray, data: mujoco.MjData | None = None) -> np.ndarray:
    """(nbody, 3) world positions of every body's frame at ``qpos`` (nq,), metres."""
    qpos = np.asarray(qpos, dtype=float)
    if qpos.shape != (model.nq,):
        raise ValueError(f"qpos must have shape ({model.nq},), got {qpos.shape}")
    data = mujoco.MjData(model) if data is None else data
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    return data.xpos.copy()


def body_position_errors_cm(
    model: mujoco.MjModel,
    qpos: np.ndarray,
    reference_qpos: np.ndarray,
    body_ids: np.ndarray | None = None,
    *,
    data: mujoco.MjData | None = None,
) -> np.ndarray:
    """(B,) distance in cm between each body's frame at ``qpos`` and at ``reference_qpos``
    (both (nq,)), for ``body_ids`` (B,) or every body. The bodies' world positions are
    compared as they are: a humanoid that drifted sideways is off everywhere, as it looks."""
    ids = np.arange(model.nbody) if body_ids is None else np.asarray(body_ids, dtype=int)
    simulated = body_positions_m(model, qpos, data)[ids]
    reference = body_positions_m(model, reference_qpos, data)[ids]
    return 100.0 * np.linalg.norm(simulated - reference, axis=-1)


def error_levels(errors_cm: np.ndarray, scale: ErrorColourScale = ErrorColourScale()) -> np.ndarray:
    """(B,) integer level in ``[0, scale.levels]``: 0 at or under ``good_cm``, ``levels`` at or
    over ``bad_cm``, linear (rounded) between."""
    if scale.bad_cm <= scale.good_cm:
        raise ValueError(f"bad_cm ({scale.bad_cm}) must exceed good_cm ({scale.good_cm})")
    share = (np.asarray(errors_cm, dtype=float) - scale.good_cm) / (scale.bad_cm - scale.good_cm)
    return np.round(np.clip(share, 0.0, 1.0) * scale.levels).astype(int)


def error_colours(errors_cm: np.ndarray, scale: ErrorColourScale = ErrorColourScale()) -> np.ndarray:
    """(B, 3) uint8 colours of the errors (B,) in cm: green, yellow halfway, red."""
    share = error_levels(errors_cm, scale) / scale.levels  # (B,) in [0, 1]
    good, middle, bad = (np.asarray(c, dtype=float) for c in (scale.good_rgb, scale.middle_rgb, scale.bad_rgb))
    lower = good + (middle - good) * np.clip(2.0 * share, 0.0, 1.0)[:, None]
    rgb = np.where((share <= 0.5)[:, None], lower, middle + (bad - middle) * np.clip(2.0 * share - 1.0, 0.0, 1.0)[:, None])
    return np.round(rgb).astype(np.uint8)
