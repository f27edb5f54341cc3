"""Cost of posing one humanoid in the app's viser scene: one node per body (the design before,
two attribute messages per body) against :class:`npmp_studio.app.scene.HumanoidScene` (the geoms
as instances of three unit shapes, six messages), side by side on the same random poses.

    python bench/bench_pose.py [--poses 300] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import trimesh
import viser

from npmp_studio.app.scene import HumanoidScene
from npmp_studio.humanoid import load_humanoid


def per_body_nodes(server: viser.ViserServer, model: mujoco.MjModel):
    """A node per body with geoms, posed by its position and wxyz attributes."""
    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    bodies = sorted({int(model.geom_bodyid[g]) for g in range(model.ngeom) if model.geom_bodyid[g] > 0})
    nodes = {b: server.scene.add_mesh_simple(f"/per_body/{b}", vertices=box.vertices.astype(np.float32),
                                             faces=box.faces.astype(np.uint32)) for b in bodies}
    data = mujoco.MjData(model)

    def pose(qpos: np.ndarray) -> None:
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        for body_id, node in nodes.items():
            node.position = data.xpos[body_id].copy()
            node.wxyz = data.xquat[body_id].copy()

    return pose, len(nodes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    body = load_humanoid()
    model = body.model
    rng = np.random.default_rng(0)
    poses = []
    for _ in range(args.poses):
        qpos = body.standing_qpos().copy()
        qpos[body.joint_qpos_adr] += 0.3 * rng.standard_normal(len(body.joint_qpos_adr))
        qpos[:2] += rng.uniform(-1, 1, 2)
        poses.append(qpos)
    server = viser.ViserServer(port=0, verbose=False)
    try:
        old, bodies = per_body_nodes(server, model)
        scene = HumanoidScene(server.scene, model, root_body_id=body.root_body_id, prefix="/batched")
        timings = {"per-body nodes": [], "HumanoidScene (batched)": []}
        for _ in range(args.repeats):  # interleaved, so both see the same machine load
            for name, pose in (("per-body nodes", old), ("HumanoidScene (batched)", scene.set_qpos)):
                start = time.perf_counter()
                for qpos in poses:
                    pose(qpos)
                timings[name].append((time.perf_counter() - start) / len(poses) * 1e3)
    finally:
        server.stop()
    best = {name: min(values) for name, values in timings.items()}
    print(f"{bodies} bodies, {args.poses} poses, best of {args.repeats}")
    for name, ms in best.items():
        print(f"  {name}: {ms:.2f} ms a pose")
    print(f"  ratio: {best['per-body nodes'] / best['HumanoidScene (batched)']:.1f}x")


if __name__ == "__main__":
    main()
