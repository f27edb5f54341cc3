"""A clip from outside the library (an upload) made ready for the NPMP and imitated one-shot.

Library clips reach the model through the references stage (contact labels, stance/flight
repair, dynamics-aware optimisation: ``assets/references.h5``), and the NPMP was trained on
those. An imported clip gets the same preparation (:func:`prepare_reference`, the stage's own
``process_clip``), then the same one-shot imitation as a library clip
(``LatentSession.imitate``): encode the reference into posterior-mean latents, run the decoder
closed loop in physics from the clip's first frame.

Usage::

    ready = prepare_reference(clip)                        # ReferenceTrajectory, physically consistent
    latents, run = one_shot_reference(session.model, ready)  # (T, L), ImitationRun
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.model.imitation import ImitationRun, encode_reference, imitate, make_env
from npmp_studio.model.networks import NPMP
from npmp_studio.references.stage import ReferenceConfig, process_clip
from npmp_studio.sim import TrackingConfig

Stage = Callable[[str], None]
"""Told the name of each step as it starts (progress for a user)."""


def min_frames() -> int:
    """Frames a clip needs for tracking: the reference features look 5 frames ahead."""
    return int(max(TrackingConfig().ref_steps)) + 2


def prepare_reference(
    clip: ReferenceTrajectory, config: ReferenceConfig = ReferenceConfig()
) -> ReferenceTrajectory:
    """``clip`` made physically consistent as the references stage makes a library clip; its
    retarget report gains the stage's before/after under ``notes["references"]``."""
    if clip.num_frames < min_frames():
        raise ValueError(
            f"{clip.info.source}: {clip.num_frames} frames at {1 / clip.dt_s:.0f} Hz "
            f"({clip.duration_s:.2f} s); the NPMP needs at least {min_frames()}"
        )
    result = process_clip(clip, config)
    report = clip.info.report
    if report is not None:
        report = dataclasses.replace(report, notes={**report.notes, "references": result.report})
    return dataclasses.replace(clip, qpos=result.qpos).with_info(report=report)


def one_shot_reference(model: NPMP, reference: ReferenceTrajectory) -> tuple[np.ndarray, ImitationRun]:
    """One-shot latents (T, L) of ``reference`` and the decoder's run on it in physics.

    Inference only (``torch.no_grad`` inside both calls), so it may overlap another thread's
    use of the same model: a latent optimisation elsewhere toggles ``requires_grad`` on the
    parameters, which no-grad inference does not read."""
    env = make_env(reference)
    latents = encode_reference(model, env)
    return latents, imitate(model, env, latents)
