"""Benchmark: batched arm and base planning (issue 6), with the straight-line baseline in the same run.

    python bench/planning.py [--batch 4096] [--samples 256] [--waypoints 32] [--no-straight-first]
                             [--arm-retry-samples 256] [--base-step-m 0.05] [--no-base-route]
                             [--base-lean-samples 16 64] [--out results.json]

Arm: left-arm motions of the floating G1 between random in-limit configurations whose ends are
collision-free, in front of a table with 19 boxes on it (20 objects). Base: random start/goal
poses in a 6 m x 6 m room with 10 box obstacles, whole-body spheres in the standing posture.
Rows: wall time per call (after a warm-up call of the same shape, host work included) and
success rates of the planner and of the straight line (the DexMimicGen+ behaviour); the base
planner's route alone (route_only: one candidate along each problem's shortest route around the
obstacles' footprints, BasePlanCfg.route), with fewer samples (base_samples_N) and sampling
around the straight line as before routes (base_no_route); arm_retry:
the planner again with the rows it left without a path sampled once more; kernel_profile (CUDA):
the GPU time per kernel of the arm and base planners' warm-up calls; arm_one_pass: the arm
planner again with every point checked in one pass (PlanCfg.coarse_stride 0), the A/B of the
two-pass checks.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import warp as wp
from _common import save_json, timed


def table_scene(rng):
    pos = [[0.65, 0.0, 0.35]]
    half = [[0.3, 0.6, 0.35]]
    for _ in range(19):
        pos.append([rng.uniform(0.4, 0.9), rng.uniform(-0.5, 0.5), 0.75])
        half.append(rng.uniform(0.02, 0.06, 3))
    return np.array(pos), np.tile([1.0, 0, 0, 0], (20, 1)), np.array(half)


def room_scene(rng):
    pos = np.c_[rng.uniform(-2.5, 2.5, 10), rng.uniform(-2.5, 2.5, 10), np.full(10, 0.5)]
    half = np.c_[rng.uniform(0.1, 0.4, 10), rng.uniform(0.1, 0.4, 10), np.full(10, 0.5)]
    return pos, np.tile([1.0, 0, 0, 0], (10, 1)), half


def main():
    from hmg_warp.planning import BasePlanCfg, PlanCfg, plan_base_path, plan_joint_motion, refine_samples

    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--waypoints", type=int, default=32)
    ap.add_argument("--device", default=None)
    ap.add_argument("--straight-first", action=argparse.BooleanOptionalAction, default=True,
                    help="sample only where the straight line collides (--no-straight-first: every problem)")
    ap.add_argument("--base-step-m", type=float, default=0.05,
                    help="also plan the base problems checked this finely (0 = skip that row)")
    ap.add_argument("--arm-retry-samples", type=int, default=256,
                    help="also plan the arm with PlanCfg.retry_samples (0 = skip that row)")
    ap.add_argument("--base-refine-fraction", type=float, default=BasePlanCfg.refine_fraction)
    ap.add_argument("--base-retry-samples", type=int, default=BasePlanCfg.retry_samples)
    ap.add_argument("--base-route", action=argparse.BooleanOptionalAction, default=BasePlanCfg.route,
                    help="base paths around the shortest route (--no-base-route: around the straight line)")
    ap.add_argument("--base-lean-samples", type=int, nargs="*", default=[16, 64],
                    help="also plan the base with these num_samples (rows base_samples_N)")
    ap.add_argument("--coarse-stride", type=int, default=PlanCfg.coarse_stride,
                    help="two-pass checks of the sampled candidates, both planners (0: one pass)")
    ap.add_argument("--one-pass-baseline", action=argparse.BooleanOptionalAction, default=True,
                    help="also plan the arm with coarse_stride 0 (the two-pass A/B, last)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    from hmg_warp.collision import SphereCollision, World
    from hmg_warp.robot import G1
    from hmg_warp.spheres import robot_spheres

    dev = wp.get_device(a.device)
    rng = np.random.default_rng(0)
    robot = G1("floating")
    col = SphereCollision(robot, robot_spheres(robot, device=dev), device=dev)
    B = a.batch
    rows = {"device": dev.name if dev.is_cuda else "cpu", "batch": B, "samples": a.samples, "waypoints": a.waypoints,
            "straight_first": a.straight_first}

    # -- arm ---------------------------------------------------------------------------------
    table = World.make(1, boxes=table_scene(rng), planes=World.floor(), device=dev)
    la = robot.group_qpos["left_arm"]
    lo, hi = robot.joint_limits()
    cand = np.tile(robot.stand_qpos(), (8 * B, 1))
    cand[:, la] = rng.uniform(lo[la], hi[la], (8 * B, la.size))
    free = col.query(cand.astype(np.float32), table).min_distance >= 0.0
    pool = cand[free]
    if len(pool) < 2:
        raise SystemExit("no collision-free arm configurations sampled")
    qs = pool[rng.integers(0, len(pool), B)]
    qg = pool[rng.integers(0, len(pool), B)]
    cfg = PlanCfg(num_samples=a.samples, num_waypoints=a.waypoints, substeps=1, straight_first=a.straight_first,
                  coarse_stride=a.coarse_stride)
    line = PlanCfg(num_samples=1, num_waypoints=a.waypoints, substeps=1, refine_rounds=0)
    prof = rows["kernel_profile"] = {}
    res, t = timed(lambda: plan_joint_motion(qs, qg, "left_arm", table, cfg, collision=col), dev, prof, "arm")
    res0, t0 = timed(lambda: plan_joint_motion(qs, qg, "left_arm", table, line, collision=col), dev)
    # straight_first samples only the rows whose straight line collides (reason 3)
    sampled = int((res0.reason == 3).sum()) if a.straight_first else B
    kr = refine_samples(cfg)
    rows["arm"] = {"coarse_stride": a.coarse_stride, "planner_ms": 1e3 * t,
                   "planner_success": float(res.success.mean()),
                   "straight_ms": 1e3 * t0, "straight_success": float(res0.success.mean()),
                   "refine_samples": kr, "rows_sampled": sampled,
                   "configs_checked": a.waypoints * (B * a.straight_first + sampled * (a.samples + cfg.refine_rounds * kr)),
                   "target_ms": 50.0, "target_success": 0.98}
    save_json(rows, a.out)  # written after each part: a call stopped by its timeout keeps what ran
    if a.arm_retry_samples > 0 and a.straight_first:  # the rows left without a path sampled again
        rcfg = replace(cfg, retry_samples=a.arm_retry_samples)
        rr, tr = timed(lambda: plan_joint_motion(qs, qg, "left_arm", table, rcfg, collision=col), dev)
        rows["arm_retry"] = {"retry_samples": a.arm_retry_samples, "rows_retried": int((res.reason == 3).sum()),
                             "planner_ms": 1e3 * tr, "planner_success": float(rr.success.mean()),
                             "target_ms": 50.0, "target_success": 0.98}
        save_json(rows, a.out)

    # -- base --------------------------------------------------------------------------------
    room = World.make(1, boxes=room_scene(rng), device=dev)
    post = robot.stand_qpos()
    st = np.c_[rng.uniform(-2.8, 2.8, (4 * B, 2)), rng.uniform(-np.pi, np.pi, 4 * B), np.full(4 * B, 0.76)]
    qpost = np.tile(post, (4 * B, 1))
    m = robot.model
    for i, n in enumerate(("base_x", "base_y", "base_yaw", "base_z")):
        qpost[:, m.joint(n).qposadr[0]] = st[:, i]
    ok = col.query(qpost.astype(np.float32), room).min_world >= 0.05
    pool = st[ok]
    bs = pool[rng.integers(0, len(pool), B)]
    bg = pool[rng.integers(0, len(pool), B)]
    bcfg = BasePlanCfg(num_samples=a.samples, num_waypoints=a.waypoints, straight_first=a.straight_first,
                       coarse_stride=a.coarse_stride,
                       refine_fraction=a.base_refine_fraction, retry_samples=a.base_retry_samples,
                       route=a.base_route)
    bline = BasePlanCfg(num_samples=1, num_waypoints=a.waypoints, refine_rounds=0, route=False)
    broute = replace(bline, route=True)
    r, tb = timed(lambda: plan_base_path(bs, bg, room, bcfg, collision=col, posture=post), dev, prof, "base")
    r0, tb0 = timed(lambda: plan_base_path(bs, bg, room, bline, collision=col, posture=post), dev)
    r1, tb1 = timed(lambda: plan_base_path(bs, bg, room, broute, collision=col, posture=post), dev, prof, "base_route")
    rows["base"] = {"coarse_stride": a.coarse_stride, "refine_fraction": bcfg.refine_fraction,
                    "retry_samples": bcfg.retry_samples, "route": bcfg.route,
                    "planner_ms": 1e3 * tb, "planner_success": float(r.success.mean()),
                    "rows_sampled": int((r1.reason == 3).sum()) if bcfg.route else None,
                    "straight_ms": 1e3 * tb0, "straight_success": float(r0.success.mean()),
                    "route_only_ms": 1e3 * tb1, "route_only_success": float(r1.success.mean()), "target_ms": 20.0}
    save_json(rows, a.out)
    for n in a.base_lean_samples:  # the same planner with fewer candidates where the route is not enough
        lcfg = replace(bcfg, num_samples=n)
        rl, tl = timed(lambda: plan_base_path(bs, bg, room, lcfg, collision=col, posture=post), dev)
        rows[f"base_samples_{n}"] = {"planner_ms": 1e3 * tl, "planner_success": float(rl.success.mean()),
                                     "target_ms": 20.0}
        save_json(rows, a.out)
    if bcfg.route:  # the planner as it was: sampling around the straight line
        ncfg = replace(bcfg, route=False)
        rn, tn = timed(lambda: plan_base_path(bs, bg, room, ncfg, collision=col, posture=post), dev)
        rows["base_no_route"] = {"planner_ms": 1e3 * tn, "planner_success": float(rn.success.mean())}
        save_json(rows, a.out)
    # The same problems checked every --base-step-m or closer (BasePlanCfg.max_step_m, as the
    # generator plans): most failures above are detours the 32 coarse points cannot certify
    # (the segment test needs a clearance of half the chord), not detours that collide.
    if a.base_step_m > 0:
        fcfg = replace(bcfg, max_step_m=a.base_step_m)
        fline = replace(bline, max_step_m=a.base_step_m)
        rf, tf = timed(lambda: plan_base_path(bs, bg, room, fcfg, collision=col, posture=post), dev)
        rf0, tf0 = timed(lambda: plan_base_path(bs, bg, room, fline, collision=col, posture=post), dev)
        rf1, tf1 = timed(lambda: plan_base_path(bs, bg, room, replace(fline, route=True), collision=col,
                                                posture=post), dev)
        rows["base_fine"] = {"max_step_m": a.base_step_m, "planner_ms": 1e3 * tf,
                             "planner_success": float(rf.success.mean()), "straight_ms": 1e3 * tf0,
                             "straight_success": float(rf0.success.mean()), "route_only_ms": 1e3 * tf1,
                             "route_only_success": float(rf1.success.mean()), "target_ms": 20.0}
        save_json(rows, a.out)
    if a.one_pass_baseline and a.coarse_stride > 1:  # the arm's two-pass checks against one pass
        ocfg = replace(cfg, coarse_stride=0)
        ro, to = timed(lambda: plan_joint_motion(qs, qg, "left_arm", table, ocfg, collision=col), dev)
        rows["arm_one_pass"] = {"coarse_stride": 0, "planner_ms": 1e3 * to, "planner_success": float(ro.success.mean()),
                                "two_pass_speedup": to / t}
    save_json(rows, a.out, show=True)


if __name__ == "__main__":
    main()
