"""The browser app (viser): UI code only, over :class:`npmp_studio.facade.Studio`.

One module per concern: ``geoms`` (MuJoCo geoms to trimesh), ``scene`` (body nodes posed from
qpos), ``playback`` (clip time), ``clip_browser``,
``transport`` and ``camera`` (panels), ``viewer`` (wiring: ``StudioApp``, ``run_app``).
"""

from npmp_studio.app.viewer import StudioApp, ViewerSession, run_app

__all__ = ["StudioApp", "ViewerSession", "run_app"]
