"""MuJoCo geoms to trimesh: one function per geom kind, one combined mesh per body.

Every mesh is expressed in its body's frame, so a scene node posed at ``data.xpos[b]`` /
``data.xquat[b]`` draws the body where MuJoCo has it.

Usage::

    body = load_humanoid()
    meshes = body_meshes(body.model)          # {body_id: trimesh.Trimesh}, walker bodies only
    meshes[body.root_body_id].bounds          # (2, 3) in metres, root-body frame
"""

from __future__ import annotations

from typing import Callable

import mujoco
import numpy as np
import trimesh
import trimesh.transformations as tft

_SPHERE_SUBDIVISIONS = 2
_CAPSULE_SECTIONS = (8, 16)
"""(latitude, longitude) sections of a capsule."""
_MUJOCO_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0])
"""``geom_rgba`` when a geom sets none; MuJoCo then draws its material's colour instead."""


def capsule_mesh(size: np.ndarray) -> trimesh.Trimesh:
    """Capsule along local z. ``size`` (3,): ``[radius, half_length, unused]``."""
    return trimesh.creation.capsule(
        height=2.0 * float(size[1]), radius=float(size[0]), count=_CAPSULE_SECTIONS
    )


def sphere_mesh(size: np.ndarray) -> trimesh.Trimesh:
    """Sphere. ``size`` (3,): ``[radius, unused, unused]``."""
    return trimesh.creation.icosphere(subdivisions=_SPHERE_SUBDIVISIONS, radius=float(size[0]))


def ellipsoid_mesh(size: np.ndarray) -> trimesh.Trimesh:
    """Ellipsoid. ``size`` (3,): semi-axes along local x, y, z."""
    mesh = trimesh.creation.icosphere(subdivisions=_SPHERE_SUBDIVISIONS, radius=1.0)
    mesh.apply_scale(np.asarray(size[:3], dtype=float))
    return mesh


def box_mesh(size: np.ndarray) -> trimesh.Trimesh:
    """Box. ``size`` (3,): half extents along local x, y, z."""
    return trimesh.creation.box(extents=2.0 * np.asarray(size[:3], dtype=float))


def cylinder_mesh(size: np.ndarray) -> trimesh.Trimesh:
    """Cylinder along local z. ``size`` (3,): ``[radius, half_length, unused]``."""
    return trimesh.creation.cylinder(radius=float(size[0]), height=2.0 * float(size[1]))


GEOM_MESHERS: dict[int, Callable[[np.ndarray], trimesh.Trimesh]] = {
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): capsule_mesh,
    int(mujoco.mjtGeom.mjGEOM_SPHERE): sphere_mesh,
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): ellipsoid_mesh,
    int(mujoco.mjtGeom.mjGEOM_BOX): box_mesh,
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): cylinder_mesh,
}
"""Geom types drawn as body meshes. Planes are left out: the viewer draws a grid instead."""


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


def geom_mesh(model: mujoco.MjModel, geom_id: int) -> trimesh.Trimesh | None:
    """One geom as a coloured mesh in its body's frame, or None for kinds not drawn."""
    mesher = GEOM_MESHERS.get(int(model.geom_type[geom_id]))
    if mesher is None:
        return None
    mesh = mesher(model.geom_size[geom_id])
    transform = tft.quaternion_matrix(model.geom_quat[geom_id])  # wxyz, as MuJoCo stores it
    transform[:3, 3] = model.geom_pos[geom_id]
    mesh.apply_transform(transform)
    rgba_u8 = np.round(255.0 * np.clip(geom_rgba(model, geom_id), 0.0, 1.0)).astype(np.uint8)
    mesh.visual.vertex_colors = np.tile(rgba_u8, (len(mesh.vertices), 1))
    return mesh


def body_meshes(model: mujoco.MjModel) -> dict[int, trimesh.Trimesh]:
    """{body id: one mesh of all its drawable, visible geoms}, in the body's frame.

    Bodies with nothing to draw (the world with its floor plane, geom-less bodies) are absent.
    Geoms with zero alpha are skipped.
    """
    parts: dict[int, list[trimesh.Trimesh]] = {}
    for geom_id in range(model.ngeom):
        if geom_rgba(model, geom_id)[3] <= 0.0:
            continue
        mesh = geom_mesh(model, geom_id)
        if mesh is not None:
            parts.setdefault(int(model.geom_bodyid[geom_id]), []).append(mesh)
    return {
        body_id: meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
        for body_id, meshes in sorted(parts.items())
    }


def body_name(model: mujoco.MjModel, body_id: int) -> str:
    """MuJoCo's name of a body without the ``walker/`` prefix, safe as a scene-node name."""
    name = model.body(body_id).name or f"body{body_id}"
    return name.split("/")[-1]
