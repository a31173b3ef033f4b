"""Controllers that turn per-world commands into actuator controls, batched in Warp."""

from __future__ import annotations

import numpy as np
import warp as wp

from hmg_warp.kernels import control as _k
from hmg_warp.robot import BASE_JOINTS, G1
from hmg_warp.sim import Sim

__all__ = ["FloatingBaseController", "UpperBodyController", "LocomotionPolicy"]


def __getattr__(name):  # LocomotionPolicy (torch) loads on first use
    if name == "LocomotionPolicy":
        from hmg_warp.locomotion import LocomotionPolicy

        return LocomotionPolicy
    raise AttributeError(f"module 'hmg_warp.control' has no attribute {name!r}")


class FloatingBaseController:
    """Drives the floating G1's base by a [vx, vy, yaw_rate, z] command per world.

    vx, vy are in the base's heading frame [m/s], yaw_rate [rad/s], z the pelvis height [m]
    (approached at ``z_rate_m_s``). The command is integrated into base targets every physics
    step (a pre-step hook of the Sim, so it is part of the captured CUDA graph) and servoed by
    the base's position and velocity actuators.
    """

    def __init__(self, robot: G1, sim: Sim, z_rate_m_s: float = 0.5):
        if robot.embodiment != "floating":
            raise ValueError(f"robot: FloatingBaseController needs the floating G1, got {robot.embodiment!r}")
        m = sim.mjm
        self.sim = sim
        self.z_rate_m_s = float(z_rate_m_s)
        names = [m.actuator(a).name for a in range(m.nu)]
        dev = sim.device
        self._act_pos = wp.array([names.index(f"{j}_pos") for j in BASE_JOINTS], dtype=int, device=dev)
        self._act_vel = wp.array([names.index(f"{j}_vel") for j in BASE_JOINTS], dtype=int, device=dev)
        self._qadr = np.array([m.joint(j).qposadr[0] for j in BASE_JOINTS])
        self.command = wp.zeros((sim.nworld, 4), dtype=float, device=dev)
        self.target = wp.zeros((sim.nworld, 4), dtype=float, device=dev)
        sim.add_pre_step(self._launch)

    def reset_from_state(self, rows=None):
        """Targets := the current base pose, command := hold still at the current height (of
        the worlds ``rows``, default all)."""
        q = self.sim.qpos.numpy()[:, self._qadr].astype(np.float32)  # x, y, z, yaw
        cmd = np.zeros((self.sim.nworld, 4), dtype=np.float32)
        cmd[:, 3] = q[:, 2]
        if rows is not None:
            keep = np.ones(self.sim.nworld, bool)
            keep[np.asarray(rows, np.int64)] = False
            q[keep] = self.target.numpy()[keep]
            cmd[keep] = self.command.numpy()[keep]
        self.target.assign(q)
        self.command.assign(cmd)

    def set_command(self, cmd):
        """(nworld, 4) or (4,) [vx, vy, yaw_rate, z]; numpy, or a Warp array copied in place."""
        if isinstance(cmd, wp.array):
            if cmd.shape != self.command.shape:
                raise ValueError(f"cmd: expected shape {self.command.shape}, got {cmd.shape}")
            wp.copy(self.command, cmd)
            return
        c = np.asarray(cmd, dtype=np.float32)
        c = np.broadcast_to(c, (self.sim.nworld, 4)) if c.shape == (4,) else c
        if c.shape != (self.sim.nworld, 4):
            raise ValueError(f"cmd: expected shape ({self.sim.nworld}, 4) or (4,) as "
                             f"[vx, vy, yaw_rate, z], got {c.shape}")
        self.command.assign(np.ascontiguousarray(c))

    def base_pose(self) -> np.ndarray:
        """Current (nworld, 4) base x, y, z, yaw (host copy)."""
        return self.sim.qpos.numpy()[:, self._qadr]

    def _launch(self):
        wp.launch(_k.floating_base_track, dim=self.sim.nworld, device=self.sim.device,
                  inputs=[self.command, self.sim.dt_s, self.z_rate_m_s, self._act_pos, self._act_vel],
                  outputs=[self.target, self.sim.ctrl])


class UpperBodyController:
    """Joint targets for the waist and arms with gravity compensation, batched (torch).

    The G1's position actuators are soft (kp = armature (2 pi 20 Hz)^2 on the waist and arms), so
    an outstretched arm sags by about a tenth of a radian under its own weight. ``ctrl(q_des)`` offsets
    each target by the gravity (and Coriolis) torque the joint has to hold, read from
    mujoco-warp's ``qfrc_bias`` of the last step: q_target = q_des + qfrc_bias / kp, the
    position-target form of a gravity feed-forward. Returns (N, 17) targets for the waist + arm
    actuators (robot.group_actuator order).
    """

    GROUPS = ("waist", "left_arm", "right_arm")

    def __init__(self, robot: G1, sim: Sim):
        import torch

        self.sim = sim
        dev = torch.device(wp.device_to_torch(sim.device))
        m = sim.mjm
        self.actuators = np.concatenate([robot.group_actuator[g] for g in self.GROUPS])
        self.dofs = torch.as_tensor(np.concatenate([robot.group_dof[g] for g in self.GROUPS]), device=dev)
        self.kp = torch.as_tensor(m.actuator_gainprm[self.actuators, 0], dtype=torch.float32, device=dev)
        lo, hi = robot.joint_limits()
        q = np.concatenate([robot.group_qpos[g] for g in self.GROUPS])
        self.lo = torch.as_tensor(lo[q], dtype=torch.float32, device=dev)
        self.hi = torch.as_tensor(hi[q], dtype=torch.float32, device=dev)
        self._bias = wp.to_torch(sim.d.qfrc_bias)

    def ctrl(self, q_des):
        import torch

        offset = self._bias[:, self.dofs] / self.kp
        return torch.clamp(q_des + offset, self.lo - 0.3, self.hi + 0.3)
