"""The scene's lights: viser's default lights plus a hemisphere light, and no HDRI environment map.

Why no environment map: viser lights a scene with an HDRI ("warehouse") by default, and the
browser prefilters it (three.js PMREM) before the first frame it draws. Under software WebGL
(headless Chromium, remote desktops, machines without a GPU) that prefilter held the first
humanoid back by about 10 s of the app's start-up (bench/bench_app_startup.py: 13.0 s from page
load to the first humanoid with it, 2.8 s without, library-only viewer). A hemisphere light
gives back the soft fill the environment map gave.

Usage::

    configure_lighting(server.scene)      # once, when the server starts
"""

from __future__ import annotations

from dataclasses import dataclass

import viser

LIGHTS_NODE = "/lights"


@dataclass(frozen=True)
class LightingConfig:
    """Hemisphere fill on top of viser's default (directional, shadow-casting) lights."""

    sky_rgb: tuple[int, int, int] = (255, 255, 255)
    ground_rgb: tuple[int, int, int] = (150, 140, 130)
    hemisphere_intensity: float = 3.0
    """Chosen by eye so the humanoid's material reads as it does under the HDRI."""
    shadows: bool = True


def configure_lighting(scene: viser.SceneApi, config: LightingConfig = LightingConfig()) -> viser.HemisphereLightHandle:
    """Turn the environment map off and add the hemisphere fill; returns the light's handle."""
    scene.configure_environment_map(None)
    scene.configure_default_lights(True, cast_shadow=config.shadows)
    return scene.add_light_hemisphere(
        f"{LIGHTS_NODE}/hemisphere",
        sky_color=config.sky_rgb,
        ground_color=config.ground_rgb,
        intensity=config.hemisphere_intensity,
    )
