"""The splice board's logic, without viser: a palette of latent segments and a timeline that a
drag and drop edits. Where a segment is let go (its position on the board) says what happens.

The board is a vertical plane in the scene; its local frame has x along the timeline (left to
right), z up and y towards the back. Positions here are ``(u, v)`` = (local x, local z) in m.

Rules of a drop (:meth:`SpliceBoard.drop`):

- a palette segment let go on the timeline strip is copied into the timeline, at the place
  its position says (the palette keeps it, to be used again);
- a timeline segment let go on the strip moves to that place;
- a timeline segment let go anywhere else leaves the timeline;
- a palette segment let go off the board (neither strip nor palette row) leaves the palette;
  let go on the palette row, it goes back to its slot.

Usage::

    board = SpliceBoard()
    walk = board.add_to_palette(Segment("cmu_002_01", 0, 60))
    board.drop(walk.uid, u=0.0, v=BoardLayout().timeline_v_m)   # -> DropOutcome.INSERTED
    board.specs                                                   # ["cmu_002_01:0-60"]
    board.timeline_slots(window=10)                                # where to draw each box
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from npmp_studio.analysis.splice import Segment


@dataclass(frozen=True)
class BoardLayout:
    """Geometry of the board in its local frame (m)."""

    strip_length_m: float = 2.4
    """The timeline strip runs over u in [-strip_length_m / 2, strip_length_m / 2]."""
    timeline_v_m: float = 0.0
    """Height of the timeline row."""
    palette_v_m: float = 0.35
    """Height of the palette row, above the timeline."""
    row_tolerance_m: float = 0.12
    """A drop this close (vertically) to a row lands on it: half a box and a margin."""
    end_tolerance_m: float = 0.15
    """A drop up to this far past either end of the strip still lands on it."""
    box_height_m: float = 0.1
    box_depth_m: float = 0.05
    palette_box_m: float = 0.34
    """Width of a palette box; palette slots are this plus ``gap_m`` apart."""
    metres_per_step: float = 0.02
    """Timeline box width per control step (0.6 m for 30 steps), shrunk to fit the strip."""
    gap_m: float = 0.03
    """Least gap between two timeline boxes (a transition window widens it)."""
    palette_capacity: int = 6
    """Palette slots on the row; adding to a full palette drops its oldest segment."""


@dataclass(frozen=True)
class Item:
    """A segment on the board; ``uid`` names its scene node (a copy on the timeline gets its own)."""

    uid: int
    segment: Segment

    @property
    def spec(self) -> str:
        return f"{self.segment.clip}:{self.segment.start}-{self.segment.end}"

    @property
    def steps(self) -> int:
        return self.segment.end - self.segment.start


@dataclass(frozen=True)
class Slot:
    """Where an item's box sits: centre ``(u, v)`` and width ``width_m`` (m)."""

    item: Item
    u: float
    v: float
    width_m: float


class Zone(enum.Enum):
    TIMELINE = "timeline"
    PALETTE = "palette"
    OUTSIDE = "outside"


class DropOutcome(enum.Enum):
    INSERTED = "inserted"
    """A palette segment was copied into the timeline."""
    MOVED = "moved"
    """A timeline segment took another place (possibly its own)."""
    REMOVED = "removed"
    """The segment left the timeline or the palette."""
    RETURNED = "returned"
    """A palette segment went back to its slot."""


class UnknownItem(KeyError):
    """No item of that uid on the board (it was removed meanwhile, e.g. by another drop)."""


def zone_of(layout: BoardLayout, u: float, v: float) -> Zone:
    """Which part of the board the point ``(u, v)`` (m, board-local) is on."""
    half = layout.strip_length_m / 2.0 + layout.end_tolerance_m
    if abs(u) <= half and abs(v - layout.timeline_v_m) <= layout.row_tolerance_m:
        return Zone.TIMELINE
    palette_end = palette_u(layout, layout.palette_capacity - 1) + layout.palette_box_m
    palette_start = -layout.strip_length_m / 2.0 - layout.end_tolerance_m
    if palette_start <= u <= palette_end and abs(v - layout.palette_v_m) <= layout.row_tolerance_m:
        return Zone.PALETTE
    return Zone.OUTSIDE


def palette_u(layout: BoardLayout, index: int) -> float:
    """Centre u (m) of palette slot ``index``, from the strip's left end."""
    return -layout.strip_length_m / 2.0 + (index + 0.5) * layout.palette_box_m + index * layout.gap_m


def timeline_scale(layout: BoardLayout, steps: list[int], window: int) -> float:
    """Metres per step that fit boxes of ``steps`` steps, with ``window``-step transitions
    between them, into the strip (``layout.metres_per_step`` when they fit as they are)."""
    if not steps:
        return layout.metres_per_step
    gaps = (len(steps) - 1) * layout.gap_m
    span = sum(steps) + (len(steps) - 1) * window
    room = max(layout.strip_length_m - gaps, 1e-6)
    return min(layout.metres_per_step, room / max(span, 1))


@dataclass
class SpliceBoard:
    """The palette and the timeline; every change goes through a method (not thread-safe on its
    own: the panel calls it under its lock)."""

    layout: BoardLayout = field(default_factory=BoardLayout)
    palette: list[Item] = field(default_factory=list)
    timeline: list[Item] = field(default_factory=list)
    _next_uid: int = 0

    @property
    def specs(self) -> list[str]:
        """The timeline as ``clip:start-end`` strings, in order (what a run splices)."""
        return [item.spec for item in self.timeline]

    def item(self, uid: int) -> Item:
        for item in (*self.palette, *self.timeline):
            if item.uid == uid:
                return item
        raise UnknownItem(uid)

    def add_to_palette(self, segment: Segment) -> Item:
        """Put ``segment`` in the palette (the oldest leaves a full palette); ValueError unless
        0 <= start < end."""
        item = self._new(segment)
        self.palette.append(item)
        del self.palette[: max(0, len(self.palette) - self.layout.palette_capacity)]
        return item

    def append(self, segment: Segment) -> Item:
        """Put ``segment`` at the end of the timeline; ValueError unless 0 <= start < end."""
        item = self._new(segment)
        self.timeline.append(item)
        return item

    def remove(self, index: int) -> None:
        """Take timeline segment ``index`` off the timeline."""
        del self.timeline[index]

    def move(self, index: int, offset: int) -> int:
        """Move timeline segment ``index`` by ``offset`` places (clamped); returns its new index."""
        target = min(max(index + offset, 0), len(self.timeline) - 1)
        self.timeline.insert(target, self.timeline.pop(index))
        return target

    def insert_index(self, u: float, window: int, *, without: int | None = None) -> int:
        """Timeline place for a box let go at ``u`` (m): the number of the other boxes (all but
        uid ``without``) whose centre lies left of ``u``."""
        slots = [slot for slot in self.timeline_slots(window) if slot.item.uid != without]
        return sum(1 for slot in slots if slot.u < u)

    def drop(self, uid: int, u: float, v: float, *, window: int = 0) -> DropOutcome:
        """Apply the drop of item ``uid`` at ``(u, v)`` (m, board-local); see the module's rules.
        ``window`` (steps) is the transition window the timeline is drawn with."""
        zone = zone_of(self.layout, u, v)
        on_timeline = next((i for i, item in enumerate(self.timeline) if item.uid == uid), None)
        if on_timeline is not None:
            if zone is not Zone.TIMELINE:
                del self.timeline[on_timeline]
                return DropOutcome.REMOVED
            index = self.insert_index(u, window, without=uid)
            self.timeline.insert(index, self.timeline.pop(on_timeline))
            return DropOutcome.MOVED
        in_palette = next((i for i, item in enumerate(self.palette) if item.uid == uid), None)
        if in_palette is None:
            raise UnknownItem(uid)
        if zone is Zone.TIMELINE:
            index = self.insert_index(u, window)
            self.timeline.insert(index, self._new(self.palette[in_palette].segment))
            return DropOutcome.INSERTED
        if zone is Zone.OUTSIDE:
            del self.palette[in_palette]
            return DropOutcome.REMOVED
        return DropOutcome.RETURNED

    def palette_slots(self) -> list[Slot]:
        """Where each palette box sits: equal slots along the palette row."""
        layout = self.layout
        return [Slot(item, palette_u(layout, i), layout.palette_v_m, layout.palette_box_m)
                for i, item in enumerate(self.palette)]

    def timeline_slots(self, window: int) -> list[Slot]:
        """Where each timeline box sits: from the strip's left end, widths in proportion to the
        segments' steps, a transition of ``window`` steps (plus ``gap_m``) between two boxes."""
        layout = self.layout
        scale = timeline_scale(layout, [item.steps for item in self.timeline], window)
        slots, left = [], -layout.strip_length_m / 2.0
        for item in self.timeline:
            width = item.steps * scale
            slots.append(Slot(item, left + width / 2.0, layout.timeline_v_m, width))
            left += width + layout.gap_m + window * scale
        return slots

    def _new(self, segment: Segment) -> Item:
        if not 0 <= segment.start < segment.end:
            raise ValueError(
                f"a segment needs 0 <= start < end, got start {segment.start} and end {segment.end}"
            )
        item = Item(self._next_uid, segment)
        self._next_uid += 1
        return item


@dataclass(frozen=True)
class BoardPose:
    """Where the board stands in the world: its centre (m) and its turn about +z (rad)."""

    position: tuple[float, float, float]
    yaw_rad: float

    @property
    def wxyz(self) -> tuple[float, float, float, float]:
        """The turn as a unit quaternion (w, x, y, z)."""
        return (math.cos(self.yaw_rad / 2.0), 0.0, 0.0, math.sin(self.yaw_rad / 2.0))

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) board-to-world rotation: its columns are the board's x, y, z in the world."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def to_local(self, world: np.ndarray) -> np.ndarray:
        """World point(s) (..., 3) in the board's frame (..., 3)."""
        return (np.asarray(world, dtype=float) - np.asarray(self.position)) @ self.rotation

    def to_world(self, local: np.ndarray) -> np.ndarray:
        """Board-frame point(s) (..., 3) in the world (..., 3)."""
        return np.asarray(local, dtype=float) @ self.rotation.T + np.asarray(self.position)
