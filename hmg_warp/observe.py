"""The task scenes' observation and action interface, shared by the generator (which records
through it) and policy evaluation (which acts through it), batched torch on the sim's device.

- :class:`StateReader`: per env the dataset's ``observation.state`` (joint positions and
  velocities: the upper body's, after the legs' on the legged G1; base x, y, yaw, z; left and
  right hand poses) and
  ``observation.environment_state`` (every prop's pose), as zero-copy views of the sim state.
- :class:`HybridActuator`: the hybrid action [upper-body joint targets (17), base command
  vx, vy, yaw_rate, z (4), hand openings (2)] -> controls, one control step of physics. The
  base command drives the floating base controller, or on the legged G1 the RL leg policy
  (:class:`hmg_warp.locomotion.LocomotionPolicy`), which turns it into leg joint targets.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from hmg_warp.demos import ACTION_DIM
from hmg_warp.poses import mats_to_quat, yaw_of

__all__ = ["StateReader", "HybridActuator", "UPPER_GROUPS", "ACTION_DIM"]

UPPER_GROUPS = ("waist", "left_arm", "right_arm")


def _long(a, device):
    return torch.as_tensor(np.asarray(a), dtype=torch.long, device=device)


class StateReader:
    """Reads a task env (:class:`hmg_warp.tasks.benchmark.TaskEnv`), floating or legged."""

    def __init__(self, env):
        self.env = env
        r, m, dev = env.robot, env.mjm, env.device
        self.legged = env.embodiment == "legged"
        self.upper_qadr = np.concatenate([r.group_qpos[g] for g in UPPER_GROUPS])
        self.upper_dof = np.concatenate([r.group_dof[g] for g in UPPER_GROUPS])
        self.upper_qadr_t, self.upper_dof_t = _long(self.upper_qadr, dev), _long(self.upper_dof, dev)
        groups = (("legs",) if self.legged else ()) + UPPER_GROUPS  # the dataset's joints
        self.joint_qadr_t = _long(np.concatenate([r.group_qpos[g] for g in groups]), dev)
        self.joint_dof_t = _long(np.concatenate([r.group_dof[g] for g in groups]), dev)
        if not self.legged:
            self.base_qadr = np.array([int(m.joint(n).qposadr[0]) for n in ("base_x", "base_y", "base_yaw", "base_z")])
            self.base_qadr_t = _long(self.base_qadr, dev)
        self.site_t = _long([r.site_id(s) for s in ("left_hand", "right_hand")], dev)
        self.props = [p.name for p in env.task.placements]
        self.body_t = _long([env.body_id[p] for p in self.props], dev)
        d = env.sim.d
        self.site_xpos, self.site_xmat = wp.to_torch(d.site_xpos), wp.to_torch(d.site_xmat)

    def joint_pos(self) -> torch.Tensor:
        return self.env.qpos[:, self.joint_qadr_t]

    def joint_vel(self) -> torch.Tensor:
        return self.env.qvel[:, self.joint_dof_t]

    def base_pose(self) -> torch.Tensor:
        """(N, 4) x, y, yaw, z (the pelvis on the legged G1)."""
        q = self.env.qpos
        if self.legged:
            return torch.stack([q[:, 0], q[:, 1], yaw_of(q[:, 3:7]), q[:, 2]], 1)
        return q[:, self.base_qadr_t]

    def eef(self) -> torch.Tensor:
        """(N, 2, 7) left and right hand poses (pos + quat wxyz, world)."""
        N = self.env.num_envs
        quat = mats_to_quat(self.site_xmat[:, self.site_t].reshape(-1, 9)).view(N, 2, 4)
        return torch.cat([self.site_xpos[:, self.site_t], quat], -1)

    def objects(self) -> torch.Tensor:
        """(N, P, 7) prop poses (world)."""
        return torch.cat([self.env.xpos[:, self.body_t], self.env.xquat[:, self.body_t]], -1)

    def state(self) -> torch.Tensor:
        """(N, 52) the dataset's observation.state."""
        N = self.env.num_envs
        return torch.cat([self.joint_pos(), self.joint_vel(), self.base_pose(), self.eef().reshape(N, 14)], 1)

    def env_state(self) -> torch.Tensor:
        """(N, 7P) the dataset's observation.environment_state."""
        return self.objects().reshape(self.env.num_envs, -1)


class HybridActuator:
    """Upper-body targets through the gravity-compensating joint controller, hand openings, and
    the base command through the floating base controller or, legged, the leg policy
    (``policy``: an exported policy file, default the shipped one); :meth:`apply` steps the
    physics (one 50 Hz control step)."""

    def __init__(self, env, policy=None):
        from hmg_warp.control import FloatingBaseController, UpperBodyController

        r = env.robot
        self.env = env
        self.legged = env.embodiment == "legged"
        if self.legged:
            from hmg_warp.locomotion import LocomotionPolicy

            self.policy = LocomotionPolicy(r, env.num_envs, env.device, policy)
            self.leg_act_t = self.policy.layout.leg_actuator
        else:
            self.base = FloatingBaseController(r, env.sim)
        self.arms = UpperBodyController(r, env.sim)
        self.upper_act_t = _long(np.concatenate([r.group_actuator[g] for g in UPPER_GROUPS]), env.device)
        self.hand_act_t = _long([r.group_actuator["left_hand"][0], r.group_actuator["right_hand"][0]], env.device)
        self.ctrl = wp.to_torch(env.sim.d.ctrl)

    def reset(self, rows=None):
        """After a state reset (of the envs ``rows``, default all): hold the base where it is
        (legged: a fresh policy history)."""
        if self.legged:
            mask = None
            if rows is not None:
                mask = torch.zeros(self.env.num_envs, dtype=torch.bool, device=self.env.device)
                mask[torch.as_tensor(rows, device=self.env.device)] = True
            self.policy.reset(mask)
        else:
            self.base.reset_from_state(rows)

    def set(self, upper: torch.Tensor, hands: torch.Tensor, cmd: torch.Tensor):
        self.ctrl[:, self.upper_act_t] = self.arms.ctrl(upper.float())
        self.ctrl[:, self.hand_act_t] = hands.float()
        if self.legged:
            self.ctrl[:, self.leg_act_t] = self.policy.act(self.env.qpos, self.env.qvel, cmd.float())
        else:
            self.base.set_command(wp.from_torch(cmd.float().contiguous()))

    def apply(self, upper: torch.Tensor, hands: torch.Tensor, cmd: torch.Tensor):
        self.set(upper, hands, cmd)
        self.env.sim.step()

    def apply_action(self, action: torch.Tensor):
        """action (N, 23) = [upper (17), base command (4), hands (2)]."""
        self.apply(action[:, :17], action[:, 21:23], action[:, 17:21])
