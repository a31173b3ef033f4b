"""G1 velocity-and-height tracking: an rsl-rl 5.x ``VecEnv`` over mujoco-warp.

The legs learn to track a base command [vx, vy, yaw_rate, z] at 50 Hz (physics dt 5 ms,
4 substeps in one CUDA graph) while the waist and arms follow random targets from a
disturbance generator, the hands carry random payloads, are pushed and pulled by sustained
forces (the reaction of a pressed button or a pushed shelf), and the base is pushed now and
then. Everything per environment is a batched torch op on mujoco-warp's arrays (zero-copy
views on the same device and stream); resets are masked writes, so a step never waits for
the host.

``LocomotionCfg(backend="rollout", device="cpu")`` steps the same model with MuJoCo C on the
CPU's cores instead (:class:`hmg_warp.sim.RolloutSim`), for training where there is no GPU;
the env's torch code is the same, the contact features come from contact sensors.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np
import torch
import warp as wp
from tensordict import TensorDict

from hmg_warp.locomotion import FALL_HEIGHT_M, FALL_TILT_COS, FRAME_DIM, ObsLayout, has_fallen
from hmg_warp.poses import quat_rotate, quat_rotate_inv, yaw_of
from hmg_warp.robot import G1, STAND_HEIGHT_M
from hmg_warp.scene import g1_scene, g1_scene_spec, strip_visual_meshes
from hmg_warp.sim import RolloutSim, Sim, SimCfg

__all__ = ["LocomotionCfg", "RewardCfg", "LocomotionEnv"]

# The reward terms, in RewardCfg's names: error kernels exp(-e^2 / sigma^2) of the velocity,
# yaw-rate and height errors, then the terms linear in their quantity (LocomotionEnv._rewards).
_GAUSSIAN = ("lin_vel", "lin_vel_fine", "yaw_rate", "yaw_rate_fine", "height", "height_fine")
_SIGMA2 = (0.25, 0.02, 0.25, 0.04, 0.04, 0.0025)
_LINEAR = ("lin_vel_z", "ang_vel_xy", "upright", "torques", "dof_acc", "action_rate", "joint_limits", "air_time",
           "slip", "stand_still", "hip_pos", "self_collision", "floor_contact", "alive")
_UNIFORM_COLS = 1024  # uniform draws per env in one block (a step takes about 270 of them)

try:  # rsl-rl is an optional dependency of the library (needed for training only)
    from rsl_rl.env import VecEnv as _VecEnv
except ImportError:  # pragma: no cover
    _VecEnv = object


@dataclass
class RewardCfg:
    """Reward weights (per second; the env multiplies by the policy dt) and shapes."""

    lin_vel: float = 1.0  # exp(-|v_xy - cmd|^2 / 0.25), heading frame
    lin_vel_fine: float = 1.0  # exp(-|v_xy - cmd|^2 / 0.02)
    yaw_rate: float = 1.0  # exp(-e^2 / 0.25), e = filtered yaw rate - command
    yaw_rate_fine: float = 0.5  # exp(-e^2 / 0.04)
    # The pelvis twists with every step (yaw-rate std 0.4-0.9 rad/s while walking), so the
    # instantaneous error rarely fell inside the kernels above: the it-849 policy (yaw rewarded on
    # the raw rate) ignored the yaw command and spun at +0.6 rad/s under every command. The yaw
    # terms now score a first-order low-pass of the yaw rate with this time constant.
    yaw_filter_s: float = 0.5
    height: float = 0.5  # exp(-e^2 / 0.04)
    height_fine: float = 1.0  # exp(-e^2 / 0.0025)
    lin_vel_z: float = -1.0
    ang_vel_xy: float = -0.05
    upright: float = -5.0  # |projected gravity xy|^2 of the pelvis
    torques: float = -1.0e-5
    dof_acc: float = -2.5e-7
    action_rate: float = -0.01
    joint_limits: float = -5.0
    air_time: float = 1.0  # (air time - air_time_target) at touchdown, when moving
    air_time_target_s: float = 0.3
    slip: float = -0.2  # foot speed^2 while in contact
    stand_still: float = -0.5  # a foot off the floor under a still command
    hip_pos: float = -0.5  # hip roll/yaw away from the standing pose
    self_collision: float = -1.0  # contacts between two leg geoms (feet or legs crossing)
    floor_contact: float = -1.0  # robot geoms other than the feet touching the floor
    alive: float = 0.5
    termination: float = -5.0  # once, on a fall (not dt-scaled)


@dataclass
class LocomotionCfg:
    """The locomotion task: commands, disturbances, randomisation, noise, rewards."""

    num_envs: int = 4096
    device: str | None = None  # Warp/torch device; None = CUDA if present
    seed: int = 0
    episode_s: float = 20.0
    decimation: int = 4  # physics steps per policy step (dt 5 ms -> 50 Hz)
    history: int = 5  # observation frames the policy sees
    action_scale: float = 0.25  # times effort/kp per joint (mjlab's rule)
    action_clip: float = 10.0
    # Commands (heading frame) and pelvis height; re-sampled every command_s.
    vx: tuple[float, float] = (-0.6, 1.0)
    vy: tuple[float, float] = (-0.4, 0.4)
    yaw_rate: tuple[float, float] = (-1.0, 1.0)
    z: tuple[float, float] = (0.45, STAND_HEIGHT_M)
    still_prob: float = 0.15  # zero velocity
    nominal_z_prob: float = 0.3  # z at standing height
    command_s: tuple[float, float] = (4.0, 8.0)
    # Upper-body disturbance: targets uniform in [stand, limits] scaled by the curriculum level.
    upper_body_s: tuple[float, float] = (1.0, 2.0)
    curriculum_start: float = 0.1
    curriculum_step: float = 0.1  # level change per num_envs episodes, up when tracked, down on falls
    curriculum_vel_err: float = 0.4  # m/s: an episode's mean planar velocity error that counts as tracked
    curriculum: bool = True
    payload_kg: tuple[float, float] = (0.0, 3.0)  # at each hand, per episode
    push_s: tuple[float, float] = (5.0, 10.0)
    push_mps: float = 0.5
    # Sustained hand forces: with hand_force_prob per upper-body segment (1-2 s), each wrist gets a
    # constant world-frame force, uniform in direction, up to hand_force_n times the curriculum
    # level. (The it-849 policy, never trained with one, walked backwards when the legged G1
    # pressed a button or pushed a shelf, until it fell.)
    hand_force_prob: float = 0.3
    hand_force_n: float = 40.0
    # Domain randomisation, per episode.
    friction: tuple[float, float] = (0.4, 1.2)
    mass_scale: tuple[float, float] = (0.9, 1.1)
    kp_scale: tuple[float, float] = (0.85, 1.15)
    kd_scale: tuple[float, float] = (0.85, 1.15)
    strength: tuple[float, float] = (0.85, 1.15)
    delay_prob: float = 0.5  # apply the previous action (one 20 ms step late)
    init_joint_noise: float = 0.05
    # Observation noise (uniform half-widths) on the policy's observation.
    noise: bool = True
    noise_ang_vel: float = 0.2
    noise_gravity: float = 0.05
    noise_joint_pos: float = 0.01
    noise_joint_vel: float = 1.5
    # Falls.
    fall_height_m: float = FALL_HEIGHT_M
    fall_tilt_cos: float = FALL_TILT_COS  # pelvis z axis below this cosine to vertical
    rewards: RewardCfg = field(default_factory=RewardCfg)
    # Physics: "warp" (mujoco-warp, any Warp device) or "rollout" (MuJoCo C on the CPU's cores
    # through mujoco.rollout, for training without a GPU: 5.8-7.0x mujoco-warp on a 2-core CPU).
    backend: str = "warp"
    threads: int | None = None  # rollout's threads (default: every core)
    # mujoco-warp's sizes per world.
    nconmax: int = 96
    njmax: int = 320


def _as_slice(index: torch.Tensor):
    """A contiguous ascending index as a slice (indexing with it is a view, not a gather)."""
    a = index.tolist()
    return slice(a[0], a[-1] + 1) if a and a == list(range(a[0], a[-1] + 1)) else index


class LocomotionEnv(_VecEnv):
    """rsl-rl VecEnv: ``obs["policy"]`` (noisy history), ``obs["critic"]`` (clean + privileged)."""

    def __init__(self, cfg: LocomotionCfg | None = None, robot: G1 | None = None):
        cfg = cfg or LocomotionCfg()
        self.cfg = cfg
        if cfg.num_envs < 1:
            raise ValueError(f"LocomotionCfg.num_envs={cfg.num_envs}: must be >= 1")
        if not cfg.z[0] <= cfg.z[1] <= STAND_HEIGHT_M + 0.02:
            raise ValueError(f"LocomotionCfg.z={cfg.z}: expected (low, high) with high <= {STAND_HEIGHT_M}")
        self.robot = robot or G1("legged")
        if self.robot.embodiment != "legged":
            raise ValueError("robot: the locomotion task needs the legged G1")
        wp.init()
        wp_device = wp.get_device(cfg.device)
        self.device = torch.device(wp.device_to_torch(wp_device))
        self.num_envs = n = cfg.num_envs
        self.num_actions = 12
        self.dt = cfg.decimation * 0.005
        self.max_episode_length = int(round(cfg.episode_s / self.dt))
        per_world = ("body_mass", "geom_friction", "actuator_gainprm", "actuator_biasprm", "actuator_forcerange")
        if cfg.backend == "rollout":
            if wp_device.is_cuda:
                raise ValueError("LocomotionCfg.backend='rollout' runs MuJoCo C on the CPU: set device='cpu', "
                                 "or backend='warp' on a GPU")
            spec = strip_visual_meshes(g1_scene_spec(self.robot))
            spec.option.timestep = 0.005
            legs = ("subtree", "left_hip_pitch_link"), ("subtree", "right_hip_pitch_link")
            self.sim = RolloutSim(spec, n, substeps=cfg.decimation, nthread=cfg.threads, per_world_fields=per_world,
                                  contact_counts={
                                      "left_foot_floor": (("body", "left_ankle_roll_link"), ("geom", "floor")),
                                      "right_foot_floor": (("body", "right_ankle_roll_link"), ("geom", "floor")),
                                      "robot_floor": (("subtree", "pelvis"), ("geom", "floor")),
                                      "legs_left_right": legs, "legs_left": (legs[0], legs[0]),
                                      "legs_right": (legs[1], legs[1])})
            self.mjm = mjm = self.sim.mjm
        elif cfg.backend == "warp":
            self.mjm = mjm = g1_scene(self.robot)
            mjm.opt.timestep = 0.005
            self.sim = Sim(mjm, SimCfg(nworld=n, nconmax=cfg.nconmax, njmax=cfg.njmax, device=str(wp_device),
                                       substeps=cfg.decimation, per_world_fields=per_world))
            self.sim.reset()
        else:
            raise ValueError(f"LocomotionCfg.backend={cfg.backend!r}: expected 'warp' (mujoco-warp) or 'rollout' "
                             "(MuJoCo C on the CPU)")
        if wp_device.is_cuda:  # torch and Warp on one stream: no races, no syncs
            torch.cuda.set_stream(wp.stream_to_torch(wp_device.stream))
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(cfg.seed)
        self._u, self._u_at = torch.empty(cfg.num_envs, 0, device=self.device), 0
        self._views()
        self._tables()
        self._buffers()
        self.reset_all()

    # -- setup -----------------------------------------------------------------------------
    def _views(self):
        if isinstance(self.sim, RolloutSim):
            s = self.sim
            self.qpos, self.qvel, self.ctrl, self.qacc, self.act_force = s.qpos, s.qvel, s.ctrl, s.qacc, s.actuator_force
            self.qacc_warmstart = s.qacc_warmstart
            self.site_xpos, self.xfrc = s.site_xpos, s.xfrc_applied
            f = s.fields
            self.body_mass, self.geom_friction = f["body_mass"], f["geom_friction"]
            self.gainprm, self.biasprm, self.forcerange = (f["actuator_gainprm"], f["actuator_biasprm"],
                                                           f["actuator_forcerange"])
            return
        d, m = self.sim.d, self.sim.m
        t = wp.to_torch
        self.qpos, self.qvel, self.ctrl = t(d.qpos), t(d.qvel), t(d.ctrl)
        self.qacc, self.qacc_warmstart, self.act_force = t(d.qacc), t(d.qacc_warmstart), t(d.actuator_force)
        self.site_xpos = t(d.site_xpos)
        self.xfrc = t(d.xfrc_applied)  # (N, nbody, 6): force, torque (world frame, at the body's CoM)
        self.con_geom, self.con_world, self.con_dist = t(d.contact.geom), t(d.contact.worldid), t(d.contact.dist)
        self.nacon = t(d.nacon)
        self.body_mass, self.geom_friction = t(m.body_mass), t(m.geom_friction)
        self.gainprm, self.biasprm, self.forcerange = (t(m.actuator_gainprm), t(m.actuator_biasprm),
                                                       t(m.actuator_forcerange))

    def _tables(self):
        r, mjm, dev = self.robot, self.mjm, self.device
        self.layout = ObsLayout(r, dev, self.cfg.action_scale)
        key = mjm.key("stand")
        self.stand_qpos = torch.as_tensor(key.qpos, dtype=torch.float32, device=dev)
        self.stand_ctrl = torch.as_tensor(key.ctrl, dtype=torch.float32, device=dev)
        upper = np.concatenate([r.group_actuator[g] for g in ("waist", "left_arm", "right_arm")])
        self.upper_act = torch.as_tensor(upper, dtype=torch.long, device=dev)
        self.leg_act = _as_slice(self.layout.leg_actuator)
        uq = np.concatenate([r.group_qpos[g] for g in ("waist", "left_arm", "right_arm")])
        lo, hi = r.joint_limits()
        self.upper_default = self.stand_qpos[torch.as_tensor(uq, device=dev)]
        self.upper_lo = torch.as_tensor(lo[uq], dtype=torch.float32, device=dev)
        self.upper_hi = torch.as_tensor(hi[uq], dtype=torch.float32, device=dev)
        lq = r.group_qpos["legs"]
        mid, half = (lo[lq] + hi[lq]) / 2, (hi[lq] - lo[lq]) / 2
        self.leg_soft_lo = torch.as_tensor(mid - 0.95 * half, dtype=torch.float32, device=dev)
        self.leg_soft_hi = torch.as_tensor(mid + 0.95 * half, dtype=torch.float32, device=dev)
        self.leg_dof = _as_slice(self.layout.joint_dof[:12])
        self.leg_qpos = _as_slice(self.layout.joint_qpos[:12])
        names = [mjm.joint(int(j)).name for j in r.groups["legs"]]
        self.hip_idx = torch.tensor([i for i, nm in enumerate(names) if "hip_roll" in nm or "hip_yaw" in nm],
                                    device=dev)
        self.foot_site = torch.tensor([r.site_id("left_foot"), r.site_id("right_foot")], device=dev)
        # Geom classes for contact features.
        body_of = mjm.geom_bodyid
        bname = lambda b: mjm.body(int(b)).name  # noqa: E731
        floor = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        is_robot = np.array([body_of[g] != 0 for g in range(mjm.ngeom)])
        foot = np.zeros(mjm.ngeom, dtype=np.int64)
        foot[[g for g in range(mjm.ngeom) if bname(body_of[g]) == "left_ankle_roll_link"]] = 1
        foot[[g for g in range(mjm.ngeom) if bname(body_of[g]) == "right_ankle_roll_link"]] = 2
        leg_bodies = {mjm.body(int(mjm.jnt_bodyid[j])).name for j in r.groups["legs"]}
        is_leg = np.array([bname(body_of[g]) in leg_bodies for g in range(mjm.ngeom)])
        geom_t = lambda a: torch.as_tensor(a, device=dev)  # noqa: E731
        self.g_floor = geom_t(np.arange(mjm.ngeom) == floor)
        self.g_robot, self.g_foot, self.g_leg = geom_t(is_robot), geom_t(foot), geom_t(is_leg)
        self.hand_body = torch.tensor([mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_BODY, f"{s}_wrist_yaw_link")
                                       for s in ("left", "right")], device=dev)
        # Nominal model values for randomisation.
        self.nom_mass = self.body_mass[0].clone()
        self.nom_friction = self.geom_friction[0].clone()
        self.nom_gain = self.gainprm[0].clone()
        self.nom_bias = self.biasprm[0].clone()
        self.nom_force = self.forcerange[0].clone()
        self.body_act = torch.cat([self.layout.leg_actuator, self.upper_act])
        # The per-step draws' constants (each op on (num_envs, ...) is a kernel launch).
        self.act_index = _as_slice(self.body_act)
        self.nom_gain_a = self.nom_gain[self.act_index, 0].clone()
        self.nom_bias_a = self.nom_bias[self.act_index, 1:3].clone()
        self.nom_force_a = self.nom_force[self.act_index].clone()
        self.hand_onehot = torch.zeros(2, self.nom_mass.shape[0], device=dev)
        self.hand_onehot[[0, 1], self.hand_body] = 1.0
        c = self.cfg
        self.cmd_lo = torch.tensor([c.vx[0], c.vy[0], c.yaw_rate[0], c.z[0]], device=dev)
        self.cmd_span = torch.tensor([c.vx[1], c.vy[1], c.yaw_rate[1], c.z[1]], device=dev) - self.cmd_lo
        self.cmd_probs = torch.tensor([c.still_prob, c.nominal_z_prob], device=dev)
        self.cmd_alt = torch.tensor([0.0, 0.0, 0.0, STAND_HEIGHT_M], device=dev)  # still: v = 0; nominal: z
        self.cmd_flag = torch.tensor([0, 0, 0, 1], device=dev)
        self.ub_span_lo = self.upper_lo - self.upper_default
        self.ub_span = self.upper_hi - self.upper_lo
        # (the reward weights are read here, once)
        self.gauss_scale = torch.tensor([-1.0 / s2 for s2 in _SIGMA2], device=dev)
        self.reward_weights = torch.tensor([getattr(c.rewards, k) for k in _GAUSSIAN + _LINEAR], device=dev)
        self.ones = torch.ones(self.num_envs, device=dev)
        if isinstance(self.sim, RolloutSim):  # columns of its contact counts, by the names of __init__'s pairs
            col = self.sim.contact_names.index
            self.con_feet = [col("left_foot_floor"), col("right_foot_floor")]
            self.con_legs = [col("legs_left_right"), col("legs_left"), col("legs_right")]
            self.con_robot_floor = col("robot_floor")
        else:
            self.contact_slot = torch.arange(self.con_geom.shape[0], device=dev)
        # Observation noise half-widths per frame entry, made once: a host tensor moved to the
        # device every step was a host-to-device copy, which waits for the device's queue.
        self.noise_scale = torch.cat([torch.full((3,), c.noise_ang_vel), torch.full((3,), c.noise_gravity),
                                      torch.full((29,), c.noise_joint_pos), torch.full((29,), c.noise_joint_vel),
                                      torch.zeros(FRAME_DIM - 64)]).to(dev)

    def _buffers(self):
        n, dev, f = self.num_envs, self.device, torch.float32
        z = lambda *s, dtype=f: torch.zeros(n, *s, device=dev, dtype=dtype)  # noqa: E731
        self.episode_length_buf = z(dtype=torch.long)
        self.command = z(4)
        self.command_timer = z()
        self.actions, self.last_actions, self.applied = z(12), z(12), z(12)
        self.delay = z(dtype=torch.bool)
        self.ub_from, self.ub_to = z(17), z(17)
        self.ub_t, self.ub_T = z(), torch.ones(n, device=dev)
        self.push_timer = z()
        self.payload = z(2)
        self.friction = z()
        self.air_time = z(2)
        self.contact = z(2, dtype=torch.bool)
        self.foot_pos_prev = z(2, 3)
        self.hist = z(self.cfg.history, FRAME_DIM)
        self.ep_vel_err = z()
        self.yaw_rate_filt = z()  # low-passed world yaw rate of the pelvis (RewardCfg.yaw_filter_s)
        self.level = torch.full((), float(self.cfg.curriculum_start), device=dev)
        self.extras: dict = {}
        self._reward_sums: dict[str, torch.Tensor] = {}

    # -- randomisation and resets (masked, no host sync) -----------------------------------
    def _rand(self, *shape, lo_hi=(0.0, 1.0)):
        """Uniform draws (num_envs, *shape) in lo_hi, sliced from a block of _UNIFORM_COLS columns
        per env (one kernel for several steps' draws, not one per call: the step is bound by
        kernel launches at 4096 envs)."""
        k = math.prod(shape)
        if self._u_at + k > self._u.shape[1]:
            self._u = torch.rand(self.num_envs, max(k, _UNIFORM_COLS), generator=self.gen, device=self.device)
            self._u_at = 0
        u = self._u[:, self._u_at:self._u_at + k].reshape(self.num_envs, *shape)
        self._u_at += k
        lo, hi = lo_hi
        return u if (lo, hi) == (0.0, 1.0) else lo + (hi - lo) * u

    def _sample_commands(self, mask: torch.Tensor):
        """Commands uniform in the box; still_prob of them standing still, nominal_z_prob at the
        standing height."""
        c = self.cfg
        cmd = self.cmd_lo + self.cmd_span * self._rand(4)
        flags = (self._rand(2) < self.cmd_probs)[:, self.cmd_flag]  # (still, still, still, nominal)
        cmd = torch.where(flags, self.cmd_alt, cmd)
        self.command = torch.where(mask[:, None], cmd, self.command)
        self.command_timer = torch.where(mask, self._rand(lo_hi=c.command_s), self.command_timer)

    def _sample_upper_body(self, mask: torch.Tensor):
        """New upper-body targets for ``mask``: interpolate from the current one over 1-2 s."""
        # uniform in [default + level (lo - default), default + level (hi - default)]
        target = self.upper_default + self.level * (self.ub_span_lo + self.ub_span * self._rand(17))
        now = self._upper_body_target()
        self.ub_from = torch.where(mask[:, None], now, self.ub_from)
        self.ub_to = torch.where(mask[:, None], target, self.ub_to)
        self.ub_t = torch.where(mask, 0.0, self.ub_t)
        self.ub_T = torch.where(mask, self._rand(lo_hi=self.cfg.upper_body_s), self.ub_T)
        self._sample_hand_forces(mask)

    def _sample_hand_forces(self, mask: torch.Tensor):
        """New sustained wrist forces for ``mask`` (cfg.hand_force_*): each wrist's is off with
        probability 1 - hand_force_prob."""
        c = self.cfg
        direction = torch.randn(self.num_envs, 2, 3, generator=self.gen, device=self.device)
        direction = direction / direction.norm(dim=2, keepdim=True).clamp(min=1e-6)
        size = torch.where(self._rand(2) < c.hand_force_prob, self._rand(2), 0.0) * (c.hand_force_n * self.level)
        force = direction * size[:, :, None]
        now = self.xfrc[:, self.hand_body, :3]
        self.xfrc[:, self.hand_body, :3] = torch.where(mask[:, None, None], force, now)

    def _upper_body_target(self) -> torch.Tensor:
        s = (self.ub_t / self.ub_T).clamp(0.0, 1.0)[:, None]
        return self.ub_from + (self.ub_to - self.ub_from) * s

    def _randomise_model(self, mask: torch.Tensor):
        c, m1, m3 = self.cfg, mask[:, None], mask[:, None, None]
        payload = self._rand(2, lo_hi=c.payload_kg)
        mass = self.nom_mass * self._rand(self.nom_mass.shape[0], lo_hi=c.mass_scale) + payload @ self.hand_onehot
        self.body_mass.copy_(torch.where(m1, mass, self.body_mass))
        self.payload = torch.where(m1, payload, self.payload)
        fr = self._rand(lo_hi=c.friction)  # sliding friction, every geom
        self.geom_friction[:, :, 0] = torch.where(m1, fr[:, None], self.geom_friction[:, :, 0])
        self.friction = torch.where(mask, fr, self.friction)
        a, na = self.act_index, self.nom_gain_a.shape[0]
        s = self._rand(na, lo_hi=c.strength)
        kp = self._rand(na, lo_hi=c.kp_scale) * s
        kd = self._rand(na, lo_hi=c.kd_scale) * s
        self.gainprm[:, a, 0] = torch.where(m1, self.nom_gain_a * kp, self.gainprm[:, a, 0])
        bias = self.nom_bias_a * torch.stack([kp, kd], dim=2)
        self.biasprm[:, a, 1:3] = torch.where(m3, bias, self.biasprm[:, a, 1:3])
        self.forcerange[:, a] = torch.where(m3, self.nom_force_a * s[:, :, None], self.forcerange[:, a])
        self.delay = torch.where(mask, self._rand() < c.delay_prob, self.delay)

    def _reset(self, mask: torch.Tensor, command_due: torch.Tensor | None = None,
               upper_due: torch.Tensor | None = None):
        """Start new episodes in ``mask``'s envs; new commands also for ``command_due``'s, new
        upper-body targets also for ``upper_due``'s (one draw each per step)."""
        c, m1 = self.cfg, mask[:, None]
        q = self.stand_qpos.expand(self.num_envs, -1).clone()
        yaw = self._rand(lo_hi=(-math.pi, math.pi))
        q[:, 3] = torch.cos(yaw / 2)
        q[:, 6] = torch.sin(yaw / 2)
        q[:, 0:2] = self.qpos[:, 0:2]  # stay where the robot was (a flat floor is the same anywhere)
        q[:, self.layout.joint_qpos] += c.init_joint_noise * (2 * self._rand(29) - 1)
        self.qpos.copy_(torch.where(m1, q, self.qpos))
        self.qvel.copy_(torch.where(m1, 0.0, self.qvel))
        self.qacc_warmstart.copy_(torch.where(m1, 0.0, self.qacc_warmstart))
        self.ctrl.copy_(torch.where(m1, self.stand_ctrl, self.ctrl))
        self._randomise_model(mask)
        self._sample_commands(mask if command_due is None else mask | command_due)
        self.ub_from = torch.where(m1, self.upper_default, self.ub_from)
        self.ub_to = torch.where(m1, self.upper_default, self.ub_to)
        self._sample_upper_body(mask if upper_due is None else mask | upper_due)
        self.push_timer = torch.where(mask, self._rand(lo_hi=c.push_s), self.push_timer)
        for buf in ("actions", "last_actions", "applied", "air_time", "ep_vel_err", "yaw_rate_filt"):
            setattr(self, buf, torch.where(mask.view(-1, *[1] * (getattr(self, buf).dim() - 1)), 0.0,
                                           getattr(self, buf)))
        self.contact = torch.where(m1, True, self.contact)
        self.episode_length_buf = torch.where(mask, 0, self.episode_length_buf)

    def reset_all(self):
        everyone = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        self._reset(everyone)
        self.foot_pos_prev = self._foot_pos()
        self._observe(everyone)

    def reset(self):
        self.reset_all()
        return self.get_observations(), {}

    # -- state features --------------------------------------------------------------------
    def _foot_pos(self) -> torch.Tensor:
        return self.site_xpos[:, self.foot_site]

    def _contacts(self):
        """Per world: foot-floor contact (N, 2), leg self-contacts (N,), non-foot floor contacts (N,)."""
        if isinstance(self.sim, RolloutSim):  # its contact sensors
            c = self.sim.contact_count
            feet = c[:, self.con_feet]
            return feet > 0, c[:, self.con_legs].sum(1), c[:, self.con_robot_floor] - feet.sum(1)
        valid = (self.contact_slot < self.nacon[0]) & (self.con_dist < 0.0)
        g0, g1 = self.con_geom[:, 0].clamp(min=0), self.con_geom[:, 1].clamp(min=0)
        w = torch.where(valid, self.con_world, 0).long()
        fl0, fl1 = self.g_floor[g0], self.g_floor[g1]
        foot0, foot1 = self.g_foot[g0], self.g_foot[g1]
        floor_foot = torch.where(fl0, foot1, torch.where(fl1, foot0, 0))
        feats = torch.stack([
            valid & (floor_foot == 1),
            valid & (floor_foot == 2),
            valid & self.g_leg[g0] & self.g_leg[g1],
            valid & (fl0 | fl1) & (floor_foot == 0),
        ], dim=1).float()
        counts = torch.zeros(self.num_envs, 4, device=self.device).index_add_(0, w, feats)
        return counts[:, :2] > 0, counts[:, 2], counts[:, 3]

    # -- the step --------------------------------------------------------------------------
    def step(self, actions: torch.Tensor):
        c, dt = self.cfg, self.dt
        self.last_actions = self.actions
        self.actions = actions.to(self.device).clamp(-c.action_clip, c.action_clip)
        self.applied = torch.where(self.delay[:, None], self.last_actions, self.actions)
        self.ctrl[:, self.leg_act] = self.layout.leg_targets(self.applied)
        self.ub_t = self.ub_t + dt
        self.ctrl[:, self.upper_act] = self._upper_body_target()
        self.sim.step()
        self.episode_length_buf += 1

        rew, fell = self._rewards()
        time_out = self.episode_length_buf >= self.max_episode_length
        done = fell | time_out

        if c.curriculum:
            self._update_curriculum(time_out, fell)

        # Timers: pushes, then commands and upper-body targets (drawn with the resets).
        self.push_timer = self.push_timer - dt
        push = self.push_timer <= 0
        kick = self._rand(2, lo_hi=(-c.push_mps, c.push_mps))
        self.qvel[:, 0:2] += torch.where(push[:, None], kick, 0.0)
        self.push_timer = torch.where(push, self._rand(lo_hi=c.push_s), self.push_timer)
        self.command_timer = self.command_timer - dt
        self._reset(done, self.command_timer <= 0, self.ub_t >= self.ub_T)
        self._observe(done)
        self.extras = {"time_outs": time_out & ~fell, "log": self._log(fell, done)}
        return self.get_observations(), rew, done, self.extras

    def _update_curriculum(self, time_out: torch.Tensor, fell: torch.Tensor):
        """The upper-body range: episodes that end tracking well widen it, falls narrow it.
        "Well" is a mean planar velocity error under ``curriculum_vel_err`` m/s over the episode.
        The instantaneous error includes the pelvis' sway within each step, so a tighter
        threshold (0.25 in the first H100 run) was never met and the level stayed at 0."""
        c = self.cfg
        survived = time_out & ~fell & (self.episode_length_buf >= self.max_episode_length // 2)
        good = survived & (self.ep_vel_err / self.episode_length_buf.clamp(min=1) < c.curriculum_vel_err)
        delta = (good.float().sum() - fell.float().sum()) * (c.curriculum_step / self.num_envs)
        self.level = (self.level + delta).clamp(0.0, 1.0)

    def _rewards(self):
        c, w, dt = self.cfg, self.cfg.rewards, self.dt
        q, v = self.qpos, self.qvel
        quat = q[:, 3:7]
        grav = quat_rotate_inv(quat, self.layout.gravity.expand(self.num_envs, 3))
        yaw = yaw_of(quat)
        cy, sy = torch.cos(yaw), torch.sin(yaw)
        v_head = torch.stack([cy * v[:, 0] + sy * v[:, 1], -sy * v[:, 0] + cy * v[:, 1]], dim=1)
        w_world = quat_rotate(quat, v[:, 3:6])
        self.yaw_rate_filt += dt / (w.yaw_filter_s + dt) * (w_world[:, 2] - self.yaw_rate_filt)
        cmd = self.command
        # (the reported yaw-rate error is the raw one; the reward scores the filtered rate)
        self.errors_signed = torch.cat([v_head, w_world[:, 2:3], q[:, 2:3]], dim=1) - cmd
        self.errors = self.errors_signed.abs()
        e_v = self.errors_signed[:, :2].square().sum(1)
        e_w = (self.yaw_rate_filt - cmd[:, 2]) ** 2
        e_z = self.errors_signed[:, 3].square()
        self.ep_vel_err += e_v.sqrt()

        contact, self_col, floor_col = self._contacts()
        foot_pos = self._foot_pos()
        foot_vel = (foot_pos - self.foot_pos_prev) / dt
        self.foot_pos_prev = foot_pos
        first_contact = contact & ~self.contact & (self.air_time > 0)
        self.air_time = self.air_time + dt
        moving = (cmd[:, :3].abs().sum(1) > 0.1).float()
        still = 1.0 - moving
        air_rew = ((self.air_time - w.air_time_target_s).clamp(max=0.2) * first_contact).sum(1) * moving
        self.air_time = torch.where(contact, 0.0, self.air_time)
        self.contact = contact
        tau = self.act_force[:, self.leg_act]
        lq = q[:, self.leg_qpos]
        limits = ((lq - self.leg_soft_hi).clamp(min=0) + (self.leg_soft_lo - lq).clamp(min=0)).sum(1)
        hip = ((lq - self.layout.leg_default)[:, self.hip_idx] ** 2).sum(1)

        fell = has_fallen(q, c.fall_height_m, c.fall_tilt_cos) | ~torch.isfinite(q.sum(1) + v.sum(1))
        # Every term is its RewardCfg weight times a kernel of an error (the first six, _GAUSSIAN)
        # or a penalty quantity (_LINEAR); one stack of each and one multiply by the weights.
        vv = v[:, 2:5].square()
        gauss = torch.exp(torch.stack([e_v, e_v, e_w, e_w, e_z, e_z], dim=1) * self.gauss_scale)
        linear = torch.stack([
            vv[:, 0],  # lin_vel_z
            vv[:, 1:].sum(1),  # ang_vel_xy
            grav[:, :2].square().sum(1),  # upright
            tau.square().sum(1),  # torques
            self.qacc[:, self.leg_dof].square().sum(1),  # dof_acc
            (self.actions - self.last_actions).square().sum(1),  # action_rate
            limits,  # joint_limits
            air_rew / dt,  # air_time
            (foot_vel[:, :, :2].square().sum(2) * contact).sum(1) * (self.episode_length_buf > 1),  # slip
            still * (~contact).sum(1),  # stand_still
            hip,  # hip_pos
            self_col,  # self_collision
            floor_col,  # floor_contact
            self.ones,  # alive
        ], dim=1)
        r = torch.nan_to_num(torch.cat([gauss, linear], dim=1) * self.reward_weights, nan=0.0, posinf=0.0, neginf=0.0)
        means = r.mean(0)  # (views of one tensor: no kernel per term)
        self._reward_sums = {k: means[i] for i, k in enumerate(_GAUSSIAN + _LINEAR)}
        return r.sum(1) * dt + w.termination * fell.float(), fell

    def _observe(self, fresh: torch.Tensor):
        c = self.cfg
        frame = self.layout.frame(self.qpos, self.qvel, self.actions, self.command)
        self.clean_frame = frame
        if c.noise:
            frame = frame + self.noise_scale * self._rand(FRAME_DIM, lo_hi=(-1.0, 1.0))
        rolled = torch.cat([self.hist[:, 1:], frame[:, None]], dim=1)
        self.hist = torch.where(fresh[:, None, None], frame[:, None].expand_as(self.hist), rolled)

    def _privileged(self) -> torch.Tensor:
        q, v = self.qpos, self.qvel
        lin_body = quat_rotate_inv(q[:, 3:7], v[:, 0:3])
        foot_h = self._foot_pos()[:, :, 2]
        return torch.cat([self.clean_frame, lin_body, q[:, 2:3], self.contact.float(), foot_h, self.payload,
                          self.friction[:, None], self.delay[:, None].float(),
                          self._upper_body_target() - self.upper_default], dim=1)

    def get_observations(self) -> TensorDict:
        return TensorDict({"policy": self.hist.reshape(self.num_envs, -1), "critic": self._privileged()},
                          batch_size=[self.num_envs], device=self.device)

    def _log(self, fell, done):
        log = {f"/reward/{k}": v for k, v in self._reward_sums.items()}
        err = self.errors.mean(0)
        log.update({"/track/vx_err": err[0], "/track/vy_err": err[1], "/track/yaw_rate_err": err[2],
                    "/track/z_err": err[3], "/curriculum/upper_body_level": self.level,
                    "/fall_rate_per_step": fell.float().mean()})
        return log

    # -- checkpoint state ------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"curriculum_level": float(self.level), "cfg": asdict(self.cfg)}

    def load_state_dict(self, state: dict):
        self.level.fill_(float(state["curriculum_level"]))
