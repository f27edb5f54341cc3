"""The splice board's rules and the latent map's click mapping, without a browser: where a
segment is let go says what happens to it; which trajectory point a click's ray means."""

from __future__ import annotations

import math

import numpy as np
import pytest

from npmp_studio.analysis.splice import Segment
from npmp_studio.app.latent_pick import nearest_track_point, ray_distances
from npmp_studio.app.splice_board import (
    BoardLayout, BoardPose, DropOutcome, SpliceBoard, UnknownItem, Zone, timeline_scale, zone_of,
)

LAYOUT = BoardLayout()
TIMELINE_V, PALETTE_V = LAYOUT.timeline_v_m, LAYOUT.palette_v_m
WALK, JOG, SPIN = Segment("walk", 0, 30), Segment("jog", 5, 20), Segment("spin", 0, 10)


def centres(board: SpliceBoard, window: int = 0) -> list[float]:
    return [slot.u for slot in board.timeline_slots(window)]


def test_palette_segments_dragged_onto_the_strip_join_the_timeline_where_they_are_let_go():
    board = SpliceBoard()
    walk, jog, spin = (board.add_to_palette(s) for s in (WALK, JOG, SPIN))
    assert board.drop(walk.uid, 0.0, TIMELINE_V) is DropOutcome.INSERTED
    assert board.specs == ["walk:0-30"] and len(board.palette) == 3  # the palette keeps it
    # Left of the walk's centre: before it; far right: after it.
    board.drop(jog.uid, centres(board)[0] - 0.05, TIMELINE_V + 0.05)
    board.drop(spin.uid, LAYOUT.strip_length_m / 2.0, TIMELINE_V)
    assert board.specs == ["jog:5-20", "walk:0-30", "spin:0-10"]
    board.drop(walk.uid, -LAYOUT.strip_length_m / 2.0, TIMELINE_V)  # the same segment twice
    assert board.specs == ["walk:0-30", "jog:5-20", "walk:0-30", "spin:0-10"]
    assert len({item.uid for item in board.timeline}) == 4  # every copy its own box


def test_timeline_segments_reorder_by_position_and_leave_when_dropped_off_the_strip():
    board = SpliceBoard()
    for segment in (WALK, JOG, SPIN):
        board.append(segment)
    walk, jog, spin = board.timeline
    # Drag the walk right, past the jog's centre but not the spin's.
    between = (centres(board)[1] + centres(board)[2]) / 2.0
    assert board.drop(walk.uid, between, TIMELINE_V) is DropOutcome.MOVED
    assert board.specs == ["jog:5-20", "walk:0-30", "spin:0-10"]
    # Let go where it was: stays put.
    assert board.drop(walk.uid, centres(board)[1], TIMELINE_V) is DropOutcome.MOVED
    assert board.specs == ["jog:5-20", "walk:0-30", "spin:0-10"]
    assert board.drop(spin.uid, 0.0, -0.5) is DropOutcome.REMOVED  # below the strip
    assert board.drop(jog.uid, 0.0, PALETTE_V) is DropOutcome.REMOVED  # onto the palette
    assert board.specs == ["walk:0-30"]
    with pytest.raises(UnknownItem):
        board.drop(spin.uid, 0.0, TIMELINE_V)


def test_a_palette_segment_goes_back_on_its_row_and_leaves_off_the_board():
    board = SpliceBoard()
    walk, jog = board.add_to_palette(WALK), board.add_to_palette(JOG)
    assert board.drop(walk.uid, 0.3, PALETTE_V) is DropOutcome.RETURNED
    assert [item.uid for item in board.palette] == [walk.uid, jog.uid]
    assert board.drop(walk.uid, 0.0, 1.5) is DropOutcome.REMOVED
    assert [item.uid for item in board.palette] == [jog.uid] and board.specs == []
    for _ in range(LAYOUT.palette_capacity):  # a full palette lets its oldest go
        board.add_to_palette(SPIN)
    assert len(board.palette) == LAYOUT.palette_capacity and jog not in board.palette
    with pytest.raises(ValueError, match="start < end"):
        board.add_to_palette(Segment("walk", 10, 5))


def test_zones_of_the_board():
    half = LAYOUT.strip_length_m / 2.0
    assert zone_of(LAYOUT, 0.0, TIMELINE_V) is Zone.TIMELINE
    assert zone_of(LAYOUT, half + LAYOUT.end_tolerance_m * 0.9, TIMELINE_V) is Zone.TIMELINE
    assert zone_of(LAYOUT, half + LAYOUT.end_tolerance_m * 1.1, TIMELINE_V) is Zone.OUTSIDE
    assert zone_of(LAYOUT, -half + 0.1, PALETTE_V) is Zone.PALETTE
    assert zone_of(LAYOUT, 0.0, (TIMELINE_V + PALETTE_V) / 2.0) is Zone.OUTSIDE  # between rows


def test_timeline_boxes_are_as_wide_as_their_steps_and_fit_the_strip():
    board = SpliceBoard()
    board.append(WALK)
    board.append(JOG)
    slots = board.timeline_slots(window=0)
    assert slots[0].width_m == pytest.approx(30 * LAYOUT.metres_per_step)
    assert slots[1].width_m == pytest.approx(15 * LAYOUT.metres_per_step)
    assert slots[0].u - slots[0].width_m / 2.0 == pytest.approx(-LAYOUT.strip_length_m / 2.0)
    # A transition window widens the gap between them by its steps.
    gap0 = slots[1].u - slots[1].width_m / 2 - (slots[0].u + slots[0].width_m / 2)
    wide = board.timeline_slots(window=10)
    gap10 = wide[1].u - wide[1].width_m / 2 - (wide[0].u + wide[0].width_m / 2)
    assert gap0 == pytest.approx(LAYOUT.gap_m) and gap10 == pytest.approx(LAYOUT.gap_m + 10 * LAYOUT.metres_per_step)
    for _ in range(10):  # 315 steps do not fit at 2 cm a step: they shrink to the strip
        board.append(WALK)
    slots = board.timeline_slots(window=5)
    right = slots[-1].u + slots[-1].width_m / 2.0
    assert right == pytest.approx(LAYOUT.strip_length_m / 2.0)
    assert timeline_scale(LAYOUT, [30] * 12, 5) < LAYOUT.metres_per_step


def test_board_pose_turns_and_shifts_points_both_ways():
    pose = BoardPose(position=(1.0, -1.0, 0.3), yaw_rad=math.pi / 4.0)
    local = np.array([[1.0, 0.0, 0.0], [0.2, -0.1, 0.4]])
    world = pose.to_world(local)
    np.testing.assert_allclose(world[0], [1.0 + math.sqrt(0.5), -1.0 + math.sqrt(0.5), 0.3])
    np.testing.assert_allclose(pose.to_local(world), local, atol=1e-12)
    w, x, y, z = pose.wxyz
    assert (w, x, y) == pytest.approx((math.cos(math.pi / 8), 0.0, 0.0)) and z == pytest.approx(math.sin(math.pi / 8))


def test_a_click_ray_picks_the_nearest_trajectory_point():
    steps = np.linspace(0.0, 1.0, 11)
    tracks = {
        "walk": np.stack([steps - 0.5, np.zeros(11), np.zeros(11)], axis=1),      # along x
        "jog": np.stack([np.zeros(11), np.zeros(11), steps - 0.5], axis=1),  # along z
    }
    # A camera 3 m back along -y looking at the walk's point 8 (x = 0.3).
    origin = np.array([0.3, -3.0, 0.01])
    point = nearest_track_point(origin, [0.0, 2.0, 0.0], tracks)  # direction need not be unit
    assert point is not None and (point.clip, point.step) == ("walk", 8)
    assert point.distance_m == pytest.approx(0.01)
    # Looking at the jog's point 2 (z = -0.3), from the side.
    point = nearest_track_point([-3.0, 0.0, -0.29], [1.0, 0.0, 0.0], tracks)
    assert (point.clip, point.step) == ("jog", 2)
    # A ray that passes nowhere near any point picks nothing.
    assert nearest_track_point([0.0, -3.0, 2.0], [0.0, 1.0, 0.0], tracks) is None
    # Points behind the camera are as far as the camera itself.
    np.testing.assert_allclose(ray_distances([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [[-1.0, 0.0, 0.0]]), [1.0])
    with pytest.raises(ValueError):
        ray_distances([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [[1.0, 0.0, 0.0]])
