"""The stance/flight timeline of the picked clip: lanes from the references stage's labels, and
the app showing them for a clip of the references library (none for a library without)."""

from __future__ import annotations

import numpy as np
import pytest

from npmp_studio.app.contact_plot import LANE_HEIGHT, NO_LABELS, contact_lanes, contact_summary, physics_summary
from npmp_studio.app.viewer import StudioApp
from npmp_studio.facade import DEFAULT_REFERENCES, Studio

from test_app import free_port, library_path  # noqa: F401  (fixture)


def test_lanes_raise_each_part_while_in_stance_and_count_flights():
    labels = np.zeros((10, 6), bool)
    labels[:4, 0] = labels[:4, 1] = True  # left foot down, then a flight of frames 4-5
    labels[6:, 2] = labels[6:, 3] = True  # then the right foot
    time, *lanes = contact_lanes(labels, 0.03)
    np.testing.assert_allclose(time, np.arange(10) * 0.03)
    np.testing.assert_allclose(lanes[0], np.where(labels[:, 0], LANE_HEIGHT, 0.0))
    np.testing.assert_allclose(lanes[3], 3 + np.where(labels[:, 3], LANE_HEIGHT, 0.0))
    assert "Flight phases: 1 (0.06 s)" in contact_summary(labels, 0.03)
    with pytest.raises(ValueError, match=r"shape \(T, 6\)"):
        contact_lanes(np.zeros((10, 4), bool), 0.03)
    assert physics_summary("x", None) == ""
    torque_only = physics_summary("x", {"after": {"residual_force_mean_n": 12.0, "max_torque_ratio": 1.3}})
    assert "misses the torque target;" in torque_only and "12 N mean" in torque_only


@pytest.mark.skipif(not DEFAULT_REFERENCES.is_file(), reason="no references library")
def test_the_app_shows_the_picked_clips_labels(library_path):
    studio = Studio(DEFAULT_REFERENCES)
    app = StudioApp(studio, port=free_port()).start()
    try:
        session = app.new_session(app.server)
        session.pick("amc_walk_1", play=False)
        labels = studio.library.extras("amc_walk_1")["contacts"].astype(bool)
        lanes = session.contact_timeline.plot.data
        np.testing.assert_allclose(lanes[1], np.where(labels[:, 0], LANE_HEIGHT, 0.0))
        assert session.contact_timeline.plot.visible and "Stance share" in session.contact_timeline.summary.content
        # The stage's verdict on the clip, from its stored report (amc_walk_1 meets both targets).
        report = studio.library.info("amc_walk_1").report.notes["references"]
        assert physics_summary("amc_walk_1", report) in session.contact_timeline.summary.content
        assert "meets both physics targets" in session.contact_timeline.summary.content
        session.pick("deepmimic_backflip", play=False)  # misses both: the summary says how to ask why
        assert "misses the force and torque targets" in session.contact_timeline.summary.content
        assert "references.diagnosis --clip deepmimic_backflip" in session.contact_timeline.summary.content
    finally:
        app.stop()
    plain = StudioApp(Studio(library_path), port=free_port()).start()  # no references stage: no labels
    try:
        session = plain.new_session(plain.server)
        session.pick("walk_forward", play=False)
        assert not session.contact_timeline.plot.visible and session.contact_timeline.summary.content == NO_LABELS
    finally:
        plain.stop()
