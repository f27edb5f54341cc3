"""The clip's expert as a third humanoid: its feedback law simulated in physics from the clip's
start (:mod:`npmp_studio.analysis.expert_rollout`), drawn ``EXPERT_OFFSET_M`` to the side of
the NPMP's humanoid and its ghost so the three do not overlap.

UI only: :class:`SessionTools` runs the simulation on a worker and hands the run to ``show``.

Usage::

    view = ExpertView(client.gui, client.scene, body.model, root_body_id=..., prefix="/humanoid")
    view.set_available(True, "deepmimic_walk")
    view.show(run)             # ExpertRun
    view.pose(frame)           # each frame while shown
"""

from __future__ import annotations

import mujoco
import numpy as np
import viser

from npmp_studio.analysis.expert_rollout import ExpertRun
from npmp_studio.app.scene import HumanoidScene

EXPERT_SUFFIX = "_expert"
EXPERT_COLOUR = (165, 120, 215)
"""Lavender: apart from the body's brown, the ghost's blue and the error colours (green to red)."""
EXPERT_OPACITY = 0.85
EXPERT_OFFSET_M = np.array([0.0, 1.0, 0.0])
"""World offset of the expert's body: 1 m to the humanoid's left along +y (most clips head
along x), far enough that no limb overlaps."""
CHECKBOX_LABEL = "Show expert (simulated)"


class ExpertView:
    """The "Show expert" checkbox, its status line and the expert's humanoid."""

    def __init__(
        self,
        gui: viser.GuiApi,
        scene: viser.SceneApi,
        model: mujoco.MjModel,
        *,
        root_body_id: int,
        prefix: str,
    ) -> None:
        self.checkbox = gui.add_checkbox(CHECKBOX_LABEL, initial_value=False, disabled=True,
                                         hint="The clip's feedback expert, run in physics from the clip's start")
        self.status = gui.add_markdown("")
        self.body = HumanoidScene(scene, model, root_body_id=root_body_id, prefix=prefix + EXPERT_SUFFIX,
                                  color=EXPERT_COLOUR, opacity=EXPERT_OPACITY)
        self.body.set_visible(False)
        self.run: ExpertRun | None = None
        """The run shown (None when hidden or not simulated yet)."""

    def set_available(self, available: bool, clip: str | None) -> None:
        """Enable the checkbox for a clip with an expert; otherwise disable and hide it."""
        self.checkbox.disabled = not available
        if not available:
            self.hide()
            self.status.content = "" if clip is None else f"_{clip} has no expert_"
        elif not self.checkbox.value:
            self.status.content = ""

    def show_pending(self, clip: str, note: str) -> None:
        self.status.content = f"Simulating the expert of {clip}… {note}".strip()

    def show(self, run: ExpertRun) -> None:
        self.run = run
        fell = "" if run.survived_steps >= run.total_steps else f", fell after {run.survived_steps} steps"
        mean = float(np.mean(run.rewards)) if len(run.rewards) else 0.0
        self.status.content = (f"Expert of {run.clip}: mean reward {mean:.3f} over {len(run.rewards)} steps{fell} "
                               f"(gains: {run.gains_source}; drawn 1 m to the side, lavender)")
        self.body.set_visible(True)

    def hide(self) -> None:
        self.run = None
        self.body.set_visible(False)

    def pose(self, frame: int) -> None:
        """Pose the expert at ``frame`` (its last state after its run ends)."""
        if self.run is None:
            return
        qpos = self.run.qpos[min(max(frame, 0), len(self.run.qpos) - 1)].copy()
        qpos[:3] += EXPERT_OFFSET_M
        self.body.set_qpos(qpos)
