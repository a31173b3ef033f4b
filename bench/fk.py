"""Benchmark: batched Warp FK of the G1 against mujoco.mj_kinematics in a loop on one core.

    python bench/fk.py [--batch 65536] [--device cuda:0] [--out results.json]

Target (issue 2): all bodies + sites of 65,536 configurations in <= 1 ms on an H100/H200,
and >= 20x faster than mj_kinematics on one CPU core, both measured in this run.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import mujoco
import numpy as np
import warp as wp
from _common import command_line, save_json, time_graph


def random_qpos(robot, n, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = robot.joint_limits()
    q = np.tile(robot.model.qpos0, (n, 1))
    lim = np.isfinite(lo)
    q[:, lim] = rng.uniform(lo[lim], hi[lim], size=(n, int(lim.sum())))
    quat = rng.normal(size=(n, 4))
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return q


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=65536)
    ap.add_argument("--device", default=None)
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--cpu-configs", type=int, default=20000)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    from hmg_warp.kinematics import Kinematics
    from hmg_warp.robot import G1

    wp.config.log_level = wp.LOG_WARNING  # no banner, no module-load lines
    wp.init()
    device = wp.get_device(args.device)
    robot = G1("legged")
    m = robot.model
    q = random_qpos(robot, args.batch)
    kin = Kinematics(robot, device)
    qw = wp.array(q.astype(np.float32), dtype=float, device=device)
    buf = kin.buffers(args.batch)
    ee = kin.site_index(["left_hand", "right_hand", "left_foot", "right_foot"])
    ee_w = wp.array(ee, dtype=int, device=device)
    jacp = wp.zeros((args.batch, len(ee), 3, m.nv), dtype=float, device=device)
    jacr = wp.zeros_like(jacp)

    fk_s = time_graph(lambda: kin.launch_fk(qw, buf), device, args.reps)
    fkj_s = time_graph(lambda: (kin.launch_fk(qw, buf), kin.launch_jacobians(buf, ee_w, jacp, jacr)),
                       device, max(args.reps // 4, 10))

    # Baseline: plain MuJoCo, one thread, one configuration at a time.
    d = mujoco.MjData(m)
    n_cpu = min(args.cpu_configs, args.batch)
    t0 = time.perf_counter()
    for i in range(n_cpu):
        d.qpos[:] = q[i]
        mujoco.mj_kinematics(m, d)
    cpu_per = (time.perf_counter() - t0) / n_cpu
    cpu_batch_s = cpu_per * args.batch

    # Correctness spot check against the last MuJoCo result.
    err = float(np.abs(buf.body_pos.numpy()[n_cpu - 1] - d.xpos).max())

    res = {
        "device": str(device), "device_name": device.name, "batch": args.batch,
        "nbody": m.nbody, "nsite": m.nsite, "nv": m.nv,
        "warp_fk_ms": fk_s * 1e3, "warp_fk_plus_jac4_ms": fkj_s * 1e3,
        "cpu_mj_kinematics_us_per_config": cpu_per * 1e6,
        "cpu_mj_kinematics_batch_ms": cpu_batch_s * 1e3,
        "speedup_vs_one_core": cpu_batch_s / fk_s, "check_max_abs_err_m": err,
        "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
        "command": command_line("fk.py", args, skip=("out",)),
    }
    print(f"G1 FK, {args.batch} configurations, {m.nbody} bodies + {m.nsite} sites, on {device.name} ({device})")
    print(f"{'what':<44}{'time':>12}")
    print(f"{'Warp FK (bodies + sites), CUDA graph':<44}{fk_s * 1e3:>10.3f} ms")
    print(f"{'Warp FK + 4 site Jacobians (3x6 x nv)':<44}{fkj_s * 1e3:>10.3f} ms")
    print(f"{'mujoco.mj_kinematics loop, 1 core (scaled)':<44}{cpu_batch_s * 1e3:>10.1f} ms"
          f"   ({cpu_per * 1e6:.2f} us/config over {n_cpu})")
    print(f"{'speed-up vs one core':<44}{cpu_batch_s / fk_s:>10.0f} x")
    print(f"target: <= 1 ms -> {'PASS' if fk_s <= 1e-3 else 'FAIL'}; >= 20x -> "
          f"{'PASS' if cpu_batch_s / fk_s >= 20 else 'FAIL'}; spot check err {err:.1e} m")
    save_json(res, args.out)


if __name__ == "__main__":
    main()
