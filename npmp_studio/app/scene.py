"""Scene sync: the humanoid in a viser scene, posed from a ``qpos``.

The geoms are instances of three unit shapes (:mod:`npmp_studio.app.geoms`), one batched node
per shape, so a pose is ``mujoco.mj_kinematics`` and six messages whatever the number of
bodies. ``nodes`` gives each drawn body a handle with the world pose of its last ``set_qpos``, its
colour (readable and settable) and the humanoid's visibility. The model is shared read-only;
every ``HumanoidScene`` owns its ``MjData``, so scenes of different clients can be posed from
different threads.

Usage::

    scene = HumanoidScene(client.scene, body.model, root_body_id=body.root_body_id)
    scene.set_qpos(reference.qpos[frame])            # (nq,)
    scene.root_position                              # (3,) world position of the pelvis
    scene.nodes[body_id].color = (255, 0, 0)         # one body red
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np
import viser

from npmp_studio.app.geoms import ShapeInstances, humanoid_instances, unit_mesh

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


def instance_colours(srgb: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 sRGB colours as viser's batched meshes take them: the browser reads
    per-instance colours as linear (measured: the walker's brown (178, 128, 77) sent as is showed
    as a pale cream), so they are sent linearised to show as given."""
    c = np.asarray(srgb, dtype=float) / 255.0
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return np.round(255.0 * linear).astype(np.uint8)


class BodyNode:
    """One body of a :class:`HumanoidScene`: its world pose at the last ``set_qpos``, its colour
    (all its geoms'), and the humanoid's visibility."""

    def __init__(self, scene: "HumanoidScene", body_id: int) -> None:
        self._scene, self.body_id = scene, body_id

    @property
    def position(self) -> np.ndarray:
        return self._scene.body_pose(self.body_id)[0]

    @property
    def wxyz(self) -> np.ndarray:
        return self._scene.body_pose(self.body_id)[1]

    @property
    def color(self) -> tuple[int, int, int]:
        return self._scene.body_colours()[self.body_id]

    @color.setter
    def color(self, color: tuple[int, int, int]) -> None:
        self._scene.set_body_colours({self.body_id: color})

    @property
    def visible(self) -> bool:
        return self._scene.visible


class HumanoidScene:
    """The humanoid's geoms in one scene (a client's or the server's).

    ``color`` and ``opacity`` override every geom's material (a translucent reference ghost).
    """

    def __init__(
        self,
        scene: viser.SceneApi,
        model: mujoco.MjModel,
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
        self._instances: dict[str, ShapeInstances] = humanoid_instances(model)
        self._colours = {shape: (inst.colors if color is None else np.tile(np.asarray(color, np.uint8), (len(inst.colors), 1))).copy()
                         for shape, inst in self._instances.items()}
        mujoco.mj_kinematics(model, self._data)  # the model's own pose until the first set_qpos
        self._handles: dict[str, viser.BatchedMeshHandle] = {}
        for shape, inst in self._instances.items():
            mesh = unit_mesh(shape)
            positions, wxyzs = inst.poses(model, self._data)
            self._handles[shape] = scene.add_batched_meshes_simple(
                f"{prefix}/{shape}s",
                vertices=np.asarray(mesh.vertices, dtype=np.float32),
                faces=np.asarray(mesh.faces, dtype=np.uint32),
                batched_wxyzs=wxyzs,
                batched_positions=positions,
                batched_scales=inst.scales.astype(np.float32),
                batched_colors=instance_colours(self._colours[shape]),
                opacity=None if opacity is None or opacity >= 1.0 else opacity,
                lod="off",
            )
        self.body_ids: np.ndarray = np.unique(np.concatenate([inst.body_ids for inst in self._instances.values()]))
        """(B,) ids of the bodies drawn, ascending."""
        self.nodes: dict[int, BodyNode] = {int(body_id): BodyNode(self, int(body_id)) for body_id in self.body_ids}
        """{body id: its handle}."""
        self.visible = True

    @property
    def root_position(self) -> np.ndarray:
        """(3,) world position of the root body (pelvis) at the last pose, metres."""
        with self._lock:
            return self._data.xpos[self._root_body_id].copy()

    def body_pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) m and wxyz orientation (4,) of one body at the last ``set_qpos``."""
        with self._lock:
            return self._data.xpos[body_id].copy(), self._data.xquat[body_id].copy()

    def body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World poses at the last ``set_qpos``: positions (B, 3) m, quaternions (B, 4) wxyz."""
        with self._lock:
            return self._data.xpos[self.body_ids].copy(), self._data.xquat[self.body_ids].copy()

    def set_qpos(self, qpos: np.ndarray) -> None:
        """Pose every geom from ``qpos`` (nq,) by forward kinematics."""
        qpos = np.asarray(qpos, dtype=float)
        if qpos.shape != (self._model.nq,):
            raise ValueError(f"qpos must have shape ({self._model.nq},), got {qpos.shape}")
        with self._lock:
            self._data.qpos[:] = qpos
            mujoco.mj_kinematics(self._model, self._data)
            for shape, inst in self._instances.items():
                positions, wxyzs = inst.poses(self._model, self._data)
                handle = self._handles[shape]
                handle.batched_positions = positions
                handle.batched_wxyzs = wxyzs

    def body_colours(self) -> dict[int, tuple[int, int, int]]:
        """{body id: its colour} (a body's geoms share one)."""
        colours: dict[int, tuple[int, int, int]] = {}
        for shape, inst in self._instances.items():
            for body_id, colour in zip(inst.body_ids, self._colours[shape]):
                colours.setdefault(int(body_id), tuple(int(c) for c in colour))
        return colours

    def set_body_colours(self, colours: dict[int, tuple[int, int, int]]) -> None:
        """Colour the geoms of the bodies given (one message per shape whose colours changed)."""
        for shape, inst in self._instances.items():
            current = self._colours[shape]
            updated = current.copy()
            for body_id, colour in colours.items():
                updated[inst.body_ids == body_id] = np.asarray(colour, dtype=np.uint8)
            if not np.array_equal(updated, current):
                self._colours[shape] = updated
                self._handles[shape].batched_colors = instance_colours(updated)

    def set_visible(self, visible: bool) -> None:
        """Show or hide the humanoid."""
        if visible != self.visible:
            for handle in self._handles.values():
                handle.visible = visible
            self.visible = visible

    def remove(self) -> None:
        """Take the nodes out of the scene."""
        for handle in self._handles.values():
            handle.remove()
        self._handles.clear()
        self.nodes.clear()
