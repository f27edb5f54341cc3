"""The app's drive mode on a server (no browser): a high-level policy steers the humanoid live,
the floor click maps to a target, and the panel stops cleanly."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from npmp_studio.app.drive_panel import DrivePanel, floor_point
from npmp_studio.facade import DEFAULT_MODEL
from npmp_studio.humanoid import load_humanoid
from npmp_studio.reuse.env import ReuseEnvConfig
from npmp_studio.reuse.train import HighLevelPolicy, ReuseTrainConfig, make_env, write_policy

from test_app import free_port


def test_floor_point_intersects_the_floor_plane():
    np.testing.assert_allclose(floor_point([0, 0, 2], [1, 0, -1]), [2, 0])
    assert floor_point([0, 0, 2], [1, 0, 1]) is None  # looking up
    assert floor_point([0, 0, 2], [1, 0, 0]) is None  # parallel to the floor


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no shipped model")
def test_drive_panel_runs_a_policy_live_and_follows_the_target(tmp_path):
    import viser

    config = ReuseTrainConfig(env=ReuseEnvConfig(task="go_to_target"), start_clips=("cmu_007_08",), hidden=(16,))
    env = make_env(config)
    torch.manual_seed(0)
    policy = HighLevelPolicy(env.observation_space.shape[0], 60, (16,))
    path = tmp_path / "hl.pt"
    write_policy(path, policy.state_dict(), (env.observation_space.shape[0], 60), config, {"steps": 0})
    body = load_humanoid()
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    latents, errors = [], []
    try:
        panel = DrivePanel(server, body=body, policies={"go_to_target": path},
                           on_latent=latents.append, on_error=errors.append)
        panel.start("go_to_target")
        panel.set_target_xy([2.0, 0.5])
        deadline = time.time() + 20
        while (panel.last_frame is None or len(latents) < 5) and time.time() < deadline:
            time.sleep(0.05)
        assert panel.running and not errors
        frame = panel.last_frame
        np.testing.assert_allclose(frame.target_xy, [2.0, 0.5])
        np.testing.assert_allclose(panel.marker.position[:2], [2.0, 0.5])
        assert latents[-1] is not None and latents[-1].shape == (60,)
        panel.stop()
        assert not panel.running and latents[-1] is None and not panel.marker.visible
        panel.start("speed")  # no such policy: a message, not an exception
        assert errors and "speed" in errors[-1]
    finally:
        server.stop()
