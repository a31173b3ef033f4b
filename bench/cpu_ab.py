"""Small same-problem timings for A/B comparisons between two checkouts (run one, check out the
other, run again): the arm planner on bench/planning.py's table problems, bench/ik.py's
collision problems, and one generator task. Used for this project's CPU figures.

    python bench/cpu_ab.py arm [--batch 64] [--samples 32] [--refine-fraction F] [--retry-samples N] [--straight-only]  # min of 3
    python bench/cpu_ab.py arm_set [--batch 256] [--samples 64] [--set coarse_stride=0]  # 3 scenes x 2 seeds
    python bench/cpu_ab.py base_set [--batch 64] [--samples 64] [--set coarse_stride=0]  # 2 rooms
    python bench/cpu_ab.py ik [--batch 128] [--save q.npy]       # compare --save files across checkouts
    python bench/cpu_ab.py generate [--task drill_lift_obstacle]  # 2 envs x 2 batches, floating
    python bench/cpu_ab.py track_host [--batch 4]  # host work per ik.track call on the CUDA graph path
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import warp as wp


def _overrides(cls, pairs) -> dict:
    """--set NAME=VALUE pairs as fields of the dataclass ``cls`` (values typed as its defaults)."""
    out = {}
    for pair in pairs:
        name, _, value = pair.partition("=")
        if name not in cls.__dataclass_fields__:
            raise SystemExit(f"--set {pair}: {cls.__name__} has no field {name!r}")
        default = getattr(cls, name)
        if isinstance(default, bool):
            out[name] = value.lower() in ("1", "true", "yes")
        else:
            out[name] = float(value) if default is None else type(default)(value)
    return out


def _arm_problems(robot, col, B, scene, dev):
    """bench/planning.py's table scene ``scene`` and B left-arm problems between collision-free ends."""
    from planning import table_scene

    from hmg_warp.collision import World

    rng = np.random.default_rng(scene)
    table = World.make(1, boxes=table_scene(rng), planes=World.floor(), device=dev)
    la = robot.group_qpos["left_arm"]
    lo, hi = robot.joint_limits()
    cand = np.tile(robot.stand_qpos(), (8 * B, 1))
    cand[:, la] = rng.uniform(lo[la], hi[la], (8 * B, la.size))
    pool = cand[col.query(cand.astype(np.float32), table).min_distance >= 0.0]
    return table, pool[rng.integers(0, len(pool), B)], pool[rng.integers(0, len(pool), B)]


def arm(a, dev):
    from hmg_warp.collision import SphereCollision
    from hmg_warp.planning import PlanCfg, plan_joint_motion
    from hmg_warp.robot import G1
    from hmg_warp.spheres import robot_spheres

    robot = G1("floating")
    col = SphereCollision(robot, robot_spheres(robot, device=dev), device=dev)
    B = a.batch
    table, qs, qg = _arm_problems(robot, col, B, 0, dev)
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


def arm_set(a, dev):
    """The arm planner (straight_first, 32 waypoints, one substep) on B problems in each of
    three table scenes x two PlanCfg seeds: solved count, summed time of the second calls,
    mean path cost of the solved."""
    from hmg_warp.collision import SphereCollision
    from hmg_warp.planning import PlanCfg, plan_joint_motion
    from hmg_warp.robot import G1
    from hmg_warp.spheres import robot_spheres

    robot = G1("floating")
    col = SphereCollision(robot, robot_spheres(robot, device=dev), device=dev)
    B, extra = a.batch, _overrides(PlanCfg, a.set)
    solved, total, costs = 0, 0.0, []
    for scene in range(3):
        table, qs, qg = _arm_problems(robot, col, B, scene, dev)
        for seed in (0, 1):
            cfg = PlanCfg(num_samples=a.samples, num_waypoints=32, substeps=1, seed=seed, **extra)
            if scene == 0 and seed == 0:
                plan_joint_motion(qs, qg, "left_arm", table, cfg, collision=col)  # compile
            t = time.perf_counter()
            r = plan_joint_motion(qs, qg, "left_arm", table, cfg, collision=col)
            total += time.perf_counter() - t
            solved += int(r.success.sum())
            costs.append(r.cost[r.success])
    print(f"arm set {extra}, {B} x 3 scenes x 2 seeds, {a.samples} samples: {solved}/{6 * B} solved in "
          f"{total:.2f} s, mean cost {np.concatenate(costs).mean():.4f}")


def base_set(a, dev):
    """The base planner (32 waypoints) on B problems in each of bench/planning.py's rooms of
    rng 10 and 11: solved per room and the summed time of the calls after a compile call."""
    from planning import room_scene

    from hmg_warp.collision import SphereCollision, World
    from hmg_warp.planning import BasePlanCfg, plan_base_path
    from hmg_warp.robot import G1
    from hmg_warp.spheres import robot_spheres

    robot = G1("floating")
    col = SphereCollision(robot, robot_spheres(robot, device=dev), device=dev)
    B, extra = a.batch, _overrides(BasePlanCfg, a.set)
    post, m = robot.stand_qpos(), robot.model
    solved, total, costs = [], 0.0, []
    for scene in (10, 11):
        rng = np.random.default_rng(scene)
        room = World.make(1, boxes=room_scene(rng), device=dev)
        st = np.c_[rng.uniform(-2.8, 2.8, (4 * B, 2)), rng.uniform(-np.pi, np.pi, 4 * B), np.full(4 * B, 0.76)]
        q = np.tile(post, (4 * B, 1))
        for i, n in enumerate(("base_x", "base_y", "base_yaw", "base_z")):
            q[:, m.joint(n).qposadr[0]] = st[:, i]
        pool = st[col.query(q.astype(np.float32), room).min_world >= 0.05]
        bs, bg = pool[rng.integers(0, len(pool), B)], pool[rng.integers(0, len(pool), B)]
        cfg = BasePlanCfg(num_samples=a.samples, num_waypoints=32, **extra)
        if scene == 10:
            plan_base_path(bs, bg, room, cfg, collision=col, posture=post)  # compile
        t = time.perf_counter()
        r = plan_base_path(bs, bg, room, cfg, collision=col, posture=post)
        total += time.perf_counter() - t
        solved.append(int(r.success.sum()))
        costs.append(r.cost[r.success])
    print(f"base set {extra}, {B} x 2 rooms, {a.samples} samples: {solved} of {B} each solved in {total:.2f} s, "
          f"mean cost {np.concatenate(costs).mean():.4f}")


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


def track_host(a, dev):
    """Host time per ``ik.track`` call with the launches left out, as a CUDA graph replay leaves
    it: the generator's kind of call (torch q and targets, a bool mask and a rot weight per hand)."""
    import torch

    from hmg_warp.ik import WholeBodyIK
    from hmg_warp.robot import G1

    robot, B = G1("floating"), a.batch
    ik = WholeBodyIK(robot, device=dev)
    q = torch.as_tensor(np.tile(robot.stand_qpos(), (B, 1)), dtype=torch.float32)
    pose = torch.tensor([0.3, 0.0, 0.9, 1.0, 0.0, 0.0, 0.0]).repeat(B, 1)
    tg = {h: {"pose": pose.clone(), "rot_weight": 0.5, "mask": torch.ones(B, dtype=torch.bool)}
          for h in ("left_hand", "right_hand")}
    for _ in range(5):
        ik.track(q, tg)
    ik._replay = lambda ws, key, run: None  # the graph's replay, launched asynchronously on CUDA
    n, best = 2000, float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(n):
            ik.track(q, tg)
        best = min(best, (time.perf_counter() - t) / n)
    print(f"ik.track host work per call, {B} envs x 2 hands, launches left out: {best * 1e3:.3f} ms (min of 3 x {n})")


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
    what = {"arm": arm, "arm_set": arm_set, "base_set": base_set, "ik": ik, "generate": generate,
            "track_host": track_host}
    ap.add_argument("what", choices=list(what))
    ap.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                    help="arm_set / base_set: PlanCfg / BasePlanCfg fields (coarse_stride=0)")
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--refine-fraction", type=float, default=0, help="arm: PlanCfg.refine_fraction (0: its default)")
    ap.add_argument("--retry-samples", type=int, default=0, help="arm: PlanCfg.retry_samples")
    ap.add_argument("--straight-only", action="store_true", help="arm: only the straight_first=True timing")
    ap.add_argument("--task", default="drill_lift_obstacle")
    ap.add_argument("--save", default=None)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    a.batch = a.batch or {"arm": 64, "arm_set": 256, "base_set": 64, "ik": 128, "track_host": 4}.get(a.what, 0)
    wp.config.log_level = wp.LOG_WARNING
    what[a.what](a, wp.get_device(a.device))


if __name__ == "__main__":
    main()
