"""Render a demo episode to mp4 with MuJoCo's offscreen renderer.

    MUJOCO_GL=egl python -m hmg_warp.render demos/push_button_floating.hdf5 --out push.mp4 [--demo 0]
    MUJOCO_GL=egl python -m hmg_warp.render data/generated --demo 3 --out ep3.mp4   # a LeRobot dataset

The episode is replayed kinematically in its task scene: robot joints and base from the
recorded observations, hands from the recorded finger commands, props from their recorded
poses (static props from the initial layout, or from their first recorded pose when the file
keeps no initial state, as a LeRobot dataset). EGL works on the GPU machines and, through Mesa's
software EGL, on CPU machines.
"""

from __future__ import annotations

import os
import pathlib
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

__all__ = ["render_demo", "demo_qpos", "tracking_camera"]


def demo_qpos(env, demo) -> np.ndarray:
    """(T, nq) scene configurations of a demo in a task env's model (one world)."""
    from hmg_warp.poses import yaw_quat

    m, robot = env.mjm, env.robot
    T = demo.num_samples
    q = np.tile(demo.init_qpos, (T, 1)) if demo.init_qpos.shape[0] == m.nq else np.tile(m.qpos0, (T, 1))
    groups = (("legs",) if robot.embodiment == "legged" else ()) + ("waist", "left_arm", "right_arm")
    adr = np.concatenate([robot.group_qpos[g] for g in groups])
    q[:, adr] = demo.joint_pos
    x, y, yaw, z = demo.base_pose.T
    if robot.embodiment == "legged":
        q[:, 0], q[:, 1], q[:, 2] = x, y, z
        q[:, 3:7] = yaw_quat(yaw)
    else:
        for n, v in (("base_x", x), ("base_y", y), ("base_z", z), ("base_yaw", yaw)):
            q[:, m.joint(n).qposadr[0]] = v
    for side, col in (("left", 0), ("right", 1)):
        for f in ("a", "b"):
            q[:, m.joint(f"{side}_hand_finger_{f}_joint").qposadr[0]] = demo.hands[:, col]
    for name, pose in demo.objects.items():
        jid = m.body(name).jntadr[0]
        if jid >= 0 and int(m.jnt_type[jid]) == 0:  # free joint
            a = m.jnt_qposadr[jid]
            q[:, a:a + 7] = pose
    return q


def tracking_camera(m):
    """A camera that follows the pelvis from behind-left, a little above."""
    import mujoco

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = m.body("pelvis").id
    cam.distance, cam.elevation, cam.azimuth = 3.5, -20.0, 210.0
    return cam


def render_demo(path, out, demo_index: int = 0, width: int = 640, height: int = 360, every: int = 1) -> int:
    """Write ``out`` (mp4) of demo ``demo_index`` of ``path`` (an HDF5 demo file, a shipped
    demo's name, or a LeRobot dataset folder: its episode ``demo_index``); returns the number of
    frames."""
    import imageio.v2 as imageio
    import mujoco

    import hmg_warp.tasks as tasks
    from hmg_warp.datasets import read_episode
    from hmg_warp.demos import load, resolve

    if pathlib.Path(path).is_dir():
        demo = read_episode(path, demo_index)
    else:
        demos = load(resolve(path))
        if not 0 <= demo_index < len(demos):
            raise IndexError(f"demo_index={demo_index}: {path} holds {len(demos)} demos")
        demo = demos[demo_index]
    env = tasks.make(demo.task, 1, "cpu", demo.embodiment)
    m = env.mjm
    d = mujoco.MjData(m)
    if demo.init_mocap_pos is not None and m.nmocap:
        d.mocap_pos[:] = demo.init_mocap_pos
        d.mocap_quat[:] = demo.init_mocap_quat
    elif m.nmocap:  # no initial layout kept: the static props' first recorded poses
        for name, pose in demo.objects.items():
            mid = m.body_mocapid[m.body(name).id]
            if mid >= 0:
                d.mocap_pos[mid], d.mocap_quat[mid] = pose[0, :3], pose[0, 3:]
    qs = demo_qpos(env, demo)
    renderer = mujoco.Renderer(m, height=height, width=width)
    cam = tracking_camera(m)
    frames = 0
    with imageio.get_writer(str(out), fps=max(1, int(round(demo.control_hz / every))), macro_block_size=1) as w:
        for t in range(0, demo.num_samples, every):
            d.qpos[:] = qs[t]
            mujoco.mj_forward(m, d)
            renderer.update_scene(d, cam)
            w.append_data(renderer.render())
            frames += 1
    renderer.close()
    return frames


import tyro  # noqa: E402


@dataclass
class Args:
    path: tyro.conf.Positional[str]  # demo file (HDF5), a shipped demo's name, or a LeRobot dataset folder
    out: str = "demo.mp4"
    demo: int = 0  # the demo (HDF5) or episode (LeRobot) index
    width: int = 640
    height: int = 360
    every: int = 1  # render every n-th step


def main(argv=None):
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    a = tyro.cli(Args, args=argv)
    n = render_demo(a.path, a.out, a.demo, a.width, a.height, a.every)
    print(f"{pathlib.Path(a.out)}: {n} frames")


if __name__ == "__main__":
    main()
