"""Benchmark: how the collision kernels fold their per-sphere values into one per row (issue 4).

    python bench/collision_reduce.py [--batch 4096] [--device cuda:0] [--out results.json]

Warp's float atomic_min is a compare-and-swap loop: with one thread per robot sphere, the 300
threads of a row (every lane of a warp on one address) racing down from the cap retry up to 32
times per warp. On the bench/collision.py scene (G1 300 spheres x (64 object spheres + 8 boxes
+ floor), B rows) this times, each kernel alone: the world and dense self kernels as they were
before collision_tiled.py (one atomic per thread, kept here as the baseline), the same with the
row minimum preset below every distance (no CAS retries: what the atomics cost), and the
shipped block-reduced kernels at several block sizes. Every variant's row minima and costs are
checked against the baseline's.
"""

from __future__ import annotations

import argparse

import numpy as np
import warp as wp
from _common import collision_scene, command_line, save_json, time_graph

from hmg_warp.kernels import collision as _k
from hmg_warp.kernels import collision_tiled as _kt
from hmg_warp.kernels.fk import row_skipped

wp.set_module_options({"enable_backward": False})


@wp.kernel
def self_dense_per_thread(
    pair_bits: wp.array2d(dtype=wp.uint32),  # (S_robot, W) as self_collision's
    thread_idx: wp.array(dtype=int),  # (n,) the spheres whose rows hold pairs (launch dim (B, 32 ceil(n / 32)))
    word_lo: wp.array(dtype=int),  # (ceil(n / 32),) per 32 threads: the first word any of their rows sets
    word_hi: wp.array(dtype=int),  # (ceil(n / 32),) one past the last
    eta: float,
    cap: float,  # as self_collision (nothing is pruned by it here)
    want_grad: int,  # 0: distances and cost only (no gradient atomics)
    # In:
    centers: wp.array2d(dtype=wp.vec3),  # (B, S)
    radii: wp.array2d(dtype=float),  # (E, S)
    row_env: wp.array(dtype=int),  # (B,)
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    min_out: wp.array(dtype=float),  # (B,)
    cost_out: wp.array(dtype=float),  # (B,)
    grad_c_out: wp.array2d(dtype=wp.vec3),  # (B, S)
):
    """Robot self-collision of sphere i against its row of ``pair_bits``, walked densely:
    the 32 threads of a warp (one row, 32 spheres: the launch is padded to a multiple of 32)
    step through the same partner j together, over the word range any of them needs, so every
    partner's centre and radius is one broadcast load for the warp and the loop has no bound
    to test; the pairs a row does not check are walked past by its thread (about 1.5x the
    checked pairs of the full G1, for the plain-distance-kernel rate)."""
    b, t = wp.tid()
    if row_skipped(row_on, b):
        return
    if t >= thread_idx.shape[0]:
        return
    i = thread_idx[t]
    e = row_env[b]
    ri = radii[e, i]
    if ri <= 0.0:
        return
    ci = centers[b, i]
    c = t // 32
    dmin = cap
    cost = float(0.0)
    gi = wp.vec3(0.0)
    for w in range(word_lo[c], word_hi[c]):
        bits = pair_bits[i, w]
        for k in range(32):
            if (bits >> wp.uint32(k)) & wp.uint32(1) != wp.uint32(0):
                j = w * 32 + k
                rj = radii[e, j]
                if rj > 0.0:
                    v = ci - centers[b, j]
                    dist = wp.length(v)
                    d = dist - ri - rj
                    dmin = wp.min(dmin, d)
                    if d < eta:
                        cost += _k.hinge_cost(d, eta)
                        if want_grad != 0:
                            gr = _k.hinge_slope(d, eta) * (v / wp.max(dist, 1.0e-9))
                            gi += gr
                            wp.atomic_sub(grad_c_out, b, j, gr)
    if dmin < min_out[b]:
        wp.atomic_min(min_out, b, dmin)
    if cost > 0.0:
        wp.atomic_add(cost_out, b, cost)
        if want_grad != 0:
            wp.atomic_add(grad_c_out, b, i, gi)

@wp.kernel
def world_per_thread(
    # In:
    centers: wp.array2d(dtype=wp.vec3),  # (B, S) robot
    radii: wp.array2d(dtype=float),  # (E, S)
    row_env: wp.array(dtype=int),
    obj_centers: wp.array2d(dtype=wp.vec3),  # (E, N) world frame
    obj_radii: wp.array2d(dtype=float),  # (E, N); <= 0 marks an unused slot
    box_pos: wp.array2d(dtype=wp.vec3),  # (E, K)
    box_quat: wp.array2d(dtype=wp.vec4),  # (E, K) wxyz
    box_half: wp.array2d(dtype=wp.vec3),  # (E, K); a zero extent marks an unused slot
    plane_normal: wp.array2d(dtype=wp.vec3),  # (E, P) unit normal pointing to free space
    plane_offset: wp.array2d(dtype=float),  # (E, P): free space is n.x > offset
    eta: float,
    cap: float,  # distances at or beyond this are not resolved (read as cap)
    want_grad: int,  # 0: distances and cost only (no gradient atomics)
    sphere_idx: wp.array(dtype=int),  # (n,) the spheres to test (launch dim (B, n))
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    min_out: wp.array(dtype=float),
    cost_out: wp.array(dtype=float),
    grad_c_out: wp.array2d(dtype=wp.vec3),
    sphere_min_out: wp.array2d(dtype=float),  # (B, S) per-sphere minimum (shrink rule)
):
    """Robot sphere against its environment's object spheres, oriented boxes and half-spaces
    (one pass: the sphere is read once and each output is updated once)."""
    b, t = wp.tid()
    if row_skipped(row_on, b):
        return
    i = sphere_idx[t]
    e = row_env[b]
    ri = radii[e, i]
    if ri <= 0.0:
        return
    ci = centers[b, i]
    dmin = cap
    cost = float(0.0)
    gi = wp.vec3(0.0)
    for n in range(obj_centers.shape[1]):
        rn = obj_radii[e, n]
        if rn > 0.0:
            v = ci - obj_centers[e, n]
            dist = wp.length(v)
            d = dist - ri - rn
            dmin = wp.min(dmin, d)
            if d < eta:
                cost += _k.hinge_cost(d, eta)
                gi += _k.hinge_slope(d, eta) * (v / wp.max(dist, 1.0e-9))
    for k in range(box_pos.shape[1]):
        h = box_half[e, k]
        # Exact pruning: the box lies inside its circumscribed sphere, so this lower bound on
        # the distance tells when the box can neither lower dmin nor add cost.
        lb = wp.length(ci - box_pos[e, k]) - wp.length(h) - ri
        if h[0] > 0.0 and (lb < dmin or lb < eta):
            q = _k.quat_wxyz(box_quat[e, k])
            p = wp.quat_rotate_inv(q, ci - box_pos[e, k])
            sd, gl = _k.box_sdf_grad(p, h)
            d = sd - ri
            dmin = wp.min(dmin, d)
            if d < eta:
                cost += _k.hinge_cost(d, eta)
                gi += _k.hinge_slope(d, eta) * wp.quat_rotate(q, gl)
    for k in range(plane_normal.shape[1]):
        nrm = plane_normal[e, k]
        if wp.dot(nrm, nrm) > 0.0:
            d = wp.dot(nrm, ci) - plane_offset[e, k] - ri
            dmin = wp.min(dmin, d)
            if d < eta:
                cost += _k.hinge_cost(d, eta)
                gi += _k.hinge_slope(d, eta) * nrm
    if dmin < cap:
        sphere_min_out[b, i] = wp.min(sphere_min_out[b, i], dmin)
        wp.atomic_min(min_out, b, dmin)
    if cost > 0.0:
        wp.atomic_add(cost_out, b, cost)
        if want_grad != 0:
            wp.atomic_add(grad_c_out, b, i, gi)

def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--device", default=None)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--blocks", type=int, nargs="+", default=[32, 64, 128, 256], help="the shipped kernels' block_dim")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    from hmg_warp.collision import _BIG, SphereCollision
    from hmg_warp.robot import G1
    from hmg_warp.spheres import robot_spheres

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = wp.get_device(args.device)
    robot = G1("legged")
    rs = robot_spheres(robot, budget=300, device=device)
    B = args.batch
    q, world = collision_scene(robot, B, device)
    col = SphereCollision(robot, rs, device=device)
    qw = wp.array(q.astype(np.float32), dtype=float, device=device)
    env = wp.zeros(B, dtype=int, device=device)
    buf = col.buffers(B, grad=False)
    col.launch(qw, world, env, buf, col.kin.buffers(B))  # the centres every variant reads
    sub, on, eta = col._all, col.kin.every_row, float(col.cfg.activation_m)
    idx, n = sub.robot_idx, sub.thread_idx.shape[0]
    mn, cost = wp.zeros(B, dtype=float, device=device), wp.zeros(B, dtype=float, device=device)
    world_in = [buf.centers, col.radii, env, world.sphere_centers, world.sphere_radii, world.box_pos, world.box_quat,
                world.box_half, world.plane_normal, world.plane_offset, eta, _BIG, 0, idx, on]
    world_out = [mn, cost, buf.grad_c, buf.sphere_min]
    self_in = [sub.pair_bits, sub.thread_idx, sub.word_lo, sub.word_hi, eta, _BIG, 0, buf.centers, col.radii, env, on]
    self_out = [mn, cost, buf.grad_c]
    res = {"device": str(device), "device_name": device.name, "batch": B, "spheres": int(idx.shape[0]),
           "world_ms": {}, "self_ms": {}, "max_abs_err_min_cost": {}}

    def run(part, name, start, launch, ref=None):
        def fn():
            mn.fill_(start)
            cost.zero_()
            buf.sphere_min.fill_(_BIG)
            launch()
        res[part][name] = time_graph(fn, device, args.reps) * 1e3
        fn()
        got = mn.numpy().copy(), cost.numpy().copy()
        if ref is not None:
            res["max_abs_err_min_cost"][f"{part}_{name}"] = [float(np.abs(a - b).max()) for a, b in zip(got, ref)]
        return got

    for part, old, new, inp, out, dim in (
            ("world_ms", world_per_thread, _kt.spheres_vs_world, world_in, world_out, idx.shape[0]),
            ("self_ms", self_dense_per_thread, _kt.self_dense, self_in, self_out, -(-n // 32) * 32)):
        base = lambda old=old, inp=inp, out=out, dim=dim: wp.launch(old, dim=(B, dim), inputs=inp, outputs=out,
                                                                    device=device)  # noqa: E731
        ref = run(part, "per_thread_atomics", _BIG, base)
        run(part, "per_thread_atomics_min_preset_below", float(ref[0].min()) - 1.0, base)
        for bd in args.blocks:
            k = 1 if device.is_cpu else bd
            run(part, f"shipped_block_{bd}", _BIG, lambda new=new, inp=inp, out=out, k=k: wp.launch_tiled(
                new, dim=(B, -(-n // k) if part == "self_ms" else -(-idx.shape[0] // k)), block_dim=k, inputs=inp,
                outputs=out, device=device), ref)
    res["command"] = command_line("collision_reduce.py", args, skip=("out",))
    for part in ("world_ms", "self_ms"):
        for k, v in res[part].items():
            print(f"{part[:-3]:<6}{k:<40}{v:8.3f} ms")
    print("max |err| (min, cost) vs per-thread atomics:", res["max_abs_err_min_cost"])
    save_json(res, args.out)


if __name__ == "__main__":
    main()
