"""Benchmark: G1 sphere fitting and batched collision queries (issue 4).

    python bench/collision.py [--batch 4096] [--device cuda:0] [--out results.json]

1. Fit every G1 link + the hands (legged, budget 300) from scratch (empty cache): wall time.
2. B configurations x (self-collision + 64 object spheres + 8 boxes + floor), CUDA graph:
   time per query with and without FK, sphere-pair tests per second, against
   (a) a naive Warp kernel testing all sphere pairs (the 8.6e11 pairs/s reference kind) and
   (b) a numpy brute force on the CPU (ratio), both measured in this run.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import warp as wp
from _common import collision_scene, kernel_profile, save_json, time_graph


@wp.kernel
def naive_pairs(c: wp.array2d(dtype=wp.vec3), r: wp.array(dtype=float), out: wp.array(dtype=float)):
    b, i = wp.tid()
    ci = c[b, i]
    m = float(1.0e9)
    for j in range(c.shape[1]):
        m = wp.min(m, wp.length(ci - c[b, j]) - r[i] - r[j])
    wp.atomic_min(out, b, m)


@wp.kernel
def light_object_spheres(c: wp.array2d(dtype=wp.vec3), r: wp.array(dtype=float), oc: wp.array2d(dtype=wp.vec3),
                         orad: wp.array2d(dtype=float), eta: float, out: wp.array(dtype=float),
                         cost_out: wp.array(dtype=float)):
    """The world query's object-sphere loop alone, with nothing else in the kernel (what the
    full kernel's registers and branches cost it)."""
    b, i = wp.tid()
    ci = c[b, i]
    ri = r[i]
    m = float(1.0e9)
    cost = float(0.0)
    for n in range(oc.shape[1]):
        d = wp.length(ci - oc[0, n]) - ri - orad[0, n]
        m = wp.min(m, d)
        if d < eta:
            cost += eta - d
    wp.atomic_min(out, b, m)
    if cost > 0.0:
        wp.atomic_add(cost_out, b, cost)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--device", default=None)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--cpu-rows", type=int, default=16)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    from hmg_warp.collision import SphereCollision, World
    from hmg_warp.robot import G1
    from hmg_warp.spheres import robot_spheres

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = wp.get_device(args.device)
    robot = G1("legged")
    res = {"device": str(device), "device_name": device.name, "batch": args.batch}

    # Warm-up: compile the fitting kernels outside the timed fit.
    import trimesh

    from hmg_warp.spheres import fit_spheres

    two = trimesh.util.concatenate([trimesh.creation.box((0.1, 0.1, 0.1)), trimesh.creation.icosphere(1, 0.03)])
    fit_spheres(two, 4, device=device)
    with tempfile.TemporaryDirectory() as cache:
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        rs = robot_spheres(robot, budget=300, device=device, cache_dir=cache)
        fit_s = time.perf_counter() - t0
    cov = np.array([m.coverage for m in rs.link_metrics.values()])
    res.update(fit_all_links_s=fit_s, spheres=len(rs), links=len(rs.link_metrics), self_pairs=len(rs.pairs),
               coverage_mean=float(cov.mean()), coverage_min=float(cov.min()),
               protrusion_p95_max_m=float(max(m.protrusion_p95_m for m in rs.link_metrics.values())))

    B = args.batch
    q, world = collision_scene(robot, B, device)
    col = SphereCollision(robot, rs, device=device)
    qw = wp.array(q.astype(np.float32), dtype=float, device=device)
    env = wp.zeros(B, dtype=int, device=device)
    buf = col.buffers(B, grad=False)
    bufg = col.buffers(B, grad=True)
    fk = col.kin.buffers(B)
    t_query = time_graph(lambda: col.launch(qw, world, env, buf, fk), device, args.reps)
    t_grad = time_graph(lambda: col.launch(qw, world, env, bufg, fk), device, args.reps)
    t_fk = time_graph(lambda: col.kin.launch_fk(qw, fk), device, args.reps)
    prof = kernel_profile(lambda: col.launch(qw, world, env, buf, fk), device)  # per kernel, CUDA only
    # The self-collision kernels side by side ("auto" takes "dense" uncapped and "groups" under
    # a cap), uncapped and under a planner's 5 cm self cap, each with its per-kernel profile.
    variants, default_kernel = {}, col.cfg.self_kernel
    for kind, n in (("groups", 32), ("dense", 32), ("pairs", 64), ("pairs", 128)):
        col.cfg.self_kernel, col.cfg.pairs_per_thread = kind, n
        name = f"pairs_{n}" if kind == "pairs" else kind
        variants[name] = time_graph(lambda: col.launch(qw, world, env, buf, fk), device, args.reps) * 1e3
        variants[name + "_cap5cm"] = time_graph(lambda: col.launch(qw, world, env, buf, fk, self_cap_m=0.05),
                                                device, args.reps) * 1e3
        res.setdefault("self_kernel_profile", {})[name] = kernel_profile(
            lambda: col.launch(qw, world, env, buf, fk), device)
    col.cfg.self_kernel, col.cfg.pairs_per_thread = default_kernel, 32
    res["self_kernel_query_with_fk_ms"] = variants
    col.cfg.self_collision = False
    t_world = time_graph(lambda: col.launch(qw, world, env, buf, fk), device, args.reps)
    # The world query's parts, each alone (FK and sphere placement included in each).
    parts = {"spheres": dict(spheres=(world.sphere_centers.numpy()[0], world.sphere_radii.numpy()[0])),
             "boxes": dict(boxes=(world.box_pos.numpy()[0], world.box_quat.numpy()[0], world.box_half.numpy()[0])),
             "floor": dict(planes=World.floor())}
    res["world_part_with_fk_ms"] = {
        name: time_graph(lambda w=World.make(1, device=device, **kw): col.launch(qw, w, env, buf, fk), device,
                         args.reps) * 1e3 for name, kw in parts.items()}
    res["world_part_with_fk_ms"]["none"] = time_graph(lambda: col.launch(qw, None, env, buf, fk), device,
                                                      args.reps) * 1e3
    col.cfg.self_collision = True
    S_robot = len(rs)
    # Pair tests the query answers for (pruned groups count: their pairs are decided by a bound).
    pair_tests = B * (len(rs.pairs) + S_robot * (64 + 8 + 1))
    # The naive all-pairs kernel over the same sphere count (self pairs only, S x S).
    radii0 = wp.array(col.radii.numpy()[0, :S_robot], dtype=float, device=device)
    c_robot = wp.array(buf.centers.numpy()[:, :S_robot], dtype=wp.vec3, device=device)
    mn = wp.zeros(B, dtype=float, device=device)
    t_naive = time_graph(lambda: wp.launch(naive_pairs, dim=(B, S_robot), inputs=[c_robot, radii0, mn], device=device),
                    device, args.reps)
    naive_rate = B * S_robot * S_robot / t_naive
    cost0 = wp.zeros(B, dtype=float, device=device)
    res["light_object_spheres_kernel_ms"] = time_graph(lambda: wp.launch(
        light_object_spheres, dim=(B, S_robot), inputs=[c_robot, radii0, world.sphere_centers, world.sphere_radii,
                                                        col.cfg.activation_m, mn, cost0], device=device),
        device, args.reps) * 1e3

    # numpy brute force on the CPU, on a few rows, scaled.
    col.launch(qw, world, env, buf, fk)
    centers = buf.centers.numpy()[: args.cpu_rows].astype(np.float64)
    r = col.radii.numpy()[0].astype(np.float64)
    pi, pj = rs.pairs[:, 0], rs.pairs[:, 1]
    sc, sr = world.sphere_centers.numpy()[0], world.sphere_radii.numpy()[0]
    bp, bh = world.box_pos.numpy()[0], world.box_half.numpy()[0]
    t0 = time.perf_counter()
    ref = []
    for c in centers:
        ds = np.linalg.norm(c[pi] - c[pj], axis=-1) - r[pi] - r[pj]
        cr = c[:S_robot]
        rr = r[:S_robot]
        do = np.linalg.norm(cr[:, None] - sc[None], axis=-1) - rr[:, None] - sr[None]
        qb = np.abs(cr[:, None] - bp[None]) - bh[None]
        db = np.linalg.norm(np.maximum(qb, 0), axis=-1) + np.minimum(qb.max(-1), 0) - rr[:, None]
        dp = cr[:, 2] - rr
        ref.append(min(ds.min(), do.min(), db.min(), dp.min()))
    cpu_s = (time.perf_counter() - t0) / args.cpu_rows * B
    err = float(np.abs(np.array(ref) - buf.min_all.numpy()[: args.cpu_rows]).max())

    res.update(world_only_with_fk_ms=t_world * 1e3, query_with_fk_ms=t_query * 1e3, query_with_fk_and_grad_ms=t_grad * 1e3, fk_ms=t_fk * 1e3,
               query_without_fk_ms=(t_query - t_fk) * 1e3, pair_tests=pair_tests,
               pair_tests_per_s=pair_tests / (t_query - t_fk), naive_all_pairs_per_s=naive_rate,
               fraction_of_naive=(pair_tests / (t_query - t_fk)) / naive_rate,
               numpy_cpu_batch_s=cpu_s, speedup_vs_numpy=cpu_s / t_query, check_max_abs_err_m=err,
               kernel_profile=prof, command="python bench/collision.py --batch %d" % B)
    print(f"G1 sphere model on {device.name}: {len(rs)} spheres on {len(rs.link_metrics)} links, "
          f"{len(rs.pairs)} self pairs; fit from scratch {fit_s:.2f} s "
          f"(coverage mean {cov.mean():.3f}, min {cov.min():.3f})")
    print(f"{'query (B=%d)' % B:<52}{'time':>10}")
    print(f"{'FK + spheres + self + 64 spheres + 8 boxes + floor':<52}{t_query * 1e3:>8.3f} ms")
    print(f"{'  same, with the dof gradient':<52}{t_grad * 1e3:>8.3f} ms")
    print(f"{'  of which FK':<52}{t_fk * 1e3:>8.3f} ms")
    print(f"{'  without self-collision (FK + world only)':<52}{t_world * 1e3:>8.3f} ms")
    for name, ms in res["world_part_with_fk_ms"].items():
        print(f"{'  world part ' + name + ' alone (with FK)':<52}{ms:>8.3f} ms")
    for name, ms in variants.items():
        print(f"{'  self kernel ' + name:<52}{ms:>8.3f} ms")
    print(f"{'pair tests/s (query without FK)':<52}{pair_tests / (t_query - t_fk):>10.3g}")
    print(f"{'naive all-pairs Warp kernel, pairs/s':<52}{naive_rate:>10.3g}")
    print(f"{'the object-sphere loop alone, a bare kernel':<52}{res['light_object_spheres_kernel_ms']:>8.3f} ms")
    print(f"{'numpy brute force, 1 core (scaled to B)':<52}{cpu_s * 1e3:>8.1f} ms  (x{cpu_s / t_query:.0f})")
    print(f"target <= 1 ms: {'PASS' if t_query <= 1e-3 else 'FAIL'}; fit <= 10 s: "
          f"{'PASS' if fit_s <= 10 else 'FAIL'}; check err {err:.1e} m")
    save_json(res, args.out)


if __name__ == "__main__":
    main()
