"""Benchmark: mujoco-warp stepping of the G1 scenes through hmg_warp.sim (CUDA graphs).

    python bench/sim_step.py [--nworld 4096] [--substeps 10] [--launches 20] [--out r.json]

Reports env-steps/s for the legged G1 (stand keyframe under PD; it sags and starts to fall
within ~1 s without a policy) and the floating G1 (base servo tracking a command), and
plain MuJoCo on one CPU core for the same model as the baseline of the ratio.
"""

from __future__ import annotations

import argparse
import json
import time

import mujoco
import numpy as np
import warp as wp


def bench(embodiment, nworld, substeps, launches, device, cone=None, iterations=None):
    from hmg_warp.control import FloatingBaseController
    from hmg_warp.robot import G1
    from hmg_warp.scene import g1_scene
    from hmg_warp.sim import Sim, SimCfg

    robot = G1(embodiment)
    mjm = g1_scene(robot)
    if cone is not None:  # solver variants, for the ratio against the shipped settings
        mjm.opt.cone = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}[cone]
    if iterations is not None:
        mjm.opt.iterations = iterations
    sim = Sim(mjm, SimCfg(nworld=nworld, device=device, substeps=substeps))
    sim.reset()
    if embodiment == "floating":
        ctl = FloatingBaseController(robot, sim)
        ctl.reset_from_state()
        ctl.set_command(np.array([0.5, 0.0, 0.3, 0.7]))
    sim.step()  # capture
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(launches):
        sim.step()
    wp.synchronize_device(device)
    dt = time.perf_counter() - t0
    rate = nworld * substeps * launches / dt
    finite = bool(np.isfinite(sim.qpos.numpy()).all())
    ncon = sim.contact_count() / nworld

    d = mujoco.MjData(mjm)
    mujoco.mj_resetDataKeyframe(mjm, d, mjm.key("stand").id)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(mjm, d)
    cpu_rate = n / (time.perf_counter() - t0)
    return dict(embodiment=embodiment, nworld=nworld, substeps=substeps, steps=substeps * (launches + 1),
                env_steps_per_s=rate, cpu_mujoco_steps_per_s=cpu_rate, ratio_vs_one_core=rate / cpu_rate,
                finite=finite, contacts_per_world=ncon, solver_iterations=int(mjm.opt.iterations),
                cone="elliptic" if mjm.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC else "pyramidal")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--nworld", type=int, default=4096)
    ap.add_argument("--substeps", type=int, default=10)
    ap.add_argument("--launches", type=int, default=20)
    ap.add_argument("--device", default=None)
    ap.add_argument("--variants", action="store_true", help="also pyramidal cones, 10 iterations")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING  # no banner, no module-load lines
    wp.init()
    device = wp.get_device(args.device)
    rows = [bench(e, args.nworld, args.substeps, args.launches, device) for e in ("legged", "floating")]
    if args.variants:
        # The DESIGN.md figure (2.55M at 4096 on an H100) used pyramidal cones, 10 iterations.
        rows.append(bench("legged", args.nworld, args.substeps, args.launches, device, "pyramidal", 10))
        rows[-1]["embodiment"] = "legged/pyr10"
    print(f"mujoco-warp G1 scene stepping on {device.name} ({device}), CUDA graph of {args.substeps} steps")
    print(f"{'embodiment':<14}{'nworld':>8}{'env-steps/s':>14}{'1-core MuJoCo':>15}{'ratio':>8}{'contacts/world':>16}{'finite':>8}")
    for r in rows:
        print(f"{r['embodiment']:<14}{r['nworld']:>8}{r['env_steps_per_s']:>14,.0f}{r['cpu_mujoco_steps_per_s']:>15,.0f}"
              f"{r['ratio_vs_one_core']:>8.0f}{r['contacts_per_world']:>16.1f}{str(r['finite']):>8}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": str(device), "device_name": device.name, "rows": rows,
                       "command": f"python bench/sim_step.py --nworld {args.nworld} --substeps {args.substeps} "
                                  f"--launches {args.launches}"}, f, indent=2)


if __name__ == "__main__":
    main()
