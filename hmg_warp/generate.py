"""Generate demonstrations from one source demo, batched over environments (HumanoidMimicGen).

    python -m hmg_warp.generate --demo push_button_floating --num-envs 4096 --out data/push_button.hdf5

Per batch of environments (all in lockstep, each with its own freshly sampled layout):

1. the source demo's skills are grouped into layers (skills that start together); per layer,
   with f the layer's reference object and e each active end-effector:
2. locomotion: the source's base pose at the layer's start, moved with the object
   (s[f] inv(s0[f]) base0), is the base goal; a collision-free base path is planned
   (:func:`hmg_warp.planning.plan_base_path`, whole-body spheres against the props) and
   followed by :class:`~hmg_warp.planning.BasePathFollower` on the floating base controller;
3. arm motion: the whole-body IK solves the layer's first targets T[e] = s[f] inv(s0[f]) a0[e]
   (torso + arms), and :func:`~hmg_warp.planning.plan_joint_motion` plans the collision-free
   motion there, executed as joint targets;
4. skill adaptation: for every step t of the segment, T_t[e] = s[f] inv(s0[f]) a_t[e] is tracked
   by the IK fast path (torso + arms, warm-started), hands and base commands replayed as
   recorded (optionally with action noise);
5. the task's success predicate decides; successful episodes are written in the demo format
   (robomimic's HDF5 layout), failed ones discarded.

a_t[e] are the source's achieved hand poses; joint targets go through the gravity-compensating
:class:`~hmg_warp.control.UpperBodyController`, and the tracker adds a small integral
correction on the measured hand position error (what is left of tracking errors). This version drives the floating
embodiment (the legged one needs the leg policy of issue 3); one layer of skills per task is
exercised by the shipped demos. Nothing loops over environments in Python.
"""

from __future__ import annotations

import pathlib
import time
from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

import hmg_warp.tasks as tasks
from hmg_warp.demos import Demo, load, save
from hmg_warp.poses import mats_to_quat, transform_poses
from hmg_warp.robot import STAND_HEIGHT_M
from hmg_warp.sim import SimCfg

__all__ = ["GenerateCfg", "Generator", "generate", "transform_poses"]

CONTROL_HZ = 50.0


@dataclass
class GenerateCfg:
    demo: str = "push_button_floating"  # a demo file or the name of a shipped one
    num_envs: int = 64
    num_episodes: int | None = None  # stop after this many successes (default: one batch)
    max_batches: int = 100
    out: str = "data/generated.hdf5"
    device: str | None = None
    seed: int = 0
    action_noise_rad: float = 0.0  # executed upper-body targets + N(0, sigma^2); stored without
    base_samples: int = 64
    arm_samples: int = 64
    settle_s: float = 0.5
    correction_gain: float = 0.05  # per control step, on the hand position error
    # Joint groups the IK moves for a skill: the arms (the waist holds the whole torso and
    # saturates its motors when it leans; add "waist" for tasks that need the reach).
    track_groups: tuple[str, ...] = ("arms",)
    correction_max_m: float = 0.08
    max_walk_s: float = 15.0


class Generator:
    def __init__(self, cfg: GenerateCfg):
        from hmg_warp.collision import SphereCollision
        from hmg_warp.control import FloatingBaseController, UpperBodyController
        from hmg_warp.ik import IKCfg, WholeBodyIK
        from hmg_warp.spheres import robot_spheres

        self.cfg = cfg
        from hmg_warp.demos import resolve

        demos = load(resolve(cfg.demo))
        self.src = demos[0]
        if self.src.embodiment != "floating":
            raise NotImplementedError("the legged embodiment needs the leg policy (issue 3); use a floating demo")
        if not self.src.skills:
            raise ValueError(f"demo {cfg.demo}: no skill segmentation")
        self.env = tasks.make(self.src.task, cfg.num_envs, cfg.device, "floating", seed=cfg.seed,
                              sim_cfg=SimCfg(nworld=cfg.num_envs, device=cfg.device, substeps=4, nconmax=128,
                                             njmax=512))
        env = self.env
        self.dev = env.device
        self.wdev = env.sim.device
        r = env.robot
        self.base = FloatingBaseController(r, env.sim)
        self.arms = UpperBodyController(r, env.sim)
        self.col = SphereCollision(r, robot_spheres(r, device=self.wdev), device=self.wdev, num_envs=cfg.num_envs)
        self.ik = WholeBodyIK(r, IKCfg(), device=self.wdev, collision=self.col)
        self.upper_qadr = np.concatenate([r.group_qpos[g] for g in ("waist", "left_arm", "right_arm")])
        self.upper_act = np.concatenate([r.group_actuator[g] for g in ("waist", "left_arm", "right_arm")])
        self.hand_act = np.array([r.group_actuator["left_hand"][0], r.group_actuator["right_hand"][0]])
        self.upper_dof = np.concatenate([r.group_dof[g] for g in ("waist", "left_arm", "right_arm")])
        # The same index tables as device tensors, built once (the control loop indexes with them).
        t = lambda a: torch.as_tensor(a, dtype=torch.long, device=self.dev)  # noqa: E731
        self.upper_qadr_t, self.upper_dof_t = t(self.upper_qadr), t(self.upper_dof)
        self.upper_act_t, self.hand_act_t = t(self.upper_act), t(self.hand_act)
        self.layers = self._layers()
        self.src_cmd_eef = self._commanded_eef()

    # -- source demo ------------------------------------------------------------------------
    def _layers(self):
        """Skills grouped by start step: [(start, end, frame, [eef...])]."""
        by = {}
        for s in self.src.skills:
            by.setdefault(int(s["start"]), []).append(s)
        out = []
        for start in sorted(by):
            group = by[start]
            out.append((start, max(int(s["end"]) for s in group), group[0]["frame"], [s["eef"] for s in group]))
        return out

    def _commanded_eef(self) -> dict[str, np.ndarray]:
        """Hand poses of the commanded postures (recorded joint targets on the recorded base)."""
        from hmg_warp.kinematics import fk_sites

        r, d = self.env.robot, self.src
        q = np.tile(r.stand_qpos(), (d.num_samples, 1))
        q[:, self.upper_qadr] = d.upper_body
        m = r.model
        for i, n in enumerate(("base_x", "base_y", "base_yaw", "base_z")):
            q[:, m.joint(n).qposadr[0]] = d.base_pose[:, i]
        pos, quat = fk_sites(r, q, device="cpu")
        return {e: np.c_[pos[:, r.site_id(e)], quat[:, r.site_id(e)]] for e in ("left_hand", "right_hand")}

    # -- helpers ----------------------------------------------------------------------------
    def _world(self):
        """The props of every env as collision boxes (their box geoms; other shapes by their boxes)."""
        from hmg_warp.collision import World

        m, env = self.env.mjm, self.env
        nrb = env.robot.model.nbody
        geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] >= nrb and m.geom_contype[g]]
        gx = env.sim.d.geom_xpos.numpy()[:, geoms]
        quat = mats_to_quat(env.sim.d.geom_xmat.numpy()[:, geoms])
        import mujoco

        half = np.array([m.geom_size[g] if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_BOX)
                         else np.full(3, m.geom_rbound[g] * 0.75) for g in geoms])
        N = env.num_envs
        return World.make(N, boxes=(gx, quat.reshape(N, len(geoms), 4), np.broadcast_to(half, gx.shape)),
                          device=self.wdev)

    def _base_pose(self) -> torch.Tensor:
        q = self.env.qpos
        m = self.env.mjm
        a = [int(m.joint(n).qposadr[0]) for n in ("base_x", "base_y", "base_yaw", "base_z")]
        return q[:, a]

    def _apply(self, upper, hands, cmd):
        ctrl = wp.to_torch(self.env.sim.d.ctrl)
        ctrl[:, self.upper_act_t] = self.arms.ctrl(upper.float())
        ctrl[:, self.hand_act_t] = hands.float()
        self.base.set_command(wp.from_torch(cmd.float().contiguous()))
        self.env.sim.step()

    # -- one batch --------------------------------------------------------------------------
    def run_batch(self, rng: np.random.Generator) -> tuple[list[Demo], dict]:
        cfg, env, src, dev = self.cfg, self.env, self.src, self.dev
        from hmg_warp.planning import (BasePathFollower, BasePlanCfg, FollowerCfg, PlanCfg, plan_base_path,
                                       plan_joint_motion)

        N = env.num_envs
        env.reset()
        self.base.reset_from_state()
        ok = torch.ones(N, dtype=torch.bool, device=dev)
        rec = _Recorder(self, N)
        upper = env.qpos[:, self.upper_qadr_t].clone()
        hands = torch.full((N, 2), 0.02, device=dev)
        hold = torch.tensor([0.0, 0.0, 0.0, STAND_HEIGHT_M], device=dev).expand(N, 4)
        stats = {}
        for (start, end, frame, eefs) in self.layers:
            env.sim.kinematics()
            s_f = torch.cat([env.object_pos(frame), env.object_quat(frame)], 1)
            s0_f = torch.as_tensor(src.objects[frame][start], dtype=torch.float32, device=dev).expand(N, 7)
            # 2. locomotion to the moved base pose.
            b0 = src.base_pose[start]
            base0 = torch.tensor([b0[0], b0[1], 0.0, np.cos(b0[2] / 2), 0, 0, np.sin(b0[2] / 2)],
                                 dtype=torch.float32, device=dev).expand(N, 7)
            bg = transform_poses(s_f, s0_f, base0)
            w, x, y, z = bg[:, 3:].unbind(-1)
            goal = torch.stack([bg[:, 0], bg[:, 1], torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)),
                                torch.full_like(w, float(b0[3]))], 1)
            world = self._world()
            path = plan_base_path(self._base_pose().cpu().numpy(), goal.cpu().numpy(), world,
                                  BasePlanCfg(num_samples=cfg.base_samples, seed=int(rng.integers(1 << 30))),
                                  collision=self.col, posture=env.robot.stand_qpos())
            ok &= torch.as_tensor(path.success, device=dev)
            follower = BasePathFollower(path, FollowerCfg(tol_pos_m=0.02, tol_yaw_rad=0.03), device=self.wdev)
            for _ in range(int(cfg.max_walk_s * CONTROL_HZ)):
                cmd, done = follower.command(self._base_pose().contiguous())
                done = done.bool() if done.dtype != torch.bool else done
                if bool(done.all()):
                    break
                rec.step(upper, hands, cmd)
                self._apply(upper, hands, cmd)
            ok &= done
            for _ in range(int(cfg.settle_s * CONTROL_HZ)):
                rec.step(upper, hands, hold)
                self._apply(upper, hands, hold)
            # 3. arm motion to the first targets.
            targets_all = {e: transform_poses(s_f, s0_f, torch.as_tensor(src.eef[e][start:end],
                                                                           dtype=torch.float32, device=dev)
                                              .expand(N, end - start, 7)) for e in eefs}
            q_now = env.qpos[:, : env.robot.nq].clone()
            q_cmd = q_now.clone()
            q_cmd[:, self.upper_qadr_t] = upper
            sol = self.ik.solve(q_cmd.cpu().numpy(), {e: {"pose": targets_all[e][:, 0].cpu().numpy().astype(np.float64),
                                                          "rot_weight": 0.0} for e in eefs},
                                free=cfg.track_groups, world=world, env=np.arange(N))
            ok &= torch.as_tensor(sol.success, device=dev)
            q_goal = q_cmd.cpu().numpy().copy()
            q_goal[:, self.upper_qadr] = sol.q[:, self.upper_qadr]
            plan = plan_joint_motion(q_cmd.cpu().numpy(), q_goal, ("arms", "waist"), world,
                                     PlanCfg(num_samples=cfg.arm_samples, seed=int(rng.integers(1 << 30))),
                                     collision=self.col, env=np.arange(N))
            ok &= torch.as_tensor(plan.success, device=dev)
            traj = torch.as_tensor(plan.traj[:, :, self.upper_qadr], dtype=torch.float32, device=dev)
            lengths = torch.as_tensor(plan.length, device=dev).clamp(min=1)
            hands = torch.as_tensor(src.hands[start], dtype=torch.float32, device=dev).expand(N, 2).clone()
            for k in range(int(plan.length.max())):
                idx = torch.minimum(torch.full_like(lengths, k), lengths - 1)
                upper = traj[torch.arange(N, device=dev), idx]
                rec.step(upper, hands, hold)
                self._apply(upper, hands, hold)
            # 4. skill adaptation, step by step.
            q_track = q_cmd.clone()
            q_track[:, self.upper_qadr_t] = upper
            corr = {e: torch.zeros(N, 3, device=dev) for e in eefs}
            sites = {e: env.robot.site_id(e) for e in eefs}
            site_xpos = wp.to_torch(env.sim.d.site_xpos)
            for t in range(end - start):
                # Track the achieved source hand path; an integral term on the position error
                # makes up for the PD arms' sag (what the operator did by eye).
                tg = {}
                for e in eefs:
                    want = targets_all[e][:, t]
                    err = want[:, :3] - site_xpos[:, sites[e]]
                    corr[e] = (corr[e] + cfg.correction_gain * err).clamp(-cfg.correction_max_m, cfg.correction_max_m)
                    tg[e] = torch.cat([want[:, :3] + corr[e], want[:, 3:]], 1).contiguous()
                q_track, _, _ = self.ik.track(q_track.contiguous(), tg, free=cfg.track_groups)
                upper = q_track[:, self.upper_qadr_t]
                hands = torch.as_tensor(src.hands[start + t], dtype=torch.float32, device=dev).expand(N, 2)
                cmd = torch.as_tensor(src.base_command[start + t], dtype=torch.float32, device=dev).expand(N, 4)
                noisy = upper + cfg.action_noise_rad * torch.randn_like(upper) if cfg.action_noise_rad else upper
                rec.step(upper, hands, cmd)
                self._apply(noisy, hands, cmd)
            stats[f"layer_{start}"] = {"base_plan": float(path.success.mean()), "ik": float(sol.success.mean()),
                                       "arm_plan": float(plan.success.mean())}
        for _ in range(int(cfg.settle_s * CONTROL_HZ)):
            rec.step(upper, hands, hold)
            self._apply(upper, hands, hold)
        env.sim.kinematics()
        success = env.success() & ok
        stats["success"] = float(success.float().mean())
        return rec.demos(success.cpu().numpy()), stats


class _Recorder:
    """Per-step observations and (noise-free) actions of every env, kept on the host."""

    def __init__(self, gen: Generator, N: int):
        self.g, self.N = gen, N
        env = gen.env
        self.init_qpos = env.sim.d.qpos.numpy().astype(np.float64).copy()
        m = env.mjm
        self.init_mocap = (env.sim.d.mocap_pos.numpy().copy(), env.sim.d.mocap_quat.numpy().copy()) if m.nmocap \
            else (None, None)
        self.rows = {k: [] for k in ("joint_pos", "joint_vel", "base_pose", "left_hand", "right_hand", "upper_body",
                                     "base_command", "hands")}
        self.objects = {p.name: [] for p in env.task.placements}
        self.sites = [env.robot.site_id(s) for s in ("left_hand", "right_hand")]

    def step(self, upper, hands, cmd):
        g, env = self.g, self.g.env
        d = env.sim.d
        qpos, qvel = env.qpos, env.qvel
        self.rows["joint_pos"].append(qpos[:, g.upper_qadr_t].cpu().numpy())
        self.rows["joint_vel"].append(qvel[:, g.upper_dof_t].cpu().numpy())
        self.rows["base_pose"].append(g._base_pose().cpu().numpy())
        xpos = d.site_xpos.numpy()
        xmat = d.site_xmat.numpy()
        for k, s in enumerate(("left_hand", "right_hand")):
            self.rows[s].append(np.concatenate([xpos[:, self.sites[k]], mats_to_quat(xmat[:, self.sites[k]])], 1))
        for name in self.objects:
            self.objects[name].append(torch.cat([env.object_pos(name), env.object_quat(name)], 1).cpu().numpy())
        self.rows["upper_body"].append(upper.cpu().numpy())
        self.rows["base_command"].append(cmd.cpu().numpy())
        self.rows["hands"].append(hands.cpu().numpy())

    def demos(self, success: np.ndarray) -> list[Demo]:
        R = {k: np.stack(v, 1).astype(np.float64) for k, v in self.rows.items()}
        O = {k: np.stack(v, 1).astype(np.float64) for k, v in self.objects.items()}
        T = R["joint_pos"].shape[1]
        g = self.g
        out = []
        for e in np.nonzero(success)[0]:  # host-side packing of finished episodes
            out.append(Demo(task=g.src.task, embodiment="floating", time=np.arange(T) / CONTROL_HZ,
                            init_qpos=self.init_qpos[e], joint_pos=R["joint_pos"][e], joint_vel=R["joint_vel"][e],
                            base_pose=R["base_pose"][e],
                            eef={"left_hand": R["left_hand"][e], "right_hand": R["right_hand"][e]},
                            objects={k: v[e] for k, v in O.items()}, upper_body=R["upper_body"][e],
                            base_command=R["base_command"][e], hands=R["hands"][e],
                            init_mocap_pos=None if self.init_mocap[0] is None else self.init_mocap[0][e],
                            init_mocap_quat=None if self.init_mocap[1] is None else self.init_mocap[1][e],
                            control_hz=CONTROL_HZ))
        return out


def generate(cfg: GenerateCfg) -> dict:
    wp.config.log_level = wp.LOG_WARNING
    gen = Generator(cfg)
    rng = np.random.default_rng(cfg.seed)
    want = cfg.num_episodes or 0
    kept: list[Demo] = []
    report = {"batches": [], "attempts": 0}
    t0 = time.time()
    for b in range(cfg.max_batches):
        demos, stats = gen.run_batch(rng)
        kept += demos
        report["attempts"] += cfg.num_envs
        report["batches"].append(stats)
        print(f"batch {b}: {len(demos)}/{cfg.num_envs} successful ({stats}), {len(kept)} kept, "
              f"{time.time() - t0:.0f}s", flush=True)
        if len(kept) >= want:
            break
    if kept:
        out = pathlib.Path(cfg.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        save(out, kept)
    report["kept"] = len(kept)
    report["success_rate"] = len(kept) / max(report["attempts"], 1)
    report["seconds"] = time.time() - t0
    return report


def main(argv=None):
    import tyro

    rep = generate(tyro.cli(GenerateCfg, args=argv))
    print(f"kept {rep['kept']} of {rep['attempts']} ({100 * rep['success_rate']:.0f}%) in {rep['seconds']:.0f}s")


if __name__ == "__main__":
    main()
