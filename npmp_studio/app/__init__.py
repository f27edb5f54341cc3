"""The browser app (viser): UI code only, over :class:`npmp_studio.facade.Studio` and, with a
trained model, :class:`npmp_studio.analysis.session.LatentSession`.

One module per concern: ``geoms`` (MuJoCo geoms as instances of unit shapes), ``scene`` (the humanoid posed from
qpos), ``playback`` (clip time), ``rollout`` (what plays: a simulated run and its reference
ghost), ``model_service`` (the model shared by all tabs, its caches and worker threads),
``clip_browser``, ``transport``, ``camera``, ``imitation_panel``, ``latent_view`` and
``splice_panel`` (panels), ``viewer`` (wiring: ``ViewerSession``, ``StudioApp``, ``run_app``).
"""

from npmp_studio.app.viewer import StudioApp, ViewerSession, build_app, run_app

__all__ = ["StudioApp", "ViewerSession", "build_app", "run_app"]
