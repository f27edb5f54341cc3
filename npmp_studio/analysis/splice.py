"""Splicing latent sequences: segments ``(clip, start, end)`` of latents, joined by an optional
transition window, run by the decoder in physics from the first segment's start state.

Blending: linear interpolation from the last latent of one segment to the first of the next over
``window`` steps (the AR(1) prior's conditional mean between two fixed ends is close to a
straight line for alpha = 0.95 over a few steps, and the interpolation is deterministic, so a
splice replays identically). The reference the humanoid is scored against is the segments'
frames placed end to end, each later segment turned and shifted so it starts where the previous
one ended; a splice "stays up" while the pelvis is above ``FALLEN_HEIGHT_M`` (the tracking
termination is not used: across a join the pose jumps by design).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.clips.trajectory import ClipInfo, ReferenceTrajectory
from npmp_studio.model.imitation import EVAL_CONFIG, encode_reference, make_env
from npmp_studio.model.networks import NPMP
from npmp_studio.sim import ReferenceFeatures, RewardConfig, TrackingEnv

FALLEN_HEIGHT_M = 0.5
"""Pelvis height under which the walker is down (standing: ~0.9 m, crawling: ~0.45 m)."""

_SPEC = re.compile(r"^(?P<clip>[^:]+):(?P<start>\d+)-(?P<end>\d+)$")


@dataclass(frozen=True)
class Segment:
    clip: str
    start: int
    end: int
    """Exclusive, in control steps of the clip."""

    @staticmethod
    def parse(text: str) -> "Segment":
        match = _SPEC.match(text.strip())
        if not match:
            raise ValueError(f"segment {text!r}: expected CLIP:START-END (control steps), e.g. cmu_007_08:0-60")
        return Segment(match["clip"], int(match["start"]), int(match["end"]))


def _yaw(quaternion: np.ndarray) -> float:
    matrix = np.zeros(9)
    mujoco.mju_quat2Mat(matrix, quaternion)
    return math.atan2(matrix[3], matrix[0])


def _aligned(qpos: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """``qpos`` frames turned about z and shifted so the first frame's root sits on ``anchor``'s."""
    turn = _yaw(anchor[3:7]) - _yaw(qpos[0, 3:7])
    rotation = np.array([math.cos(turn / 2), 0.0, 0.0, math.sin(turn / 2)])
    cos, sin = math.cos(turn), math.sin(turn)
    out = qpos.copy()
    offset = qpos[:, :2] - qpos[0, :2]
    out[:, 0] = anchor[0] + cos * offset[:, 0] - sin * offset[:, 1]
    out[:, 1] = anchor[1] + sin * offset[:, 0] + cos * offset[:, 1]
    for frame in out:
        mujoco.mju_mulQuat(frame[3:7], rotation, frame[3:7].copy())
    return out


@dataclass
class SpliceResult:
    stayed_up: bool
    survived_steps: int
    total_steps: int
    segments: list[dict]
    qpos: np.ndarray
    """(survived + 1, nq) the simulated walker."""
    reference_qpos: np.ndarray
    latents: np.ndarray
    rewards: np.ndarray
    """(steps run,) the comic reward against the joined reference, per step."""

    def as_dict(self) -> dict:
        return {"stayed_up": self.stayed_up, "survived_steps": self.survived_steps, "total_steps": self.total_steps,
                "segments": self.segments}


def splice(model: NPMP, library: ClipLibrary, segments: list[Segment], window: int = 0,
           latents_by_clip: dict[str, np.ndarray] | None = None) -> SpliceResult:
    """Run a splice. ``latents_by_clip`` overrides the one-shot latents of a clip (e.g. optimised)."""
    if not segments:
        raise ValueError("a splice needs at least one segment")
    if window < 0:
        raise ValueError(f"transition window {window} must be >= 0")
    known = {info.name for info in library.infos()}
    latents_by_clip = dict(latents_by_clip or {})
    pieces, frames, spans = [], [], []
    anchor = None
    for index, segment in enumerate(segments):
        if segment.clip not in known:
            raise ValueError(f"segment {index + 1} ({segment.clip}:{segment.start}-{segment.end}): no clip {segment.clip!r} in {library.path}")
        reference = library.load(segment.clip)
        if segment.clip not in latents_by_clip:
            latents_by_clip[segment.clip] = encode_reference(model, make_env(reference))
        latents = latents_by_clip[segment.clip]
        if not 0 <= segment.start < segment.end <= len(latents):
            raise ValueError(f"segment {index + 1} ({segment.clip}:{segment.start}-{segment.end}): frames must satisfy "
                             f"0 <= start < end <= {len(latents)} (the clip's control steps)")
        qpos = reference.qpos[segment.start : segment.end + 1]
        if frames:
            qpos = _aligned(qpos, anchor)
            if window:
                blend = np.linspace(0.0, 1.0, window + 2)[1:-1, None]
                pieces.append((1 - blend) * pieces[-1][-1] + blend * latents[segment.start])
                frames.append(np.repeat(qpos[:1], window, axis=0))
        begin = sum(len(p) for p in pieces)
        pieces.append(latents[segment.start : segment.end])
        frames.append(qpos[:-1] if index < len(segments) - 1 else qpos)
        anchor = qpos[-1]  # where the segment ends: the next one starts here
        spans.append((begin, begin + segment.end - segment.start))
    latents = np.concatenate(pieces).astype(np.float32)
    reference_qpos = np.concatenate(frames)
    # The env needs K = 5 frames beyond the last step: hold the final frame.
    padded = np.vstack([reference_qpos, np.repeat(reference_qpos[-1:], 6, axis=0)])
    first = library.load(segments[0].clip)
    joined = ReferenceTrajectory(padded, ClipInfo(name="splice", source="splice", format="splice"), first.dt_s)
    env = TrackingEnv(ReferenceFeatures.from_trajectory(joined),
                      replace(EVAL_CONFIG, reward=RewardConfig(termination_error_threshold=math.inf)))
    result = _run(model, env, latents)
    rewards, survived, qpos = result
    records = []
    for segment, (begin, end) in zip(segments, spans):
        done = max(0, min(survived, end) - begin)
        records.append({"clip": segment.clip, "start": segment.start, "end": segment.end, "steps_survived": done,
                        "steps": end - begin,
                        "mean_reward": round(float(np.mean(rewards[begin : begin + done])), 4) if done else 0.0})
    return SpliceResult(survived == len(latents), survived, len(latents), records, qpos, reference_qpos, latents, rewards)


def _run(model: NPMP, env: TrackingEnv, latents: np.ndarray):
    import torch

    from npmp_studio.datasets.features import split_observation

    env.reset(0)
    rewards, qpos, survived = [], [env.data.qpos.copy()], 0
    pelvis = env.body.root_body_id
    with torch.no_grad():
        z = torch.from_numpy(latents)
        for t in range(len(latents)):
            proprio, _ = split_observation(env)
            action = model.decode(torch.from_numpy(proprio)[None], z[t : t + 1])[0].numpy()
            result = env.step(action)
            rewards.append(result.reward)
            qpos.append(env.data.qpos.copy())
            if result.failed or env.data.xpos[pelvis, 2] < FALLEN_HEIGHT_M:
                break
            survived = t + 1
    return np.asarray(rewards), survived, np.asarray(qpos)
