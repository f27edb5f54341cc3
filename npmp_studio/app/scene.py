"""Scene sync: the humanoid's body nodes in a viser scene, posed from a ``qpos``.

One node per drawable body, each holding that body's combined geom mesh in its own frame; a
pose update runs ``mujoco.mj_kinematics`` and copies ``data.xpos`` / ``data.xquat`` onto the
nodes. The model and the meshes are shared read-only; every ``HumanoidScene`` owns its
``MjData``, so scenes of different clients can be posed from different threads.

Usage::

    meshes = body_meshes(body.model)
    scene = HumanoidScene(client.scene, body.model, meshes, root_body_id=body.root_body_id)
    scene.set_qpos(reference.qpos[frame])            # (nq,)
    scene.root_position                              # (3,) world position of the pelvis
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np
import trimesh
import viser

from npmp_studio.app.geoms import body_name

HUMANOID_NODE = "/humanoid"
GROUND_NODE = "/ground"
_GROUND_SIZE_M = 20.0


def add_ground(scene: viser.SceneApi) -> viser.GridHandle:
    """A grid on the floor plane z = 0 (MuJoCo's floor), 0.5 m cells and 1 m sections."""
    return scene.add_grid(
        GROUND_NODE,
        width=_GROUND_SIZE_M,
        height=_GROUND_SIZE_M,
        plane="xy",
        cell_size=0.5,
        section_size=1.0,
        plane_color=(235, 235, 235),
        plane_opacity=0.6,
    )


def _add_body_mesh(
    scene: viser.SceneApi,
    name: str,
    mesh: trimesh.Trimesh,
    *,
    color: tuple[int, int, int] | None = None,
    opacity: float | None = None,
) -> viser.MeshHandle:
    """One body's mesh as a viser mesh node, in the colour of its geoms unless ``color`` is set.

    viser's GLB path (``add_mesh_trimesh``) drops trimesh's vertex colours, so the node takes
    the mesh's mean vertex colour (the humanoid's geoms within one body share a colour).
    """
    rgba_u8 = np.asarray(mesh.visual.vertex_colors, dtype=float).mean(axis=0)  # (4,)
    if opacity is None:
        opacity = float(rgba_u8[3]) / 255.0
    if color is None:
        color = tuple(int(round(c)) for c in rgba_u8[:3])
    return scene.add_mesh_simple(
        name,
        vertices=np.asarray(mesh.vertices, dtype=np.float32),  # (V, 3) m, body frame
        faces=np.asarray(mesh.faces, dtype=np.uint32),  # (F, 3)
        color=color,
        opacity=None if opacity >= 1.0 else opacity,
    )


class HumanoidScene:
    """The humanoid's body nodes in one scene (a client's or the server's).

    ``color`` and ``opacity`` override every body's material (a translucent reference ghost).
    """

    def __init__(
        self,
        scene: viser.SceneApi,
        model: mujoco.MjModel,
        meshes: dict[int, trimesh.Trimesh],
        *,
        root_body_id: int,
        prefix: str = HUMANOID_NODE,
        color: tuple[int, int, int] | None = None,
        opacity: float | None = None,
    ) -> None:
        self._model = model
        self._data = mujoco.MjData(model)
        self._lock = threading.Lock()
        self._root_body_id = int(root_body_id)
        self.body_ids: np.ndarray = np.array(sorted(meshes), dtype=int)
        """(B,) ids of the bodies that have a node, ascending."""
        self.nodes: dict[int, viser.SceneNodeHandle] = {
            body_id: _add_body_mesh(
                scene, f"{prefix}/{body_name(model, body_id)}", meshes[body_id],
                color=color, opacity=opacity,
            )
            for body_id in self.body_ids
        }
        """{body id: scene node}, posed in world coordinates."""

    @property
    def root_position(self) -> np.ndarray:
        """(3,) world position of the root body (pelvis) at the last pose, metres."""
        with self._lock:
            return self._data.xpos[self._root_body_id].copy()

    def body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World poses at the last ``set_qpos``: positions (B, 3) m, quaternions (B, 4) wxyz."""
        with self._lock:
            return (
                self._data.xpos[self.body_ids].copy(),
                self._data.xquat[self.body_ids].copy(),
            )

    def set_qpos(self, qpos: np.ndarray) -> None:
        """Pose every body node from ``qpos`` (nq,) by forward kinematics."""
        qpos = np.asarray(qpos, dtype=float)
        if qpos.shape != (self._model.nq,):
            raise ValueError(f"qpos must have shape ({self._model.nq},), got {qpos.shape}")
        with self._lock:
            self._data.qpos[:] = qpos
            mujoco.mj_kinematics(self._model, self._data)
            for body_id, node in self.nodes.items():
                node.position = self._data.xpos[body_id].copy()
                node.wxyz = self._data.xquat[body_id].copy()

    def set_visible(self, visible: bool) -> None:
        """Show or hide every body node."""
        for node in self.nodes.values():
            if node.visible != visible:
                node.visible = visible

    def remove(self) -> None:
        """Take the nodes out of the scene."""
        for node in self.nodes.values():
            node.remove()
        self.nodes.clear()
