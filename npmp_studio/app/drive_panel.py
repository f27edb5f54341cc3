"""The "drive" mode: a trained high-level policy steers the simulated humanoid through the
frozen NPMP decoder in real time; the user clicks the floor to move the target, or sets a
target speed with a slider; the chosen latents move the marker in the PCA view.

The physics runs on the panel's own thread (one control step of 0.03 s per tick, paced to real
time when the CPU allows); a fall restarts the episode. Everything the panel draws is its own
(an orange humanoid and a target marker); the tab's playback is paused by ``on_start``.

Usage::

    panel = DrivePanel(client, body=body, policies={"go_to_target": path},
                       on_latent=latent_view.set_marker)
    panel.start("go_to_target")     # as the Start button does
    panel.stop()
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np
import viser

from npmp_studio.app.scene import HumanoidScene
from npmp_studio.humanoid import CONTROL_DT_S, Humanoid
from npmp_studio.reuse.drive import DriveFrame, Driver

DRIVE_NODE = "/drive"
DRIVE_COLOUR = (255, 150, 60)
TARGET_COLOUR = (230, 40, 40)
TASK_LABELS = {"go_to_target": "Go to target (click the floor)", "speed": "Target speed (slider)"}
_log = logging.getLogger(__name__)


def floor_point(ray_origin, ray_direction) -> np.ndarray | None:
    """(2,) where a camera ray meets the floor z = 0, or None if it points away from it."""
    origin, direction = np.asarray(ray_origin, dtype=float), np.asarray(ray_direction, dtype=float)
    if abs(direction[2]) < 1e-9:
        return None
    distance = -origin[2] / direction[2]
    if distance <= 0:
        return None
    return (origin + distance * direction)[:2]


def status_markdown(frame: DriveFrame, falls: int) -> str:
    if frame.target_xy is not None:
        distance = float(np.linalg.norm(frame.target_xy - frame.qpos[:2]))
        line = f"Target {distance:.2f} m away"
    else:
        line = f"Speed {frame.speed_mps:+.2f} m/s, target {frame.target_speed_mps:.2f} m/s"
    return f"{line}; falls so far: {falls}"


class DrivePanel:
    def __init__(
        self,
        target: viser.ClientHandle | viser.ViserServer,
        *,
        body: Humanoid,
        policies: dict[str, Path],
        on_latent: Callable[[np.ndarray | None], None] | None = None,
        on_start: Callable[[], None] | None = None,
        on_error: Callable[[str], None] | None = None,
        node_prefix: str = DRIVE_NODE,
    ) -> None:
        self._target, self._scene = target, target.scene
        self._policies = {task: Path(path) for task, path in policies.items() if Path(path).is_file()}
        self._on_latent, self._on_start = on_latent, on_start
        self._on_error = on_error or (lambda message: _log.warning(message))
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self.driver: Driver | None = None
        self.last_frame: DriveFrame | None = None
        self.humanoid = HumanoidScene(self._scene, body.model, root_body_id=body.root_body_id,
                                      prefix=node_prefix, color=DRIVE_COLOUR)
        self.humanoid.set_visible(False)
        self.marker = self._scene.add_icosphere(f"{node_prefix}_target", radius=0.15, color=TARGET_COLOUR, visible=False)
        gui = target.gui
        with gui.add_folder("Drive (high-level policy)", expand_by_default=False):
            if not self._policies:
                gui.add_markdown("No high-level policies found (train one: `npmp-studio train-reuse`).")
                self.task = self.start_button = self.stop_button = self.speed = self.status = None
                return
            self.task = gui.add_dropdown("Task", tuple(TASK_LABELS[t] for t in self._policies))
            self.start_button = gui.add_button("Start driving", icon=viser.Icon.STEERING_WHEEL)
            self.stop_button = gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP, disabled=True)
            self.speed = gui.add_slider("Target speed (m/s)", min=0.5, max=3.0, step=0.1, initial_value=1.5)
            self.status = gui.add_markdown("")
        self.start_button.on_click(lambda _event: self.start(self._chosen_task()))
        self.stop_button.on_click(lambda _event: self.stop())
        self.speed.on_update(lambda _event: self._speed_changed())

    @property
    def running(self) -> bool:
        return self._running.is_set()

    def _chosen_task(self) -> str:
        label = str(self.task.value)
        return next(task for task, text in TASK_LABELS.items() if text == label)

    def start(self, task: str) -> None:
        """Load ``task``'s policy and drive until :meth:`stop` (returns at once)."""
        if task not in self._policies:
            self._on_error(f"no high-level policy for the {task} task")
            return
        self.stop()
        try:
            driver = Driver.load(self._policies[task])
        except (OSError, ValueError) as error:
            self._on_error(f"{self._policies[task]}: {error}")
            return
        with self._lock:
            self.driver = driver
        if task == "speed":
            driver.set_target_speed(float(self.speed.value))
        else:
            self._scene.on_click()(self._clicked)
        if self._on_start is not None:
            self._on_start()
        self.humanoid.set_visible(True)
        self.start_button.disabled, self.stop_button.disabled = True, False
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name="drive", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if not self._running.is_set():
            return
        self._running.clear()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._thread = None
        if self.driver is not None and self.driver.task_name == "go_to_target":
            self._scene.remove_click_callback(self._clicked)
        self.humanoid.set_visible(False)
        self.marker.visible = False
        if self._on_latent is not None:
            self._on_latent(None)
        self.start_button.disabled, self.stop_button.disabled = False, True

    def set_target_xy(self, target_xy) -> None:
        with self._lock:
            if self.driver is not None and self.driver.task_name == "go_to_target":
                self.driver.set_target_xy(target_xy)

    def _clicked(self, event: viser.SceneClickEvent) -> None:
        point = floor_point(event.ray_origin, event.ray_direction)
        if point is None:
            self._on_error("click the floor to place the target")
            return
        self.set_target_xy(point)

    def _speed_changed(self) -> None:
        with self._lock:
            if self.driver is not None and self.driver.task_name == "speed":
                self.driver.set_target_speed(float(self.speed.value))

    def _loop(self) -> None:
        next_tick = time.perf_counter()
        shown = 0
        while self._running.is_set():
            with self._lock:
                driver = self.driver
            try:
                frame = driver.step()
            except Exception as error:  # noqa: BLE001 - a dead loop must say why, not hang the panel
                self._on_error(f"driving stopped: {error}")
                self._running.clear()
                break
            self.last_frame = frame
            self.humanoid.set_qpos(frame.qpos)
            if frame.target_xy is not None:
                self.marker.position = (float(frame.target_xy[0]), float(frame.target_xy[1]), 0.15)
                self.marker.visible = True
            if self._on_latent is not None and frame.latent is not None:
                self._on_latent(frame.latent)
            shown += 1
            if shown % 10 == 0:
                self.status.content = status_markdown(frame, driver.falls)
            next_tick += CONTROL_DT_S
            delay = next_tick - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                next_tick = time.perf_counter()  # slower than real time: do not try to catch up
