"""The per-sphere collision kernels that fold a row's values in the thread block first.

Warp's float atomic_min is a compare-and-swap loop: with one thread per robot sphere, the 300
threads of a row (every lane of a warp on one address) racing down from the cap retried up to
32 times a warp. Here each block (``BLOCK`` spheres of one row on a GPU; one thread on the CPU,
where tiles are one wide) reduces its minimum and cost with tile_min / tile_sum, and one lane
does the row's atomics (H200, bench/collision_reduce.py, 4096 rows x 300 spheres: world query
0.463 -> 0.273 ms, dense self query 0.732 -> 0.602 ms with the select below).

Launch with :func:`launch_rows`: dim (B, ceil(n / block)) plus the block lane.
"""

import warp as wp

from .collision import box_sdf_grad, hinge_cost, hinge_slope, quat_wxyz
from .fk import row_skipped

BLOCK = 32  # spheres per block on a GPU: one warp (H200: 32 and 64 tie, 128 +9% world, 256 +26%)

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK})


def launch_rows(kernel, rows: int, n: int, inputs, outputs, device):
    """``kernel`` over ``rows`` x ``n`` threads in blocks of BLOCK (1 on the CPU)."""
    bd = 1 if device.is_cpu else BLOCK
    wp.launch_tiled(kernel, dim=(rows, -(-n // bd)), block_dim=bd, inputs=inputs, outputs=outputs, device=device)


@wp.func
def fold_row(b: int, lane: int, dmin: float, cost: float, min_out: wp.array(dtype=float),
             cost_out: wp.array(dtype=float)):
    """The block's minimum and cost into row b's (every lane of the block must call this)."""
    m = wp.tile_min(wp.tile(dmin))
    c = wp.tile_sum(wp.tile(cost))
    if lane == 0:
        if m[0] < min_out[b]:
            wp.atomic_min(min_out, b, m[0])
        if c[0] > 0.0:
            wp.atomic_add(cost_out, b, c[0])


@wp.kernel
def self_dense(
    pair_bits: wp.array2d(dtype=wp.uint32),  # (S_robot, W) bit k of word w: sphere 32 w + k is checked
    thread_idx: wp.array(dtype=int),  # (n,) the spheres whose rows hold pairs
    word_lo: wp.array(dtype=int),  # (ceil(n / 32),) per 32 threads: the first word any of their rows sets
    word_hi: wp.array(dtype=int),  # (ceil(n / 32),) one past the last
    eta: float,
    cap: float,  # the minimum starts here (nothing is pruned by it)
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
    """Robot self-collision of sphere i against its row of ``pair_bits``, walked densely: the 32
    threads of a warp (32 spheres of one row) step through the same partner j together over the
    word range any of them needs, so each partner's centre and radius is one broadcast load, and
    every partner is measured, its pair bit applied as a select (no divergent branch but the
    rare cost one; about 1.5x the checked pairs of the full G1)."""
    b, c, lane = wp.tid()
    t = c * wp.block_dim() + lane
    dmin = cap
    cost = float(0.0)
    if t < thread_idx.shape[0] and not row_skipped(row_on, b):
        i = thread_idx[t]
        e = row_env[b]
        ri = radii[e, i]
        if ri > 0.0:
            ci = centers[b, i]
            gi = wp.vec3(0.0)
            w32 = t // 32
            for w in range(word_lo[w32], word_hi[w32]):
                bits = pair_bits[i, w]
                for k in range(32):
                    j = w * 32 + k
                    rj = radii[e, j]
                    v = ci - centers[b, j]
                    dist = wp.length(v)
                    d = dist - ri - rj
                    on = ((bits >> wp.uint32(k)) & wp.uint32(1)) != wp.uint32(0) and rj > 0.0
                    dmin = wp.min(dmin, wp.where(on, d, cap))
                    if on and d < eta:
                        cost += hinge_cost(d, eta)
                        if want_grad != 0:
                            gr = hinge_slope(d, eta) * (v / wp.max(dist, 1.0e-9))
                            gi += gr
                            wp.atomic_sub(grad_c_out, b, j, gr)
            if cost > 0.0 and want_grad != 0:
                wp.atomic_add(grad_c_out, b, i, gi)
    fold_row(b, lane, dmin, cost, min_out, cost_out)


@wp.kernel
def spheres_vs_world(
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
    sphere_idx: wp.array(dtype=int),  # (n,) the spheres to test
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    min_out: wp.array(dtype=float),
    cost_out: wp.array(dtype=float),
    grad_c_out: wp.array2d(dtype=wp.vec3),
    sphere_min_out: wp.array2d(dtype=float),  # (B, S) per-sphere minimum (shrink rule)
):
    """Robot sphere against its environment's object spheres, oriented boxes and half-spaces
    (one pass: the sphere is read once and each output is updated once)."""
    b, c, lane = wp.tid()
    t = c * wp.block_dim() + lane
    dmin = cap
    cost = float(0.0)
    if t < sphere_idx.shape[0] and not row_skipped(row_on, b):
        i = sphere_idx[t]
        e = row_env[b]
        ri = radii[e, i]
        if ri > 0.0:
            ci = centers[b, i]
            gi = wp.vec3(0.0)
            for n in range(obj_centers.shape[1]):
                rn = obj_radii[e, n]
                if rn > 0.0:
                    v = ci - obj_centers[e, n]
                    dist = wp.length(v)
                    d = dist - ri - rn
                    dmin = wp.min(dmin, d)
                    if d < eta:
                        cost += hinge_cost(d, eta)
                        gi += hinge_slope(d, eta) * (v / wp.max(dist, 1.0e-9))
            for k in range(box_pos.shape[1]):
                h = box_half[e, k]
                # Exact pruning: the box lies inside its circumscribed sphere, so this lower bound
                # tells when the box can neither lower dmin nor add cost (measuring every box
                # anyway: 0.327 vs 0.272 ms, H200).
                lb = wp.length(ci - box_pos[e, k]) - wp.length(h) - ri
                if h[0] > 0.0 and (lb < dmin or lb < eta):
                    q = quat_wxyz(box_quat[e, k])
                    p = wp.quat_rotate_inv(q, ci - box_pos[e, k])
                    sd, gl = box_sdf_grad(p, h)
                    d = sd - ri
                    dmin = wp.min(dmin, d)
                    if d < eta:
                        cost += hinge_cost(d, eta)
                        gi += hinge_slope(d, eta) * wp.quat_rotate(q, gl)
            for k in range(plane_normal.shape[1]):
                nrm = plane_normal[e, k]
                if wp.dot(nrm, nrm) > 0.0:
                    d = wp.dot(nrm, ci) - plane_offset[e, k] - ri
                    dmin = wp.min(dmin, d)
                    if d < eta:
                        cost += hinge_cost(d, eta)
                        gi += hinge_slope(d, eta) * nrm
            if dmin < cap:
                sphere_min_out[b, i] = wp.min(sphere_min_out[b, i], dmin)
            if cost > 0.0 and want_grad != 0:
                wp.atomic_add(grad_c_out, b, i, gi)
    fold_row(b, lane, dmin, cost, min_out, cost_out)
