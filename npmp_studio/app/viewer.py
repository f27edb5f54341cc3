"""Wiring: a viser server whose every tab browses the clip library and plays it on its own.

``StudioApp`` owns the server, the shared (read-only or locked) caches and one clock thread;
each connected tab gets a ``ViewerSession`` (``session.py``) with its own scene nodes, panels
and playback.

Without a model the tabs play the kinematic reference. With one (a :class:`LatentSession`)
they play the humanoid simulated by the NPMP beside a translucent ghost of the reference, with
its scores, the latent map, latent optimisation and splicing; the long work runs on the
:class:`ModelService`'s threads, never on the UI's.

Usage::

    app = StudioApp(Studio("assets/references.h5"), model=LatentSession(...), port=8080)
    app.start()            # returns at once; serves http://127.0.0.1:8080
    ...
    app.stop()

or, blocking until Ctrl-C, ``run_app()`` (the default model and its library when the model
file exists, else the library alone).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import viser

from npmp_studio.analysis.optimise import OptimiseConfig
from npmp_studio.app.lighting import configure_lighting
from npmp_studio.app.model_service import ModelService
from npmp_studio.app.scene import HUMANOID_NODE, add_ground
from npmp_studio.app.session import MODEL_TITLE, TITLE, ViewerSession
from npmp_studio.app.startup import DeferredStart
from npmp_studio.clips.trajectory import ClipInfo
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_LIBRARY, DEFAULT_MODEL, DEFAULT_REFERENCES
from npmp_studio.humanoid import load_humanoid

if TYPE_CHECKING:
    from npmp_studio.analysis.session import LatentSession
    from npmp_studio.facade import Studio

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
DEFAULT_RATE_HZ = 30.0
"""Pose pushes per second to every tab."""
DEFAULT_NOMINAL_DIR = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
"""Expert nominals that latent optimisation fits (``assets/experts/<clip>.npz``)."""
_INITIAL_CAMERA_POSITION = (3.0, -3.0, 1.8)
_INITIAL_CAMERA_LOOK_AT = (0.0, 0.0, 1.0)

__all__ = ["MODEL_TITLE", "TITLE", "StudioApp", "ViewerSession", "build_app", "run_app"]
_log = logging.getLogger(__name__)


class StudioApp:
    """The viewer app over a façade; ``start()`` serves it without blocking.

    ``model``, a :class:`LatentSession` over the same clips as ``studio``, makes every tab
    show the simulated humanoid; without it the tabs play the kinematic reference.
    """

    def __init__(
        self,
        studio: "Studio",
        *,
        model: "LatentSession | None" = None,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        rate_hz: float = DEFAULT_RATE_HZ,
        optimise_config: OptimiseConfig = OptimiseConfig(),
    ) -> None:
        if rate_hz <= 0.0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.host = host
        self.requested_port = port
        self.rate_hz = rate_hz
        self.body = load_humanoid()
        self.clips: list[ClipInfo] = list(studio.clips())
        self.categories: list[str] = list(studio.categories())
        # The façade's library caches loaded clips behind a lock: one load shared by all tabs.
        self.references = studio.reference
        library = studio.library
        # The references stage's labels where the library has them (assets/references.h5).
        self.contacts = lambda name: library.extras(name).get("contacts")
        self.library_path = Path(studio.library_path)
        self.model: ModelService | None = None
        """The NPMP shared by all tabs; None in the library-only viewer."""
        if model is not None:
            missing = sorted({clip.name for clip in self.clips} - set(model.clip_names()))
            if missing:
                raise ValueError(
                    f"the model's library {model.library_path} lacks {len(missing)} clips of the "
                    f"browsed library {studio.library_path}, e.g. {missing[0]!r}; open both on one file"
                )
            self.model = ModelService(model, optimise_config=optimise_config)
        self.server: viser.ViserServer | None = None
        self.sessions: dict[int, ViewerSession] = {}
        """{client id: session} of the tabs connected now."""
        self._sessions_lock = threading.Lock()
        self._stop = threading.Event()
        self._clock: threading.Thread | None = None
        self._latent_map: DeferredStart | None = None
        """Starts the library encoding once start-up and new tabs are done (``startup.py``)."""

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
        configure_lighting(server.scene)  # no HDRI: its prefilter delayed the first frame ~10 s
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)
        self.server = server
        if self.model is not None:
            # Encodes the library for the latent map in the background, once things are quiet.
            self._latent_map = DeferredStart(self.model.start)
            self._latent_map.poke()
        self._stop.clear()
        self._clock = threading.Thread(target=self._run_clock, name="studio-clock", daemon=True)
        self._clock.start()
        return self

    def stop(self) -> None:
        """Stop the clock and the server."""
        self._stop.set()
        if self._latent_map is not None:
            self._latent_map.cancel()
        if self._clock is not None:
            self._clock.join(timeout=5.0)
            self._clock = None
        with self._sessions_lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for session in sessions:  # a job finishing after this leaves the tab alone
            session.close()
        if self.model is not None:
            self.model.close()
        if self.server is not None:
            self.server.stop()
            self.server = None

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
            clips=self.clips,
            categories=self.categories,
            references=self.references,
            node_prefix=node_prefix,
            model=self.model,
            contacts=self.contacts,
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
        if self._latent_map is not None:
            self._latent_map.poke()  # the tab draws its first frames first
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


def build_app(
    library: str | Path | None = None,
    *,
    model: str | Path | None = DEFAULT_MODEL,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    optimise_config: OptimiseConfig = OptimiseConfig(),
) -> StudioApp:
    """The app (not started) on a library and, when there is one, a trained model.

    With a ``model`` file (the default one if it exists) the tabs show the NPMP simulating the
    clips of ``library`` (default ``assets/references.h5``, the clips it was trained on);
    ``model=None``, or no default model file, serves ``library`` (default
    ``assets/library.h5``) as kinematic references only. A ``model`` named but missing raises
    FileNotFoundError.
    """
    from npmp_studio.facade import Studio

    if model is not None and not Path(model).is_file():
        if Path(model) != DEFAULT_MODEL:
            raise FileNotFoundError(f"{model}: no such model file")
        model = None  # no trained model yet: the library-only viewer
    if library is None:
        library = DEFAULT_REFERENCES if model is not None else DEFAULT_LIBRARY
    session = None
    if model is not None:
        from npmp_studio.analysis.session import LatentSession

        session = LatentSession(model, library, DEFAULT_EXPERTS_SUMMARY, DEFAULT_NOMINAL_DIR)
    return StudioApp(Studio(library), model=session, host=host, port=port, optimise_config=optimise_config)


def run_app(
    library: str | Path | None = None,
    *,
    model: str | Path | None = DEFAULT_MODEL,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    optimise_config: OptimiseConfig = OptimiseConfig(),
) -> None:
    """Serve :func:`build_app`'s app until Ctrl-C."""
    app = build_app(library, model=model, host=host, port=port, optimise_config=optimise_config).start()
    source = "library" if app.model is None else f"model {app.model.session.model_path} on"
    print(f"NPMP Studio on {app.url} ({source} {app.library_path}); Ctrl-C to stop")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
