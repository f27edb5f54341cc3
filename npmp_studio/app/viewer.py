"""Wiring: a viser server whose every tab browses and plays the clip library on its own.

``StudioApp`` owns the server, the shared (read-only or locked) caches and one clock thread;
each connected tab gets a ``ViewerSession`` with its own scene nodes, panels and playback.

Usage::

    app = StudioApp(Studio("assets/library.h5"), host="127.0.0.1", port=8080)
    app.start()            # returns at once; serves http://127.0.0.1:8080
    ...
    app.stop()

or, blocking until Ctrl-C, ``run_app("assets/library.h5")``.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import trimesh
import viser

from npmp_studio.app.camera import FollowCamera
from npmp_studio.app.clip_browser import ClipBrowser
from npmp_studio.app.geoms import body_meshes
from npmp_studio.app.playback import Playback
from npmp_studio.app.scene import HUMANOID_NODE, HumanoidScene, add_ground
from npmp_studio.app.transport import TransportPanel
from npmp_studio.clips.trajectory import ClipInfo, ReferenceTrajectory
from npmp_studio.humanoid import Humanoid, load_humanoid

if TYPE_CHECKING:
    from npmp_studio.facade import Studio

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
DEFAULT_RATE_HZ = 30.0
"""Pose pushes per second to every tab."""
TITLE = "Reference (kinematic) motion — not simulated"
_INITIAL_CAMERA_POSITION = (3.0, -3.0, 1.8)
_INITIAL_CAMERA_LOOK_AT = (0.0, 0.0, 1.0)

_log = logging.getLogger(__name__)


class ViewerSession:
    """One tab: its humanoid nodes, clip browser, transport and follow camera.

    ``target`` is a ``viser.ClientHandle`` (one tab) or the ``viser.ViserServer`` itself (all
    tabs; handy in tests that need no browser). Sessions sharing a target need their own
    ``node_prefix`` (scene-tree folder of the body nodes).
    """

    def __init__(
        self,
        target: viser.ClientHandle | viser.ViserServer,
        *,
        body: Humanoid,
        meshes: dict[int, trimesh.Trimesh],
        clips: list[ClipInfo],
        categories: list[str],
        references: Callable[[str], ReferenceTrajectory],
        node_prefix: str = HUMANOID_NODE,
    ) -> None:
        self._target = target
        self._body = body
        self._references = references
        self._lock = threading.RLock()
        self.reference: ReferenceTrajectory | None = None
        """The clip being shown; None before any pick (an empty library)."""
        self.playback = Playback()
        self._shown: tuple[str, int] | None = None
        """(clip name, frame index) on the nodes now."""
        self._closed = False

        gui = target.gui
        gui.add_markdown(f"### {TITLE}")
        self.browser = ClipBrowser(gui, clips, categories, on_pick=self.pick)
        self.transport = TransportPanel(gui, self.playback)
        with gui.add_folder("View"):
            self.follow = FollowCamera(gui, getattr(target, "camera", None))
        self.scene = HumanoidScene(
            target.scene, body.model, meshes, root_body_id=body.root_body_id, prefix=node_prefix
        )
        self.scene.set_qpos(body.standing_qpos())
        if clips:
            self.pick(self.browser.clip.value, play=False)

    def pick(self, name: str, *, play: bool = True) -> None:
        """Show clip ``name`` from its first frame, playing unless ``play`` is False."""
        reference = self._references(name)
        with self._lock:
            self.reference = reference
            self.playback.load(num_frames=reference.num_frames, dt_s=reference.dt_s)
            self.playback.playing = play
            self._shown = None
            self.browser.show(reference)
            self.transport.load(duration_s=self.playback.duration_s, dt_s=reference.dt_s)
        self.tick(0.0)

    def tick(self, wall_dt_s: float) -> None:
        """Advance playback by ``wall_dt_s`` s of wall time; repose the nodes if the frame moved."""
        with self._lock:
            reference = self.reference
            if reference is None or self._closed:
                return
            self.playback.advance(wall_dt_s)
            frame = self.playback.frame_index
            if self._shown != (reference.name, frame):
                with self._target.atomic():
                    self.scene.set_qpos(reference.qpos[frame])
                self._shown = (reference.name, frame)
            self.transport.refresh()
            self.follow.update(self.scene.root_position)

    def close(self) -> None:
        """Stop updating (the tab went away); waits for a tick in progress."""
        with self._lock:
            self._closed = True

    @property
    def frame_index(self) -> int:
        """Frame of the current clip on the nodes now."""
        return self.playback.frame_index


class StudioApp:
    """The viewer app over a façade; ``start()`` serves it without blocking."""

    def __init__(
        self,
        studio: "Studio",
        *,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        rate_hz: float = DEFAULT_RATE_HZ,
    ) -> None:
        if rate_hz <= 0.0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.host = host
        self.requested_port = port
        self.rate_hz = rate_hz
        self.body = load_humanoid()
        self.meshes = body_meshes(self.body.model)
        self.clips: list[ClipInfo] = list(studio.clips())
        self.categories: list[str] = list(studio.categories())
        # The façade's library caches loaded clips behind a lock: one load shared by all tabs.
        self.references = studio.reference
        self.server: viser.ViserServer | None = None
        self.sessions: dict[int, ViewerSession] = {}
        """{client id: session} of the tabs connected now."""
        self._sessions_lock = threading.Lock()
        self._stop = threading.Event()
        self._clock: threading.Thread | None = None

    @property
    def port(self) -> int:
        """The port served (viser moves on if the requested one is taken)."""
        if self.server is None:
            raise RuntimeError("the app is not started; call start() first")
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self) -> "StudioApp":
        """Serve the app and start the clock thread; returns at once."""
        if self.server is not None:
            raise RuntimeError("the app is already started")
        server = viser.ViserServer(host=self.host, port=self.requested_port, verbose=False)
        server.gui.set_panel_label("NPMP Studio")
        server.scene.set_up_direction("+z")
        server.initial_camera.position = _INITIAL_CAMERA_POSITION
        server.initial_camera.look_at = _INITIAL_CAMERA_LOOK_AT
        add_ground(server.scene)
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)
        self.server = server
        self._stop.clear()
        self._clock = threading.Thread(target=self._run_clock, name="studio-clock", daemon=True)
        self._clock.start()
        return self

    def stop(self) -> None:
        """Stop the clock and the server."""
        self._stop.set()
        if self._clock is not None:
            self._clock.join(timeout=5.0)
            self._clock = None
        if self.server is not None:
            self.server.stop()
            self.server = None
        with self._sessions_lock:
            self.sessions.clear()

    def new_session(
        self,
        target: viser.ClientHandle | viser.ViserServer,
        *,
        node_prefix: str = HUMANOID_NODE,
    ) -> ViewerSession:
        """Build a tab's session on ``target`` (not registered with the clock)."""
        return ViewerSession(
            target,
            body=self.body,
            meshes=self.meshes,
            clips=self.clips,
            categories=self.categories,
            references=self.references,
            node_prefix=node_prefix,
        )

    def tick(self, wall_dt_s: float) -> None:
        """Advance every tab by ``wall_dt_s`` s of wall time (the clock calls this)."""
        with self._sessions_lock:
            sessions = list(self.sessions.values())
        for session in sessions:
            try:
                session.tick(wall_dt_s)
            except Exception:  # one broken tab must not stop the others
                _log.exception("tick of a viewer tab failed")

    def _connect(self, client: viser.ClientHandle) -> None:
        session = self.new_session(client)
        with self._sessions_lock:
            self.sessions[client.client_id] = session

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._sessions_lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.close()

    def _run_clock(self) -> None:
        period_s = 1.0 / self.rate_hz
        last = time.perf_counter()
        while not self._stop.wait(period_s):
            now = time.perf_counter()
            self.tick(now - last)
            last = now


def run_app(
    library: str | Path, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT
) -> None:
    """Serve the viewer on ``library`` (an HDF5 clip library) until Ctrl-C."""
    from npmp_studio.facade import Studio

    app = StudioApp(Studio(library), host=host, port=port).start()
    print(f"NPMP Studio viewer on {app.url} (library {library}); Ctrl-C to stop")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
