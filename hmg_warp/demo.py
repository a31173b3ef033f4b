"""The most complete pipeline available so far: G1 scenes stepped by mujoco-warp.

    python -m hmg_warp.demo --num-envs 4            # CPU-sized default
    python -m hmg_warp.demo --num-envs 4096 --steps 500 --device cuda:0

Builds the legged and the floating G1 on a floor, steps ``num_envs`` worlds of each with
mujoco-warp, drives the floating base by random [vx, vy, yaw_rate, z] commands, checks
Warp FK against the simulator's own site poses, and prints what it did.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import tyro
import warp as wp


@dataclass
class DemoCfg:
    num_envs: int = 4
    """Parallel worlds per embodiment."""
    steps: int = 200
    """Physics steps (dt 5 ms) per embodiment."""
    device: str | None = None
    """Warp device (default: CUDA if present, else cpu)."""
    seed: int = 0


def _line(name: str, value: str):
    print(f"  {name:<34} {value}")


def run(cfg: DemoCfg) -> dict:
    from hmg_warp.control import FloatingBaseController
    from hmg_warp.kinematics import Kinematics
    from hmg_warp.robot import G1
    from hmg_warp.scene import g1_scene
    from hmg_warp.sim import Sim, SimCfg

    if cfg.num_envs < 1 or cfg.steps < 1:
        raise SystemExit("--num-envs and --steps must be >= 1")
    wp.config.log_level = wp.LOG_WARNING  # no banner, no module-load lines
    wp.init()
    device = wp.get_device(cfg.device)
    rng = np.random.default_rng(cfg.seed)
    report = {}
    print(f"hmg_warp demo: {cfg.num_envs} worlds x {cfg.steps} steps per embodiment on {device}")
    for emb in ("legged", "floating"):
        t0 = time.perf_counter()
        robot = G1(emb)
        mjm = g1_scene(robot)
        sim = Sim(mjm, SimCfg(nworld=cfg.num_envs, device=str(device), substeps=1))
        q0 = np.tile(mjm.key("stand").qpos, (cfg.num_envs, 1))
        # Perturb the upper body a little so that the worlds differ.
        for g in ("waist", "left_arm", "right_arm"):
            q0[:, robot.group_qpos[g]] += rng.normal(0.0, 0.05, (cfg.num_envs, len(robot.group_qpos[g])))
        sim.reset(qpos=q0)
        ctl = None
        if emb == "floating":
            ctl = FloatingBaseController(robot, sim)
            ctl.reset_from_state()
            cmd = np.stack([rng.uniform(-0.6, 1.0, cfg.num_envs), rng.uniform(-0.4, 0.4, cfg.num_envs),
                            rng.uniform(-1.0, 1.0, cfg.num_envs), rng.uniform(0.55, 0.76, cfg.num_envs)], 1)
            ctl.set_command(cmd)
        build_s = time.perf_counter() - t0
        sim.step()  # compile / capture outside the timed loop
        wp.synchronize_device(device)
        t1 = time.perf_counter()
        for _ in range(cfg.steps - 1):
            sim.step()
        wp.synchronize_device(device)
        step_s = time.perf_counter() - t1
        qpos = sim.qpos.numpy()
        finite = np.isfinite(qpos).all(axis=1)

        # Warp FK of the simulated state against mujoco-warp's own site poses.
        sim.kinematics()
        kin = Kinematics(robot.model, device)
        robot_q = wp.array(qpos[:, :robot.nq].astype(np.float32), dtype=float, device=device)
        buf = kin.buffers(cfg.num_envs)
        kin.launch_fk(robot_q, buf)
        hand = [robot.site_id(s) for s in ("left_hand", "right_hand")]
        sim_sites = sim.d.site_xpos.numpy()[:, [mjm.site(robot.model.site(i).name).id for i in hand]]
        fk_err = float(np.nanmax(np.abs(buf.site_pos.numpy()[:, hand] - sim_sites)))

        rate = cfg.num_envs * max(cfg.steps - 1, 1) / max(step_s, 1e-9)
        print(f"\n[{emb}] nq={mjm.nq} nv={mjm.nv} nu={mjm.nu} bodies={mjm.nbody} "
              f"(built in {build_s:.1f} s)")
        _line("simulated", f"{cfg.steps * sim.dt_s:.2f} s in each of {cfg.num_envs} worlds")
        _line("env-steps/s (after first step)", f"{rate:,.0f}")
        _line("worlds with finite state", f"{int(finite.sum())}/{cfg.num_envs}")
        _line("contacts now (all worlds)", f"{sim.contact_count()}")
        _line("|FK(Warp) - mujoco-warp| hands", f"{fk_err:.2e} m")
        if emb == "legged":
            z = qpos[:, 2]
            _line("pelvis height min/mean/max", f"{z.min():.3f} / {z.mean():.3f} / {z.max():.3f} m")
            _line("note", "PD hold of the stand pose only; walking is the leg policy's job")
            report[emb] = dict(rate=rate, finite=int(finite.sum()), fk_err=fk_err, z_mean=float(z.mean()))
        else:
            pose, tgt = ctl.base_pose(), ctl.target.numpy()
            dpos = np.abs(pose[:, :3] - tgt[:, :3]).max()
            dyaw = np.abs(pose[:, 3] - tgt[:, 3]).max()
            _line("base tracking error (max)", f"{dpos * 100:.2f} cm, {dyaw:.4f} rad")
            _line("distance travelled (mean)", f"{np.linalg.norm(pose[:, :2], axis=1).mean():.2f} m")
            report[emb] = dict(rate=rate, finite=int(finite.sum()), fk_err=fk_err,
                               track_pos_m=float(dpos), track_yaw_rad=float(dyaw))
    print("\nnext: generate demonstrations, e.g. python -m hmg_warp.generate --task push_button --num-envs 8 "
          "--num-demos 8 --out data/push_button (see the README)")
    return report


def main():
    run(tyro.cli(DemoCfg))


if __name__ == "__main__":
    main()
