"""The latent map in the scene (paper Fig. 4): PCA of latent trajectories in a 1 m box beside
the humanoid. Every encoded clip faint in its category's colour, the chosen clip bold, an
optimised trajectory in orange, and a marker on the latent of the step being played.

Usage::

    view = LatentMapView(client.scene, client.gui, categories={"cmu_002_01": "run", ...})
    view.set_tracks(chosen=latents, optimised=None)   # (T, L) latents or None
    view.set_marker(latents[frame])                    # (L,) or None
    view.refresh(service.latent_map(), anchor=root)    # each tick: redraws only on change

A click on a clip's trajectory calls ``on_pick(clip, step)`` (the viewer jumps playback there):
line segments take no clicks in viser, so the view listens to clicks anywhere in the scene
(``scene.on_click``, which carries the camera ray) and the point nearest the ray is the one
meant (:mod:`latent_pick`). A see-through clickable box over the map would do too, but viser
outlines a hovered clickable node in yellow: a 1.2 m frame over the map at every hover.
"""

from __future__ import annotations

import time
from typing import Callable, Mapping

import numpy as np
import viser

from npmp_studio.app.latent_pick import PICK_DISTANCE_M, TrackPoint, nearest_track_point
from npmp_studio.app.model_service import LatentMap

LATENT_MAP_NODE = "/latent_map"
BOX_SIZE_M = 1.0
BOX_OFFSET_M = (-0.9, -0.9, 1.1)
"""Box centre relative to the pelvis' ground point: to the humanoid's left in the initial view
(camera at (3, -3, 1.8); the GUI panel covers the right), at chest height."""
_REDRAW_PERIOD_S = 1.0
"""Least time between redraws of the faint tracks while the library is being encoded."""
_FAINT_MIX = 0.75
"""Faint tracks: this much of the category colour, the rest white."""
_BOLD_COLOUR = (20, 20, 20)
_OPTIMISED_COLOUR = (255, 128, 0)
_MARKER_COLOUR = (220, 20, 60)
_BOX_COLOUR = (170, 170, 170)
PALETTE = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
    (0, 0, 128), (128, 128, 0),
)
"""Category colours (matplotlib's tab10 and two more), assigned in sorted category order."""


def category_colours(categories: Mapping[str, str]) -> dict[str, tuple[int, int, int]]:
    """{category: RGB} for the categories of ``categories`` ({clip: category})."""
    names = sorted(set(categories.values()))
    return {name: PALETTE[index % len(PALETTE)] for index, name in enumerate(names)}


def track_segments(track: np.ndarray) -> np.ndarray:
    """(T - 1, 2, 3) line segments joining consecutive points of ``track`` (T, 3)."""
    track = np.asarray(track, dtype=np.float32)
    return np.stack([track[:-1], track[1:]], axis=1)


def box_edges(size_m: float) -> np.ndarray:
    """(12, 2, 3) edges of a cube of side ``size_m`` centred on the origin."""
    half = size_m / 2.0
    corners = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)])
    pairs = [(a, b) for a in range(8) for b in range(a + 1, 8)
             if np.count_nonzero(corners[a] != corners[b]) == 1]
    return np.array([[corners[a], corners[b]] for a, b in pairs], dtype=np.float32)


def legend_html(colours: Mapping[str, tuple[int, int, int]]) -> str:
    """Category swatches as HTML (viser's markdown has no coloured text)."""
    items = "".join(
        f'<span style="white-space:nowrap;margin-right:8px">'
        f'<span style="display:inline-block;width:10px;height:10px;background:rgb{rgb};'
        f'margin-right:3px"></span>{name}</span> '
        for name, rgb in colours.items()
    )
    return f'<div style="font-size:0.8em;line-height:1.6">{items}</div>'


class LatentMapView:
    """One tab's latent map nodes and its GUI folder."""

    def __init__(
        self,
        scene: viser.SceneApi,
        gui: viser.GuiApi,
        *,
        categories: Mapping[str, str],
        prefix: str = LATENT_MAP_NODE,
        on_pick: Callable[[str, int], None] | None = None,
    ) -> None:
        self._scene = scene
        self._on_pick = on_pick
        self.tracks_drawn: dict[str, np.ndarray] = {}
        """{clip: (T, 3) faint track as drawn, m in the map's frame}: what a click can pick."""
        self.last_pick: TrackPoint | None = None
        self._prefix = prefix
        self._categories = dict(categories)
        self.colours = category_colours(categories)
        self.frame = scene.add_frame(prefix, show_axes=False, position=BOX_OFFSET_M)
        scene.add_line_segments(
            f"{prefix}/box", box_edges(BOX_SIZE_M), _BOX_COLOUR, thickness=1.0, thickness_units="screen"
        )
        scene.on_click()(self._clicked)  # a click, not a drag: orbiting the camera is no pick
        self.marker = scene.add_icosphere(
            f"{prefix}/marker", radius=0.025, color=_MARKER_COLOUR, visible=False, cast_shadow=False
        )
        self._all: viser.LineSegmentsHandle | None = None
        self._chosen_node: viser.LineSegmentsHandle | None = None
        self._optimised_node: viser.LineSegmentsHandle | None = None
        self._chosen: np.ndarray | None = None
        self._optimised: np.ndarray | None = None
        self._marker: np.ndarray | None = None
        self._map = LatentMap()
        self._drawn_version = -1
        self._drawn_at = 0.0
        self._tracks_dirty = True
        self._marker_dirty = True
        with gui.add_folder("Latent map (PCA)"):
            self.show = gui.add_checkbox("Show latent map", initial_value=True)
            self.follow = gui.add_checkbox(
                "Map beside humanoid", initial_value=True,
                hint="Keep the map next to the pelvis as the humanoid moves",
            )
            self.status = gui.add_markdown("Encoding the library…")
            gui.add_html(legend_html(self.colours))
        self.show.on_update(lambda _event: setattr(self.frame, "visible", bool(self.show.value)))

    @property
    def drawn_clips(self) -> int:
        """Clips drawn faint now."""
        return len(self._map.tracks) if self._drawn_version >= 0 else 0

    def set_tracks(self, *, chosen: np.ndarray | None, optimised: np.ndarray | None) -> None:
        """Latents (T, L) drawn bold (the clip or splice) and orange (optimised), or None."""
        self._chosen, self._optimised = chosen, optimised
        self._tracks_dirty = True

    def set_marker(self, latent: np.ndarray | None) -> None:
        """Latent (L,) of the step being played, or None to hide the marker."""
        if latent is None and self._marker is None:
            return
        if latent is not None and self._marker is not None and np.array_equal(latent, self._marker):
            return
        self._marker = None if latent is None else np.asarray(latent)
        self._marker_dirty = True

    def refresh(self, latent_map: LatentMap, *, anchor: np.ndarray) -> None:
        """Redraw what changed: the faint tracks (throttled), bold tracks, marker; follow
        ``anchor`` (3,) m, the pelvis."""
        if self.follow.value:
            target = np.array([anchor[0] + BOX_OFFSET_M[0], anchor[1] + BOX_OFFSET_M[1], BOX_OFFSET_M[2]])
            if not np.allclose(self.frame.position, target, atol=0.01):
                self.frame.position = target
        now = time.monotonic()
        changed = latent_map.version != self._drawn_version
        box_moved = changed and (
            not np.array_equal(latent_map.centre, self._map.centre)
            or not np.array_equal(latent_map.scale, self._map.scale)
        )
        finished = latent_map.encoded == latent_map.total
        if changed and (now - self._drawn_at >= _REDRAW_PERIOD_S or finished or self._drawn_version < 0):
            self._map = latent_map
            self._drawn_version, self._drawn_at = latent_map.version, now
            self._draw_all()
            self._status()
            if box_moved:
                self._tracks_dirty = self._marker_dirty = True
        if not self._map.ready:
            return
        if self._tracks_dirty:
            self._chosen_node = self._draw_track(self._chosen_node, "chosen", self._chosen, _BOLD_COLOUR, 4.0)
            self._optimised_node = self._draw_track(
                self._optimised_node, "optimised", self._optimised, _OPTIMISED_COLOUR, 4.0
            )
            self._tracks_dirty = False
        if self._marker_dirty:
            if self._marker is None:
                self.marker.visible = False
            else:
                self.marker.position = self._map.project(self._marker[None])[0] * BOX_SIZE_M
                self.marker.visible = True
            self._marker_dirty = False

    def world_point(self, clip: str, step: int) -> np.ndarray:
        """(3,) world position of ``clip``'s track point ``step`` as drawn now."""
        return np.asarray(self.frame.position, dtype=float) + self.tracks_drawn[clip][step]

    def pick(self, ray_origin: np.ndarray, ray_direction: np.ndarray) -> TrackPoint | None:
        """The track point a click's ray (world, (3,) each) means; tells ``on_pick``."""
        origin = np.asarray(ray_origin, dtype=float) - np.asarray(self.frame.position, dtype=float)
        point = nearest_track_point(origin, ray_direction, self.tracks_drawn, max_distance_m=PICK_DISTANCE_M)
        if point is None:
            return None
        self.last_pick = point
        if self._on_pick is not None:
            self._on_pick(point.clip, point.step)
        return point

    def _clicked(self, event: viser.SceneClickEvent) -> None:
        if self.frame.visible:
            self.pick(np.asarray(event.ray_origin), np.asarray(event.ray_direction))

    def _status(self) -> None:
        latent_map = self._map
        if latent_map.ready:
            ratio = latent_map.explained_variance_ratio
            variance = "" if ratio is None else f"; PCs explain {100 * float(np.sum(ratio)):.0f}% of variance"
            text = f"{len(latent_map.tracks)} of {latent_map.total} clips drawn{variance}"
        else:
            text = (f"Encoding the library: {latent_map.encoded} of {latent_map.total} clips "
                    "(the PCA is fitted on all of them)")
        self.status.content = text

    def _draw_all(self) -> None:
        latent_map = self._map
        if not latent_map.ready or not latent_map.tracks:
            return
        segments, colours, drawn = [], [], {}
        for clip, track in latent_map.tracks.items():
            if len(track) < 2:
                continue
            rgb = np.array(self.colours.get(self._categories.get(clip, ""), (127, 127, 127)), dtype=float)
            faint = (_FAINT_MIX * rgb + (1.0 - _FAINT_MIX) * 255.0).astype(np.uint8)
            drawn[clip] = latent_map.to_box(track) * BOX_SIZE_M
            pieces = track_segments(drawn[clip])
            segments.append(pieces)
            colours.append(np.broadcast_to(faint, pieces.shape).copy())
        if not segments:
            return
        self.tracks_drawn = drawn
        # Re-adding under the same name replaces the node in one message (setting points and
        # colours one after the other would show a frame where their counts differ).
        self._all = self._scene.add_line_segments(
            f"{self._prefix}/clips", np.concatenate(segments), np.concatenate(colours),
            thickness=1.5, thickness_units="screen",
        )

    def _draw_track(
        self,
        node: viser.LineSegmentsHandle | None,
        name: str,
        latents: np.ndarray | None,
        colour: tuple[int, int, int],
        thickness: float,
    ) -> viser.LineSegmentsHandle | None:
        if latents is None or len(latents) < 2:
            if node is not None:
                node.remove()
            return None
        points = track_segments(self._map.project(latents) * BOX_SIZE_M)
        # A new node under the same name replaces the old one (the segment count changes).
        return self._scene.add_line_segments(
            f"{self._prefix}/{name}", points, colour, thickness=thickness, thickness_units="screen"
        )
