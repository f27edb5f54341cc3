"""What the user downloads from a tab: the rollout on screen as arrays (``.npz``) and the names
of the exported files. Pure data, no GUI (the video itself is ``video.py``).

The ``.npz`` holds (loadable with ``np.load`` alone, no pickle)::

    qpos (S, nq)       the shown humanoid, frame i after i control steps
    reference_qpos (N, nq)   the reference ghost (absent for a kinematic clip)
    rewards (S - 1,)   tracking reward per simulated step (absent when not simulated)
    latents (steps, L) the latent of each control step (absent without a model)
    clip, source, model_id   strings; dt_s, survived_steps, total_steps, relative_return

Usage::

    data = rollout_npz(session.rollout, model_id=service.session.model_id)   # bytes
    name = export_name(session.rollout, "npz")                               # "deepmimic_walk_one-shot.npz"
"""

from __future__ import annotations

import io
import re

import numpy as np

from npmp_studio.app.rollout import Rollout

_UNSAFE = re.compile(r"[^A-Za-z0-9_.+-]+")


def rollout_arrays(rollout: Rollout, *, model_id: str = "") -> dict[str, np.ndarray]:
    """The ``.npz`` fields of ``rollout`` (see the module docstring); arrays only."""
    arrays: dict[str, np.ndarray] = {
        "qpos": np.asarray(rollout.qpos, dtype=np.float64),
        "clip": np.array(rollout.name),
        "source": np.array(rollout.source),
        "model_id": np.array(model_id),
        "dt_s": np.array(float(rollout.dt_s)),
    }
    optional = {"reference_qpos": rollout.ghost, "rewards": rollout.rewards, "latents": rollout.latents}
    for key, value in optional.items():
        if value is not None:
            arrays[key] = np.asarray(value, dtype=np.float64)
    scalars = {"survived_steps": rollout.survived_steps, "total_steps": rollout.total_steps,
               "relative_return": rollout.relative_return}
    for key, value in scalars.items():
        if value is not None:
            arrays[key] = np.array(value)
    return arrays


def rollout_npz(rollout: Rollout, *, model_id: str = "") -> bytes:
    """``rollout_arrays`` as the bytes of a compressed ``.npz``."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **rollout_arrays(rollout, model_id=model_id))
    return buffer.getvalue()


def human_size(num_bytes: int) -> str:
    """``"740 KB"`` or ``"2.1 MB"``."""
    return f"{num_bytes / 2**20:.1f} MB" if num_bytes >= 2**20 else f"{max(num_bytes, 1) / 1024:.0f} KB"


def export_name(rollout: Rollout, extension: str) -> str:
    """``<clip>_<source>.<extension>``, with anything unsafe in a file name replaced by ``_``
    (a splice's name holds ``:`` and spaces)."""
    stem = _UNSAFE.sub("_", f"{rollout.name}_{rollout.source}").strip("_")[:120] or "rollout"
    return f"{stem}.{extension}"
