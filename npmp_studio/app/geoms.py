"""The humanoid's geoms as instances of three unit shapes, for batched drawing.

One viser node per body cost two attribute messages per body a pose (32 bodies: 11 ms a pose
on a 2-core machine, a third of it in viser's per-attribute ``np.allclose``; docs/RESULTS.md,
"Posing the humanoid"): at 33 frames a second a humanoid and its ghost took ~0.75 of a core from
every job beside playback. As instances of a unit sphere, a unit cylinder and a unit box, a
humanoid is 3 nodes and 6 messages a pose. A capsule is a cylinder and two sphere caps, an
ellipsoid a scaled sphere.

Usage::

    instances = humanoid_instances(body.model)     # {"sphere": ShapeInstances, ...}
    positions, wxyzs = instances["sphere"].poses(data)   # world poses after mj_kinematics
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh

_SPHERE_SUBDIVISIONS = 2
_CYLINDER_SECTIONS = 16
_MUJOCO_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0])
"""``geom_rgba`` when a geom sets none; MuJoCo then draws its material's colour instead."""

SHAPES = ("sphere", "cylinder", "box")


def unit_mesh(shape: str) -> trimesh.Trimesh:
    """The shape an instance scales: radius 1 sphere, radius 1 cylinder along z from -1 to 1,
    box with half extents 1."""
    if shape == "sphere":
        return trimesh.creation.icosphere(subdivisions=_SPHERE_SUBDIVISIONS, radius=1.0)
    if shape == "cylinder":
        return trimesh.creation.cylinder(radius=1.0, height=2.0, sections=_CYLINDER_SECTIONS)
    if shape == "box":
        return trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    raise ValueError(f"unknown shape {shape!r}; one of {SHAPES}")


def geom_rgba(model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """(4,) colour in [0, 1] of one geom: ``geom_rgba``, or its material's when left default.

    The humanoid's geoms keep MuJoCo's default grey and take their colour from a material, which
    is what MuJoCo's own renderer shows; an explicit ``geom_rgba`` wins over the material.
    """
    rgba = np.asarray(model.geom_rgba[geom_id], dtype=float)
    mat_id = int(model.geom_matid[geom_id])
    if mat_id >= 0 and np.allclose(rgba, _MUJOCO_DEFAULT_RGBA):
        return np.asarray(model.mat_rgba[mat_id], dtype=float)
    return rgba



def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of (N, 4) wxyz quaternions, row by row."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


@dataclass(frozen=True)
class ShapeInstances:
    """The instances of one unit shape that draw a model's geoms."""

    geom_ids: np.ndarray
    """(N,) the geom each instance draws (a capsule has three)."""
    offsets_m: np.ndarray
    """(N,) where the instance sits along its geom's local z (a capsule's caps: +-half length)."""
    scales: np.ndarray
    """(N, 3) the unit shape's per-axis scale."""
    colors: np.ndarray
    """(N, 3) uint8, the geom's colour as MuJoCo draws it."""
    body_ids: np.ndarray
    """(N,) the body of each instance's geom."""

    def poses(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """World positions (N, 3) and wxyz orientations (N, 4) at ``data``'s kinematics."""
        axes = data.geom_xmat[self.geom_ids].reshape(-1, 3, 3)[:, :, 2]
        positions = data.geom_xpos[self.geom_ids] + axes * self.offsets_m[:, None]
        wxyzs = quat_multiply(data.xquat[self.body_ids], model.geom_quat[self.geom_ids])
        return positions, wxyzs


def humanoid_instances(model: mujoco.MjModel) -> dict[str, ShapeInstances]:
    """{shape: its instances} for every visible sphere, capsule, ellipsoid, cylinder and box geom
    (planes, meshes and zero-alpha geoms are not drawn: the viewer draws the floor as a grid)."""
    rows: dict[str, list[tuple[int, float, tuple[float, float, float]]]] = {shape: [] for shape in SHAPES}
    for geom_id in range(model.ngeom):
        if geom_rgba(model, geom_id)[3] <= 0.0:
            continue
        kind, size = int(model.geom_type[geom_id]), model.geom_size[geom_id]
        radius, half = float(size[0]), float(size[1])
        if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            rows["sphere"].append((geom_id, 0.0, (radius, radius, radius)))
        elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            rows["sphere"].append((geom_id, 0.0, tuple(float(x) for x in size[:3])))
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            rows["cylinder"].append((geom_id, 0.0, (radius, radius, half)))
            rows["sphere"] += [(geom_id, -half, (radius, radius, radius)), (geom_id, half, (radius, radius, radius))]
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            rows["cylinder"].append((geom_id, 0.0, (radius, radius, half)))
        elif kind == mujoco.mjtGeom.mjGEOM_BOX:
            rows["box"].append((geom_id, 0.0, tuple(float(x) for x in size[:3])))
    instances = {}
    for shape, shape_rows in rows.items():
        if not shape_rows:
            continue
        geom_ids = np.array([r[0] for r in shape_rows], dtype=int)
        colors = np.array([np.round(255.0 * np.clip(geom_rgba(model, g)[:3], 0.0, 1.0)) for g in geom_ids], dtype=np.uint8)
        instances[shape] = ShapeInstances(geom_ids, np.array([r[1] for r in shape_rows]),
                                          np.array([r[2] for r in shape_rows]), colors,
                                          np.asarray(model.geom_bodyid[geom_ids], dtype=int))
    return instances
