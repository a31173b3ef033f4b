"""The G1 leg policy's interface: observation layout, action mapping and a batched loader.

One definition of what the policy sees and does, shared by the training environment
(:mod:`hmg_warp.tasks.locomotion`) and by :class:`LocomotionPolicy`, which runs an exported
policy on any device. All functions take batched torch tensors, (N, ...), and never loop
over environments.

Policy observation (one frame, ``FRAME_DIM`` = 80 values; the policy sees the last
``history`` frames, oldest first):

=================  ====  ==========================================================
base ang. vel.      3    pelvis frame [rad/s]
projected gravity   3    unit gravity in the pelvis frame
joint positions    29    legs, waist, left arm, right arm minus the standing pose [rad]
joint velocities   29    same order [rad/s]
last action        12    the policy's previous output
command             4    vx, vy [m/s] (heading frame), yaw rate [rad/s], z - 0.76 [m]
=================  ====  ==========================================================

Action: 12 leg joint position targets, ``target = stand + action_scale * action``.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import torch

from hmg_warp.poses import quat_rotate_inv
from hmg_warp.robot import G1, STAND_HEIGHT_M

__all__ = ["ObsLayout", "LocomotionPolicy", "SHIPPED_POLICY", "COMMAND_NAMES", "FRAME_DIM", "has_fallen"]

COMMAND_NAMES = ("vx", "vy", "yaw_rate", "z")
FRAME_DIM = 3 + 3 + 29 + 29 + 12 + 4
SHIPPED_POLICY = pathlib.Path(__file__).parent / "policies" / "g1_locomotion.pt"
FALL_HEIGHT_M = 0.3  # a pelvis lower than this has fallen (the deepest squat command is 0.45 m)
FALL_TILT_COS = 0.5  # ... or one whose z axis is tipped past 60 degrees from vertical


def has_fallen(qpos: torch.Tensor, height_m: float = FALL_HEIGHT_M, tilt_cos: float = FALL_TILT_COS) -> torch.Tensor:
    """(N,) bool: the legged G1 of each world has fallen (pelvis height and tilt from ``qpos``)."""
    # The cosine between the pelvis' z axis and the vertical, 2 (qw^2 + qz^2) - 1 (a constant
    # vector made on the host here would be a host-to-device copy, which waits for the device).
    tilt = 2.0 * qpos[:, 3:7:3].square().sum(1) - 1.0
    return (qpos[:, 2] < height_m) | (tilt < tilt_cos)


class ObsLayout:
    """Index tables of the legged G1 for the policy's observation and action."""

    def __init__(self, robot: G1, device: torch.device | str, action_scale: float = 0.25):
        if robot.embodiment != "legged":
            raise ValueError(f"robot: the leg policy needs the legged G1, got {robot.embodiment!r}")
        m = robot.model
        groups = ("legs", "waist", "left_arm", "right_arm")
        self.device = torch.device(device)
        self.joint_qpos = torch.as_tensor(np.concatenate([robot.group_qpos[g] for g in groups]),
                                          dtype=torch.long, device=device)
        self.joint_dof = torch.as_tensor(np.concatenate([robot.group_dof[g] for g in groups]),
                                         dtype=torch.long, device=device)
        self.leg_actuator = torch.as_tensor(robot.group_actuator["legs"], dtype=torch.long, device=device)
        stand = robot.stand_qpos()
        self.default = torch.as_tensor(stand[self.joint_qpos.cpu().numpy()], dtype=torch.float32, device=device)
        self.leg_default = self.default[:12]
        # Per-joint action scale after mjlab: 0.25 * effort limit / stiffness [rad per unit].
        act = robot.group_actuator["legs"]
        effort = m.actuator_forcerange[act, 1]
        kp = m.actuator_gainprm[act, 0]
        self.action_scale = torch.as_tensor(action_scale * effort / kp, dtype=torch.float32, device=device)
        self.gravity = torch.tensor([0.0, 0.0, -1.0], device=device)

    def frame(self, qpos: torch.Tensor, qvel: torch.Tensor, last_action: torch.Tensor,
              command: torch.Tensor) -> torch.Tensor:
        """One observation frame (N, FRAME_DIM) from mujoco state views (N, nq) / (N, nv)."""
        quat = qpos[:, 3:7]
        grav = quat_rotate_inv(quat, self.gravity.expand(quat.shape[0], 3))
        cmd = torch.cat([command[:, :3], command[:, 3:4] - STAND_HEIGHT_M], dim=1)
        return torch.cat([qvel[:, 3:6], grav, qpos[:, self.joint_qpos] - self.default,
                          qvel[:, self.joint_dof], last_action, cmd], dim=1)

    def leg_targets(self, action: torch.Tensor) -> torch.Tensor:
        return self.leg_default + self.action_scale * action

    def spec(self, history: int) -> dict:
        return {"frame_dim": FRAME_DIM, "history": history, "obs_dim": FRAME_DIM * history,
                "command": list(COMMAND_NAMES), "stand_height_m": STAND_HEIGHT_M,
                "action_dim": 12, "action_scale": self.action_scale.tolist(),
                "leg_default": self.leg_default.tolist(), "joint_default": self.default.tolist(),
                "layout": "history frames oldest first; frame = ang_vel(3) gravity(3) "
                          "joint_pos-default(29) joint_vel(29) last_action(12) command(4, z-0.76)"}


class LocomotionPolicy:
    """Runs an exported leg policy (TorchScript + JSON spec) batched on any device.

    ``act(qpos, qvel, command)`` takes torch views of the legged G1's state (N, nq), (N, nv)
    and commands (N, 4) = [vx, vy, yaw_rate, z] and returns the 12 leg joint position
    targets (N, 12) for the legs' position actuators. It keeps the observation history and
    the last action; call ``reset(mask)`` for worlds that were reset.
    """

    def __init__(self, robot: G1, num_envs: int, device: str | torch.device = "cpu",
                 path: str | pathlib.Path | None = None):
        path = pathlib.Path(path) if path is not None else SHIPPED_POLICY
        spec_path = path.with_suffix(".json")
        if not path.is_file() or not spec_path.is_file():
            raise FileNotFoundError(f"policy: {path} and {spec_path} are needed; train one with "
                                    "`python train/locomotion.py` (it exports both)")
        self.spec = json.loads(spec_path.read_text())
        self.device = torch.device(device)
        self.layout = ObsLayout(robot, self.device)
        if self.spec["frame_dim"] != FRAME_DIM:
            raise ValueError(f"policy spec {spec_path}: frame_dim {self.spec['frame_dim']} != {FRAME_DIM}; "
                             "the policy was trained with another observation layout")
        if not np.allclose(self.spec["action_scale"], self.layout.action_scale.cpu().numpy(), rtol=1e-4):
            raise ValueError(f"policy spec {spec_path}: action_scale differs from this robot's gains")
        self.history = int(self.spec["history"])
        self.net = torch.jit.load(str(path), map_location=self.device).eval()
        self.num_envs = num_envs
        self.obs = torch.zeros(num_envs, self.history, FRAME_DIM, device=self.device)
        self.last_action = torch.zeros(num_envs, 12, device=self.device)
        self._fresh = torch.ones(num_envs, dtype=torch.bool, device=self.device)

    def reset(self, mask: torch.Tensor | None = None):
        """Forget history and last action of the worlds in ``mask`` (all when None)."""
        mask = torch.ones_like(self._fresh) if mask is None else mask.to(self.device, torch.bool)
        self.last_action[mask] = 0.0
        self._fresh |= mask

    @torch.no_grad()
    def act(self, qpos: torch.Tensor, qvel: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        if command.shape != (self.num_envs, 4):
            raise ValueError(f"command: expected shape ({self.num_envs}, 4) [vx, vy, yaw_rate, z], "
                             f"got {tuple(command.shape)}")
        frame = self.layout.frame(qpos.to(self.device, torch.float32), qvel.to(self.device, torch.float32),
                                  self.last_action, command.to(self.device, torch.float32))
        rolled = torch.cat([self.obs[:, 1:], frame[:, None]], dim=1)
        self.obs = torch.where(self._fresh[:, None, None], frame[:, None].expand_as(self.obs), rolled)
        self._fresh.zero_()
        action = self.net(self.obs.reshape(self.num_envs, -1))
        self.last_action = action
        return self.layout.leg_targets(action)
