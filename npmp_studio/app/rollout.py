"""What a tab plays: a humanoid's qpos per frame, an optional reference ghost, rewards, latents.

Pure data, no GUI. Frame ``i`` is the state after ``i`` control steps; a simulated humanoid that
fell before the end holds its last state, while the ghost goes on with the reference.

Usage::

    rollout = Rollout.from_imitation(reference, run, latents, source=ONE_SHOT)
    rollout.body_qpos(i)       # (nq,) the simulated humanoid at frame i
    rollout.ghost_qpos(i)      # (nq,) the reference at frame i, or None
    rollout.reward_at(i)       # reward of the step that led to frame i, or None
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from npmp_studio.analysis.optimise import run_summary
from npmp_studio.analysis.splice import SpliceResult
from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.model.imitation import ImitationRun

KINEMATIC = "reference"
ONE_SHOT = "one-shot"
OPTIMISED = "optimised"
SPLICE = "splice"
FAILED_RELATIVE_RETURN = 0.5
"""An imitation whose relative return is under this counts as failed (the paper's threshold)."""


@dataclass(frozen=True, eq=False)
class Rollout:
    """One playable motion: ``qpos`` (S, nq) of the shown body; ``ghost`` (N, nq) or None.

    Compared by identity (``eq=False``): the viewer asks "is this still the run I showed?".
    """

    name: str
    source: str
    """``KINEMATIC``, ``ONE_SHOT``, ``OPTIMISED`` or ``SPLICE``."""
    qpos: np.ndarray
    dt_s: float
    ghost: np.ndarray | None = None
    rewards: np.ndarray | None = None
    """(steps,) tracking reward of each simulated step."""
    latents: np.ndarray | None = None
    """(steps, L) the latent of each control step."""
    survived_steps: int | None = None
    total_steps: int | None = None
    relative_return: float | None = None
    normalized_length: float | None = None

    @property
    def num_frames(self) -> int:
        """Frames played: the reference's (ghost's) when there is one, else the body's."""
        return len(self.ghost) if self.ghost is not None else len(self.qpos)

    @property
    def simulated(self) -> bool:
        return self.source != KINEMATIC

    @property
    def failed(self) -> bool:
        """A one-shot/optimised imitation under ``FAILED_RELATIVE_RETURN``, or a fallen splice."""
        if self.relative_return is not None:
            return self.relative_return < FAILED_RELATIVE_RETURN
        if self.survived_steps is not None and self.total_steps is not None:
            return self.survived_steps < self.total_steps
        return False

    def body_qpos(self, frame: int) -> np.ndarray:
        """(nq,) the shown body at ``frame``; the last state after a fall."""
        return self.qpos[min(max(frame, 0), len(self.qpos) - 1)]

    def ghost_qpos(self, frame: int) -> np.ndarray | None:
        """(nq,) the reference at ``frame``, or None without a ghost."""
        if self.ghost is None:
            return None
        return self.ghost[min(max(frame, 0), len(self.ghost) - 1)]

    def reward_at(self, frame: int) -> float | None:
        """Reward of the step into ``frame`` (None at frame 0, after a fall, or unsimulated)."""
        if self.rewards is None or not 1 <= frame <= len(self.rewards):
            return None
        return float(self.rewards[frame - 1])

    def latent_index(self, frame: int) -> int | None:
        """Index into ``latents`` of the step taken from ``frame`` (the last one at the end)."""
        if self.latents is None or len(self.latents) == 0:
            return None
        return min(max(frame, 0), len(self.latents) - 1)

    @staticmethod
    def kinematic(reference: ReferenceTrajectory) -> "Rollout":
        """The reference itself on the body, no simulation (the library-only viewer)."""
        return Rollout(reference.name, KINEMATIC, reference.qpos, reference.dt_s)

    @staticmethod
    def from_imitation(
        reference: ReferenceTrajectory,
        run: ImitationRun,
        latents: np.ndarray,
        *,
        source: str,
        expert_return: float | None,
    ) -> "Rollout":
        """The NPMP's run on ``reference``; the ghost covers the ``run.clip_steps`` steps run."""
        summary = run_summary(run, expert_return)
        return Rollout(
            name=reference.name,
            source=source,
            qpos=run.qpos,
            dt_s=reference.dt_s,
            ghost=reference.qpos[: run.clip_steps + 1],
            rewards=run.rewards,
            latents=np.asarray(latents),
            survived_steps=run.survived_steps,
            total_steps=run.clip_steps,
            relative_return=summary["relative_return"],
            normalized_length=summary["normalized_length"],
        )

    @staticmethod
    def from_splice(result: SpliceResult, *, name: str, dt_s: float) -> "Rollout":
        """A splice's run with its aligned reference frames as the ghost."""
        return Rollout(
            name=name,
            source=SPLICE,
            qpos=result.qpos,
            dt_s=dt_s,
            ghost=result.reference_qpos,
            latents=result.latents,
            survived_steps=result.survived_steps,
            total_steps=result.total_steps,
            normalized_length=result.survived_steps / max(result.total_steps, 1),
        )
