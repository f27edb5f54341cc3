"""The splice board in the scene: the timeline strip, the palette row and a labelled box per
segment, which the user drags with the mouse (viser's scene-node ``on_drag``).

The logic of a drop lives in :mod:`splice_board`; this module only draws the board, moves a
box with the pointer and reports where it was let go (``on_drop(uid, u, v)``, board-local m).

Usage::

    view = SpliceBoardView(client.scene, on_drop=panel.dropped, colour_of=lambda clip: (31, 119, 180))
    view.render(board, window=10)      # after every change: adds, moves and removes boxes
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import viser

from npmp_studio.app.splice_board import BoardLayout, BoardPose, Slot, SpliceBoard

BOARD_NODE = "/splice_board"
BOARD_POSE = BoardPose(position=(1.2, -2.2, 0.6), yaw_rad=np.pi / 4.0)
"""Between the humanoid and the initial camera at (3, -3, 1.8), at knee height and square to it
(the board's x runs along the view's right, (1, 1, 0) / sqrt 2): in a 900 x 600 view it spans
x = 80 to 545 px, under the latent map and clear of the GUI panel on the right. Fixed in the
world: a target that walked with the humanoid would run away from the mouse."""
DRAG_DEPTH_M = -0.08
"""A dragged box rides this far in front of the board (board y < 0 faces the camera)."""
_STRIP_COLOUR = (205, 205, 205)
_PALETTE_ROW_COLOUR = (232, 232, 232)
_ROW_OPACITY = 0.6
_DEFAULT_COLOUR = (127, 127, 127)
_TITLE_RISE_M = 0.2
"""The palette's title this far above its row: over the boxes' own two-line labels."""


def box_label(slot: Slot) -> str:
    """What a box says: the clip and its steps."""
    segment = slot.item.segment
    return f"{segment.clip}\n{segment.start}-{segment.end}"


class SpliceBoardView:
    """One tab's board nodes; ``render`` makes them match a :class:`SpliceBoard`."""

    def __init__(
        self,
        scene: viser.SceneApi,
        *,
        on_drop: Callable[[int, float, float], None],
        colour_of: Callable[[str], tuple[int, int, int]] = lambda _clip: _DEFAULT_COLOUR,
        layout: BoardLayout = BoardLayout(),
        pose: BoardPose = BOARD_POSE,
        prefix: str = BOARD_NODE,
    ) -> None:
        self._scene = scene
        self._on_drop = on_drop
        self._colour_of = colour_of
        self.layout = layout
        self.pose = pose
        self._prefix = prefix
        self.boxes: dict[int, viser.BoxHandle] = {}
        """{item uid: its box}, palette and timeline alike."""
        self._widths: dict[int, float] = {}
        self._rest: dict[int, np.ndarray] = {}
        """{uid: board-local centre (3,) the box rests at}."""
        self._grab: dict[int, np.ndarray] = {}
        """{uid: box centre minus grab point (3,), board-local} while a drag is on."""
        self.frame = scene.add_frame(prefix, show_axes=False, position=pose.position, wxyz=pose.wxyz)
        half = layout.strip_length_m / 2.0
        scene.add_box(
            f"{prefix}/strip", _STRIP_COLOUR,
            dimensions=(layout.strip_length_m, 0.01, layout.box_height_m + 0.04),
            position=(0.0, layout.box_depth_m, layout.timeline_v_m), opacity=_ROW_OPACITY,
            cast_shadow=False, receive_shadow=False,
        )
        scene.add_box(
            f"{prefix}/palette_row", _PALETTE_ROW_COLOUR,
            dimensions=(layout.strip_length_m, 0.01, layout.box_height_m + 0.04),
            position=(0.0, layout.box_depth_m, layout.palette_v_m), opacity=_ROW_OPACITY,
            cast_shadow=False, receive_shadow=False,
        )
        scene.add_label(
            f"{prefix}/strip_label", "Splice timeline (drag segments here)",
            position=(-half, 0.0, layout.timeline_v_m - layout.box_height_m), anchor="top-left",
        )
        scene.add_label(
            f"{prefix}/palette_label", "Palette (marked segments)",
            position=(-half, 0.0, layout.palette_v_m + _TITLE_RISE_M), anchor="bottom-left",
        )

    def render(self, board: SpliceBoard, *, window: int) -> None:
        """Add, resize, move and remove boxes so the scene shows ``board``."""
        slots = board.palette_slots() + board.timeline_slots(window)
        wanted = {slot.item.uid for slot in slots}
        for uid in [uid for uid in self.boxes if uid not in wanted]:
            self._forget(uid)
        for slot in slots:
            uid = slot.item.uid
            centre = np.array([slot.u, 0.0, slot.v])
            box = self.boxes.get(uid)
            if box is None or not np.isclose(self._widths[uid], slot.width_m):
                if box is not None:
                    self._forget(uid)
                self._add(slot, centre)
            elif uid not in self._grab:  # a box being dragged stays under the pointer
                box.position = centre
            self._rest[uid] = centre

    def world_centre(self, uid: int) -> np.ndarray:
        """(3,) world position of box ``uid``'s centre now (for tests driving a mouse)."""
        return self.pose.to_world(np.asarray(self.boxes[uid].position))

    def _add(self, slot: Slot, centre: np.ndarray) -> None:
        uid = slot.item.uid
        layout = self.layout
        box = self._scene.add_box(
            f"{self._prefix}/item_{uid}", self._colour_of(slot.item.segment.clip),
            dimensions=(slot.width_m, layout.box_depth_m, layout.box_height_m),
            position=centre, cast_shadow=False, receive_shadow=False,
        )
        # Above the box, not on it: a label is drawn over the canvas and would take the press
        # that should grab the box.
        self._scene.add_label(
            f"{self._prefix}/item_{uid}/label", box_label(slot),
            position=(0.0, -layout.box_depth_m / 2.0, layout.box_height_m / 2.0 + 0.01),
            anchor="bottom-center", font_screen_scale=0.6,
        )
        self.boxes[uid] = box
        self._widths[uid] = slot.width_m

        # async: viser awaits these on its event loop, so the phases of one drag arrive in order
        # (plain callbacks go to a thread pool and an update could overtake its start).
        @box.on_drag
        async def _dragged(event: viser.SceneNodeDragEvent[viser.BoxHandle]) -> None:
            self._drag(uid, event)

    def _drag(self, uid: int, event: viser.SceneNodeDragEvent[viser.BoxHandle]) -> None:
        box = self.boxes.get(uid)
        if box is None:
            return
        pointer = self.pose.to_local(np.asarray(event.end_position))
        if event.phase == "start":
            grabbed = self.pose.to_local(np.asarray(event.start_position))
            self._grab[uid] = np.asarray(box.position, dtype=float) - grabbed
            return
        offset = self._grab.get(uid) if event.phase == "update" else self._grab.pop(uid, None)
        if offset is None:
            return  # a drag that began before this box was (re)built
        centre = pointer + offset
        if event.phase == "update":
            box.position = np.array([centre[0], DRAG_DEPTH_M, centre[2]])
            return
        rest = self._rest.get(uid)
        if rest is not None:
            box.position = rest  # render() then moves it wherever the drop put it
        self._on_drop(uid, float(centre[0]), float(centre[2]))

    def _forget(self, uid: int) -> None:
        box = self.boxes.pop(uid)
        self._widths.pop(uid, None)
        self._rest.pop(uid, None)
        self._grab.pop(uid, None)
        box.remove()  # its label is its child and goes with it
