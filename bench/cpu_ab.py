"""Small same-problem timings for A/B comparisons between two checkouts (run one, check out the
other, run again): the arm planner on bench/planning.py's table problems, bench/ik.py's
collision problems, and one generator task. Used for this project's CPU figures.

    python bench/cpu_ab.py arm [--batch 64] [--samples 32] [--refine-fraction F] [--retry-samples N] [--straight-only]  # min of 3
    python bench/cpu_ab.py ik [--batch 128] [--save q.npy]       # compare --save files across checkouts
    python bench/cpu_ab.py generate [--task drill_lift_obstacle]  # 2 envs x 2 batches, floating
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import warp as wp


def arm(a, dev):
    from planning import table_scene

    from hmg_warp.collision import SphereCollision, World
    from hmg_warp.planning import PlanCfg, plan_joint_motion
    from hmg_warp.robot import G1
    from hmg_warp.spheres import robot_spheres

    rng = np.random.default_rng(0)
    robot = G1("floating")
    col = SphereCollision(robot, robot_spheres(robot, device=dev), device=dev)
    B = a.batch
    table = World.make(1, boxes=table_scene(rng), planes=World.floor(), device=dev)
    la = robot.group_qpos["left_arm"]
    lo, hi = robot.joint_limits()
    cand = np.tile(robot.stand_qpos(), (8 * B, 1))
    cand[:, la] = rng.uniform(lo[la], hi[la], (8 * B, la.size))
    pool = cand[col.query(cand.astype(np.float32), table).min_distance >= 0.0]
    qs, qg = pool[rng.integers(0, len(pool), B)], pool[rng.integers(0, len(pool), B)]
    for sf in (True, False)[:1 if a.straight_only else 2]:
        cfg = PlanCfg(num_samples=a.samples, num_waypoints=32, substeps=1, straight_first=sf,
                      retry_samples=a.retry_samples)
        if a.refine_fraction:
            cfg = replace(cfg, refine_fraction=a.refine_fraction)
        plan_joint_motion(qs, qg, "left_arm", table, cfg, collision=col)  # warm-up
        ts = []
        for _ in range(3):
            t = time.perf_counter()
            r = plan_joint_motion(qs, qg, "left_arm", table, cfg, collision=col)
            ts.append(time.perf_counter() - t)
        print(f"straight_first={sf} batch {B} x {a.samples}: min {min(ts) * 1e3:.0f} ms "
              f"(of {[round(x * 1e3) for x in ts]}), success {r.success.mean():.3f}, "
              f"mean clearance of solved {r.min_distance[r.success].mean():.4f} m, "
              f"mean cost {r.cost[r.success].mean():.4f}, mean duration {r.duration_s[r.success].mean():.3f} s")


def ik(a, dev):
    from ik import FEET, collision_problems, problems

    from hmg_warp.collision import SphereCollision
    from hmg_warp.ik import IKCfg, WholeBodyIK
    from hmg_warp.robot import G1
    from hmg_warp.spheres import robot_spheres

    robot, B = G1("legged"), a.batch
    ik0 = WholeBodyIK(robot, IKCfg(num_seeds=8), device=dev)
    rng = np.random.default_rng(0)
    q0, _, up, x = problems(robot, ik0, B, rng)
    col = SphereCollision(robot, robot_spheres(robot, device=dev), device=dev)
    ikc = WholeBodyIK(robot, IKCfg(num_seeds=8), device=dev, collision=col)
    world, goal, targets = collision_problems(robot, ik0, q0, up, x, rng, dev)
    ikc.solve(q0[:4], {k: v[:4] for k, v in targets.items()}, world=world, touch_bodies=FEET)  # compile
    t = time.perf_counter()
    r = ikc.solve(q0, targets, world=world, touch_bodies=FEET)
    dt = time.perf_counter() - t
    with col.shrink_in_collision(q0[:1], world, FEET):
        feasible = col.query(goal, world).min_distance >= 0
    print(f"IK with collisions, {B} x 8 seeds: {dt:.2f} s, success of the {feasible.sum()} feasible "
          f"{r.success[feasible].mean():.3f}, overall {int(r.success.sum())}/{B}")
    if a.save:
        np.save(a.save, r.q)


def generate(a, dev):
    from hmg_warp.generate import GenerateCfg, Generator

    gen = Generator(GenerateCfg(task=a.task, num_envs=2, episodes_per_env=1, device=str(dev)))
    tot, ok, n = {}, 0, 0
    for k in (0, 1):
        b = gen.run_batch(np.random.default_rng(k))
        ok, n = ok + int(b.success.sum()), n + len(b.success)
        for key, v in b.timing.items():
            tot[key] = tot.get(key, 0.0) + v
    print(a.task, f"{ok}/{n}", {k: round(v, 1) for k, v in sorted(tot.items(), key=lambda kv: -kv[1])})


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=("arm", "ik", "generate"))
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--refine-fraction", type=float, default=0, help="arm: PlanCfg.refine_fraction (0: its default)")
    ap.add_argument("--retry-samples", type=int, default=0, help="arm: PlanCfg.retry_samples")
    ap.add_argument("--straight-only", action="store_true", help="arm: only the straight_first=True timing")
    ap.add_argument("--task", default="drill_lift_obstacle")
    ap.add_argument("--save", default=None)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    a.batch = a.batch or {"arm": 64, "ik": 128}.get(a.what, 0)
    wp.config.log_level = wp.LOG_WARNING
    {"arm": arm, "ik": ik, "generate": generate}[a.what](a, wp.get_device(a.device))


if __name__ == "__main__":
    main()
