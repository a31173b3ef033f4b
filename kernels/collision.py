"""Sphere collision queries, batched over configurations (rows) and environments.

The pair loops are written out in each kernel on purpose: factoring them into a shared
wp.func returning (d, cost, grad) measured 10% slower on an H100 (1.31 vs 1.21 ms for the
bench/collision.py query), so the repetition stays until a faster shared form is found.

Conventions: signed distance d (negative = penetration); cost c(d) is CHOMP's smooth hinge with
activation distance eta: -d + eta/2 (d < 0), (eta - d)^2 / (2 eta) (0 <= d <= eta), 0 beyond;
gradients are accumulated per sphere centre (``grad_c``) and mapped to joint (dof) space by
``sphere_grad_to_dofs`` (one thread per sphere with a gradient). Every query kernel folds into
the same per-row outputs with atomics: ``min_out`` (atomic min), ``cost_out`` (atomic add);
the two per-sphere kernels without pruning (world, dense self) are in collision_tiled.py, where
each block folds its rows' values first.
"""

import warp as wp

from .fk import row_skipped

wp.set_module_options({"enable_backward": False})


@wp.func
def hinge_cost(d: float, eta: float) -> float:
    if d < 0.0:
        return -d + 0.5 * eta
    if d < eta:
        return (eta - d) * (eta - d) / (2.0 * eta)
    return 0.0


@wp.func
def hinge_slope(d: float, eta: float) -> float:
    """dc/dd of hinge_cost."""
    if d < 0.0:
        return -1.0
    if d < eta:
        return (d - eta) / eta
    return 0.0


@wp.func
def quat_wxyz(q: wp.vec4) -> wp.quat:
    return wp.quat(q[1], q[2], q[3], q[0])


@wp.kernel
def spheres_to_world(
    # Model:
    sphere_body: wp.array(dtype=int),  # (S,)
    sphere_local: wp.array2d(dtype=wp.vec3),  # (E, S) centre in the body frame (held objects vary)
    # In:
    row_env: wp.array(dtype=int),  # (B,)
    body_pos: wp.array2d(dtype=wp.vec3),  # (B, nbody)
    body_quat: wp.array2d(dtype=wp.vec4),  # (B, nbody) wxyz
    sphere_idx: wp.array(dtype=int),  # (n,) the spheres to place (launch dim (B, n))
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    centers_out: wp.array2d(dtype=wp.vec3),  # (B, S)
):
    """World centre of the listed spheres in every row."""
    b, t = wp.tid()
    if row_skipped(row_on, b):
        return
    s = sphere_idx[t]
    k = sphere_body[s]
    centers_out[b, s] = body_pos[b, k] + wp.quat_rotate(quat_wxyz(body_quat[b, k]), sphere_local[row_env[b], s])


@wp.kernel
def group_bounds(
    # Model:
    group_body: wp.array(dtype=int),  # (G,) body of each run of robot spheres
    group_local: wp.array(dtype=wp.vec3),  # (G,) bounding-sphere centre in that body's frame
    # In:
    body_pos: wp.array2d(dtype=wp.vec3),  # (B, nbody)
    body_quat: wp.array2d(dtype=wp.vec4),  # (B, nbody) wxyz
    group_idx: wp.array(dtype=int),  # (n,) the groups to place (launch dim (B, n))
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    group_out: wp.array2d(dtype=wp.vec3),  # (B, G)
):
    """World centre of the listed sphere groups' bounding spheres in every row."""
    b, t = wp.tid()
    if row_skipped(row_on, b):
        return
    g = group_idx[t]
    k = group_body[g]
    group_out[b, g] = body_pos[b, k] + wp.quat_rotate(quat_wxyz(body_quat[b, k]), group_local[g])


@wp.kernel
def group_near(
    # Model:
    group_idx: wp.array(dtype=int),  # (n,) the groups to compute (launch dim (B, n))
    group_radius: wp.array(dtype=float),  # (G,)
    reach: float,  # max(cap, eta): a group pair farther apart than this is never resolved
    # In:
    group_centers: wp.array2d(dtype=wp.vec3),  # (B, G)
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    near_out: wp.array3d(dtype=wp.uint32),  # (B, G, ceil(G / 32)): bit h of row g = groups g, h may matter
):
    """Per row, which group pairs can hold two spheres closer than ``reach``: a sphere of g is
    at least |C_g - C_h| - R_g - R_h from any sphere of h (bounding spheres)."""
    b, t = wp.tid()
    if row_skipped(row_on, b):
        return
    g = group_idx[t]
    cg = group_centers[b, g]
    rg = group_radius[g]
    G = group_radius.shape[0]
    for w in range(near_out.shape[2]):
        bits = wp.uint32(0)
        for k in range(32):
            h = w * 32 + k
            if h < G:
                if wp.length(cg - group_centers[b, h]) - rg - group_radius[h] < reach:
                    bits = bits | (wp.uint32(1) << wp.uint32(k))
        near_out[b, g, w] = bits


@wp.kernel
def self_collision(
    # Model:
    pair_bits: wp.array2d(dtype=wp.uint32),  # (S_robot, ceil(S_robot / 32)): bit j of row i = check (i, j)
    group_bits: wp.array2d(dtype=wp.uint32),  # (S_robot, ceil(G / 32)): bit g = a pair of i lies in group g
    group_start: wp.array(dtype=int),  # (G + 1,) robot spheres [start[g], start[g + 1]) form group g
    group_radius: wp.array(dtype=float),  # (G,) encloses every sphere of the group
    group_of: wp.array(dtype=int),  # (S_robot,) the group of each robot sphere
    thread_idx: wp.array(dtype=int),  # (n,) the spheres whose rows hold pairs (launch dim (B, n))
    use_near: int,  # 1: also skip the groups ``near`` rules out for the sphere's own group
    eta: float,
    cap: float,  # distances at or beyond this are not resolved (read as cap)
    want_grad: int,  # 0: distances and cost only (no gradient atomics)
    # In:
    centers: wp.array2d(dtype=wp.vec3),  # (B, S)
    group_centers: wp.array2d(dtype=wp.vec3),  # (B, G)
    near: wp.array3d(dtype=wp.uint32),  # (B, G, ceil(G / 32)), group_near's (read if use_near)
    radii: wp.array2d(dtype=float),  # (E, S)
    row_env: wp.array(dtype=int),  # (B,)
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    min_out: wp.array(dtype=float),  # (B,)
    cost_out: wp.array(dtype=float),  # (B,)
    grad_c_out: wp.array2d(dtype=wp.vec3),  # (B, S)
):
    """Robot self-collision of sphere i against the spheres its row of ``pair_bits`` marks
    (each checked pair in one row only), one sphere group at a time.

    Exact pruning: the group's bounding sphere gives a lower bound on the distance to each of
    its spheres, so a group that can neither lower this sphere's minimum (which starts at
    ``cap``) or the row's minimum found so far, nor add cost (bound >= those and eta), is
    skipped whole; with a small cap (a planner needs
    self clearances only up to a few cm) nearly every far group is, and ``near`` (the group
    pairs within max(cap, eta)) skips most of them before any sphere-level test.
    """
    b, t = wp.tid()
    if row_skipped(row_on, b):
        return
    i = thread_idx[t]
    e = row_env[b]
    ri = radii[e, i]
    if ri <= 0.0:
        return
    ci = centers[b, i]
    own = group_of[i]
    dmin = cap
    cost = float(0.0)
    gi = wp.vec3(0.0)
    for w in range(group_bits.shape[1]):
        gbits = group_bits[i, w]
        if use_near != 0:
            gbits = gbits & near[b, own, w]
        # The row's minimum so far (every sphere of the row publishes its own after each word):
        # a distance some pair of this row already has, so a group bounded at or beyond it (and
        # beyond eta) can lower neither the row's minimum nor its cost.
        row_min = min_out[b]
        if gbits != wp.uint32(0):
            for k in range(32):
                if (gbits >> wp.uint32(k)) & wp.uint32(1) != wp.uint32(0):
                    g = w * 32 + k
                    lb = wp.length(ci - group_centers[b, g]) - ri - group_radius[g]
                    if lb < wp.min(dmin, row_min) or lb < eta:
                        for j in range(group_start[g], group_start[g + 1]):
                            if (pair_bits[i, j // 32] >> wp.uint32(j % 32)) & wp.uint32(1) != wp.uint32(0):
                                rj = radii[e, j]
                                if rj > 0.0:
                                    v = ci - centers[b, j]
                                    dist = wp.length(v)
                                    d = dist - ri - rj
                                    dmin = wp.min(dmin, d)
                                    if d < eta:
                                        cost += hinge_cost(d, eta)
                                        if want_grad != 0:
                                            gr = hinge_slope(d, eta) * (v / wp.max(dist, 1.0e-9))
                                            gi += gr
                                            wp.atomic_sub(grad_c_out, b, j, gr)
        if dmin < row_min:  # (the last word's publishes this sphere's minimum for good)
            wp.atomic_min(min_out, b, dmin)
    if cost > 0.0:
        wp.atomic_add(cost_out, b, cost)
        if want_grad != 0:
            wp.atomic_add(grad_c_out, b, i, gi)


@wp.kernel
def self_pairs(
    pairs: wp.array2d(dtype=int),  # (P, 2) the checked robot sphere pairs, sorted by the first
    chunk: int,  # pairs per thread (launch dim (B, T), T = ceil(P / chunk)): t, t + T, t + 2T, ...
    eta: float,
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
    """Robot self-collision over a flat list of sphere pairs, ``chunk`` pairs per thread: no
    bounds to test and no pruning, every pair at the rate of a plain distance
    kernel (the query that wants every distance, uncapped, where self_collision's bounds
    prune little)."""
    b, t = wp.tid()
    if row_skipped(row_on, b):
        return
    e = row_env[b]
    P = pairs.shape[0]
    T = (P + chunk - 1) // chunk
    dmin = float(1.0e30)
    cost = float(0.0)
    for k in range(chunk):  # (strided: neighbouring threads read neighbouring pairs)
        p = t + k * T
        if p >= P:
            break
        i = pairs[p, 0]
        j = pairs[p, 1]
        ri = radii[e, i]
        rj = radii[e, j]
        if ri > 0.0 and rj > 0.0:
            v = centers[b, i] - centers[b, j]
            dist = wp.length(v)
            d = dist - ri - rj
            dmin = wp.min(dmin, d)
            if d < eta:
                cost += hinge_cost(d, eta)
                if want_grad != 0:
                    gr = hinge_slope(d, eta) * (v / wp.max(dist, 1.0e-9))
                    wp.atomic_add(grad_c_out, b, i, gr)
                    wp.atomic_sub(grad_c_out, b, j, gr)
    if dmin < min_out[b]:
        wp.atomic_min(min_out, b, dmin)
    if cost > 0.0:
        wp.atomic_add(cost_out, b, cost)


@wp.kernel
def held_self_collision(
    # Model:
    slot_side: wp.array(dtype=int),  # (S,) 0 left slot, 1 right slot, -1 robot sphere
    side_exclude: wp.array2d(dtype=int),  # (2, S): 1 where a robot sphere is on that hand's chain
    both_hands: wp.array2d(dtype=int),  # (E, 2): 1 where that hand's object is held in both hands
    group_start: wp.array(dtype=int),  # (G + 1,) robot sphere groups, as self_collision
    group_radius: wp.array(dtype=float),
    num_robot: int,
    eta: float,
    cap: float,  # as self_collision
    want_grad: int,  # 0: distances and cost only (no gradient atomics)
    # In:
    centers: wp.array2d(dtype=wp.vec3),
    group_centers: wp.array2d(dtype=wp.vec3),
    radii: wp.array2d(dtype=float),
    row_env: wp.array(dtype=int),
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    min_out: wp.array(dtype=float),
    cost_out: wp.array(dtype=float),
    grad_c_out: wp.array2d(dtype=wp.vec3),
):
    """Held-object sphere (a slot) against the robot's spheres off the holding hand (off both
    hands for an object carried in both), groups pruned by their bounds as in self_collision."""
    b, k = wp.tid()
    if row_skipped(row_on, b):
        return
    i = num_robot + k
    e = row_env[b]
    ri = radii[e, i]
    if ri <= 0.0:
        return
    side = slot_side[i]
    ci = centers[b, i]
    dmin = cap
    cost = float(0.0)
    gi = wp.vec3(0.0)
    both = both_hands[e, side]
    for g in range(group_radius.shape[0]):
        lb = wp.length(ci - group_centers[b, g]) - ri - group_radius[g]
        if lb < dmin or lb < eta:
            for j in range(group_start[g], group_start[g + 1]):
                rj = radii[e, j]
                if side_exclude[side, j] == 0 and (both == 0 or side_exclude[1 - side, j] == 0) and rj > 0.0:
                    v = ci - centers[b, j]
                    dist = wp.length(v)
                    d = dist - ri - rj
                    dmin = wp.min(dmin, d)
                    if d < eta:
                        cost += hinge_cost(d, eta)
                        if want_grad != 0:
                            gr = hinge_slope(d, eta) * (v / wp.max(dist, 1.0e-9))
                            gi += gr
                            wp.atomic_sub(grad_c_out, b, j, gr)
    if dmin < cap:
        wp.atomic_min(min_out, b, dmin)
    if cost > 0.0:
        wp.atomic_add(cost_out, b, cost)
        if want_grad != 0:
            wp.atomic_add(grad_c_out, b, i, gi)


@wp.func
def box_sdf_grad(p: wp.vec3, h: wp.vec3):
    """Signed distance of p to an origin-centred box of half extents h, and its gradient."""
    q = wp.vec3(wp.abs(p[0]) - h[0], wp.abs(p[1]) - h[1], wp.abs(p[2]) - h[2])
    qo = wp.vec3(wp.max(q[0], 0.0), wp.max(q[1], 0.0), wp.max(q[2], 0.0))
    lo = wp.length(qo)
    sx = wp.sign(p[0])
    sy = wp.sign(p[1])
    sz = wp.sign(p[2])
    if lo > 0.0:
        g = wp.vec3(sx * qo[0], sy * qo[1], sz * qo[2]) / lo
        return lo, g
    # Inside: distance to the nearest face.
    d = wp.max(q[0], wp.max(q[1], q[2]))
    g = wp.vec3(0.0)
    if q[0] >= q[1] and q[0] >= q[2]:
        g = wp.vec3(sx, 0.0, 0.0)
    elif q[1] >= q[2]:
        g = wp.vec3(0.0, sy, 0.0)
    else:
        g = wp.vec3(0.0, 0.0, sz)
    return d, g


@wp.func
def placed(b: int, s: int, centers: wp.array2d(dtype=wp.vec3), local: wp.array2d(dtype=wp.vec3), per: int,
           p: wp.vec3, q: wp.quat) -> wp.vec3:
    """Sphere s's centre in row b: from ``centers``, or (``local`` not empty: a posture moving
    rigidly with the root body) the row's root pose (p, q) applied to the centre in the root
    frame of the row's problem (``per`` rows each)."""
    if local.shape[0] == 0:
        return centers[b, s]
    return p + wp.quat_rotate(q, local[b // per, s])


@wp.func
def root_pose(b: int, local: wp.array2d(dtype=wp.vec3), body_pos: wp.array2d(dtype=wp.vec3),
              body_quat: wp.array2d(dtype=wp.vec4), root: int):
    """Row b's root body pose for ``placed`` (identity when centres are read, not placed)."""
    if local.shape[0] == 0:
        return wp.vec3(0.0), wp.quat_identity()
    return body_pos[b, root], quat_wxyz(body_quat[b, root])


@wp.func
def record(b: int, s: int, d: float, gd: float, c: float, s0: int, s1: int, lazy: int,
           sphere_min_out: wp.array2d(dtype=float)) -> float:
    """Sphere s of the group [s0, s1) is d < c from an obstacle: its minimum, and the group's
    (returned). ``lazy``: the group's spheres were not filled; they start at the cap with its
    first distance below it (a group that never comes within the cap writes none)."""
    if lazy != 0 and gd >= c:
        for j in range(s0, s1):
            sphere_min_out[b, j] = c
    sphere_min_out[b, s] = wp.min(sphere_min_out[b, s], d)
    return wp.min(gd, d)


@wp.func
def bounding_sphere(pts: wp.array2d(dtype=wp.vec3), row: int, s0: int, s1: int, radii: wp.array2d(dtype=float),
                    e: int):
    """Centre and radius of a sphere holding spheres [s0, s1) of ``pts`` row ``row`` (their
    live radii in environment e), inflated for rounding; radius 0 where none is live."""
    c = wp.vec3(0.0)
    live = int(0)
    for s in range(s0, s1):
        if radii[e, s] > 0.0:
            c += pts[row, s]
            live += 1
    r = float(0.0)
    if live > 0:
        c = c / float(live)
        for s in range(s0, s1):
            if radii[e, s] > 0.0:
                r = wp.max(r, wp.length(pts[row, s] - c) + radii[e, s])
        r = r * (1.0 + 1.0e-5) + 1.0e-6
    return c, r


@wp.func
def group_reach(gd: float, cap: float, eta: float, sphere_exact: int) -> float:
    """How near an obstacle must come to be resolved: the group's running minimum gd (only the
    row minimum is exact), or the cap (every sphere's minimum exact below it); never under eta
    (the cost needs every pair closer)."""
    if sphere_exact != 0:
        return wp.max(cap, eta)
    return wp.max(gd, eta)


@wp.kernel
def groups_vs_world(
    # Model:
    group_start: wp.array(dtype=int),  # (G + 1,) robot sphere groups (one body each)
    group_idx: wp.array(dtype=int),  # (n,) the groups to test (launch dim (B, n))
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
    row_cap: wp.array(dtype=float),  # (B,) per-row cap instead of cap; empty = cap everywhere
    sphere_exact: int,  # 1: every sphere's minimum exact below the cap; 0: below eta only
    want_grad: int,  # 0: distances and cost only (no gradient atomics)
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # A rigid sweep (empty local: centres are read from ``centers``):
    local: wp.array2d(dtype=wp.vec3),  # (P, S) centres in the root frame per problem
    local_groups: wp.array2d(dtype=wp.vec4),  # (P, G) group bounding spheres there (centre, radius)
    body_pos: wp.array2d(dtype=wp.vec3),  # (B, nbody): the root's FK in each row
    body_quat: wp.array2d(dtype=wp.vec4),
    root: int,
    per: int,  # rows per problem
    # Out:
    min_out: wp.array(dtype=float),
    cost_out: wp.array(dtype=float),
    grad_c_out: wp.array2d(dtype=wp.vec3),
    sphere_min_out: wp.array2d(dtype=float),  # (B, S) filled with the cap, or lazily (row caps)
    group_min_out: wp.array2d(dtype=float),  # (B, G): with row caps, the group's minimum (or its cap)
):
    """One sphere group against its environment's object spheres, oriented boxes and
    half-spaces, obstacle by obstacle: an obstacle farther from the group's bounding sphere
    than group_reach skips all of the group's spheres (branch and bound on the group's running
    minimum). Same distances as collision_tiled.spheres_vs_world wherever they are resolved: the row minimum
    and cost exactly, a sphere's minimum below eta (sphere_exact 0) or below the cap (1);
    farther sphere minima read at least eta, or the cap. With row caps (``sphere_exact``) every
    row's min_out ends at most its cap, group_min_out holds each group's minimum (at most the
    cap), and the caller need not fill sphere_min_out: a group's spheres are written only where
    the group came within the cap (read min(sphere_min, cap) there, the cap elsewhere)."""
    b, t = wp.tid()
    if row_skipped(row_on, b):
        return
    g = group_idx[t]
    e = row_env[b]
    s0 = group_start[g]
    s1 = group_start[g + 1]
    c = cap
    if row_cap.shape[0] > 0:
        c = row_cap[b]
    rp, rq = root_pose(b, local, body_pos, body_quat, root)
    # The bounding sphere of the group's live spheres in this row.
    gc = wp.vec3(0.0)
    gr = float(0.0)
    if local.shape[0] == 0:
        gc, gr = bounding_sphere(centers, b, s0, s1, radii, e)
    else:
        lg = local_groups[b // per, g]
        gr = lg[3]
        gc = rp + wp.quat_rotate(rq, wp.vec3(lg[0], lg[1], lg[2]))
    if gr <= 0.0:
        return
    gd = c
    cost = float(0.0)
    for n in range(obj_centers.shape[1]):
        rn = obj_radii[e, n]
        if rn > 0.0:
            oc = obj_centers[e, n]
            if wp.length(gc - oc) - rn - gr < group_reach(gd, c, eta, sphere_exact):
                for s in range(s0, s1):
                    rs = radii[e, s]
                    if rs > 0.0:
                        v = placed(b, s, centers, local, per, rp, rq) - oc
                        dist = wp.length(v)
                        d = dist - rs - rn
                        if d < c:
                            gd = record(b, s, d, gd, c, s0, s1, sphere_exact, sphere_min_out)
                        if d < eta:
                            cost += hinge_cost(d, eta)
                            if want_grad != 0:
                                wp.atomic_add(grad_c_out, b, s, hinge_slope(d, eta) * (v / wp.max(dist, 1.0e-9)))
    for k in range(box_pos.shape[1]):
        h = box_half[e, k]
        if h[0] > 0.0:
            bp = box_pos[e, k]
            hr = wp.length(h)  # the box lies inside its circumscribed sphere
            if wp.length(gc - bp) - hr - gr < group_reach(gd, c, eta, sphere_exact):
                q = quat_wxyz(box_quat[e, k])
                for s in range(s0, s1):
                    rs = radii[e, s]
                    if rs > 0.0:
                        cs = placed(b, s, centers, local, per, rp, rq)
                        if wp.length(cs - bp) - hr - rs < group_reach(gd, c, eta, sphere_exact):
                            sd, gl = box_sdf_grad(wp.quat_rotate_inv(q, cs - bp), h)
                            d = sd - rs
                            if d < c:
                                gd = record(b, s, d, gd, c, s0, s1, sphere_exact, sphere_min_out)
                            if d < eta:
                                cost += hinge_cost(d, eta)
                                if want_grad != 0:
                                    wp.atomic_add(grad_c_out, b, s, hinge_slope(d, eta) * wp.quat_rotate(q, gl))
    for k in range(plane_normal.shape[1]):
        nrm = plane_normal[e, k]
        if wp.dot(nrm, nrm) > 0.0:
            off = plane_offset[e, k]
            if wp.dot(nrm, gc) - off - gr < group_reach(gd, c, eta, sphere_exact):
                for s in range(s0, s1):
                    rs = radii[e, s]
                    if rs > 0.0:
                        d = wp.dot(nrm, placed(b, s, centers, local, per, rp, rq)) - off - rs
                        if d < c:
                            gd = record(b, s, d, gd, c, s0, s1, sphere_exact, sphere_min_out)
                        if d < eta:
                            cost += hinge_cost(d, eta)
                            if want_grad != 0:
                                wp.atomic_add(grad_c_out, b, s, hinge_slope(d, eta) * nrm)
    if sphere_exact != 0:
        group_min_out[b, g] = gd
    if gd < c or row_cap.shape[0] > 0:
        wp.atomic_min(min_out, b, gd)
    if cost > 0.0:
        wp.atomic_add(cost_out, b, cost)


@wp.kernel
def to_root_frame(body_pos: wp.array2d(dtype=wp.vec3), body_quat: wp.array2d(dtype=wp.vec4), root: int,
                  centers: wp.array2d(dtype=wp.vec3), local: wp.array2d(dtype=wp.vec3)):
    """local[b, s]: sphere s of row b in the frame of the root body."""
    b, s = wp.tid()
    local[b, s] = wp.quat_rotate_inv(quat_wxyz(body_quat[b, root]), centers[b, s] - body_pos[b, root])


@wp.kernel
def place_rigid(local: wp.array2d(dtype=wp.vec3), body_pos: wp.array2d(dtype=wp.vec3),
                body_quat: wp.array2d(dtype=wp.vec4), root: int, per: int, sphere_idx: wp.array(dtype=int),
                centers: wp.array2d(dtype=wp.vec3)):
    """centers[b, i] of the listed spheres of a rigid sweep (see placed); launch dim (B, n)."""
    b, t = wp.tid()
    i = sphere_idx[t]
    p, q = root_pose(b, local, body_pos, body_quat, root)
    centers[b, i] = placed(b, i, centers, local, per, p, q)


@wp.kernel
def local_group_bounds(local: wp.array2d(dtype=wp.vec3), radii: wp.array2d(dtype=float),
                       row_env: wp.array(dtype=int), group_start: wp.array(dtype=int),
                       out: wp.array2d(dtype=wp.vec4)):
    """out[b, g]: group g's bounding sphere (centre, radius) over its live spheres in row b's
    frame; radius 0 where none is live."""
    b, g = wp.tid()
    c, r = bounding_sphere(local, b, group_start[g], group_start[g + 1], radii, row_env[b])
    out[b, g] = wp.vec4(c[0], c[1], c[2], r)


@wp.kernel
def spheres_vs_mesh(
    # Model:
    mesh: wp.uint64,  # watertight, in its own frame
    # In:
    centers: wp.array2d(dtype=wp.vec3),
    radii: wp.array2d(dtype=float),
    row_env: wp.array(dtype=int),
    mesh_pos: wp.array(dtype=wp.vec3),  # (E,) pose of this mesh per environment
    mesh_quat: wp.array(dtype=wp.vec4),  # (E,) wxyz
    max_dist: float,
    eta: float,
    want_grad: int,  # 0: distances and cost only (no gradient atomics)
    sphere_idx: wp.array(dtype=int),  # (n,) the spheres to test (launch dim (B, n))
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    min_out: wp.array(dtype=float),
    cost_out: wp.array(dtype=float),
    grad_c_out: wp.array2d(dtype=wp.vec3),
    sphere_min_out: wp.array2d(dtype=float),
    group_of: wp.array(dtype=int),  # (num_robot,) a robot sphere's group; empty = no group minima
    group_min_out: wp.array2d(dtype=float),  # (B, G) lowered where a robot sphere comes closer
):
    """Robot sphere against a triangle mesh (signed by the angle-weighted pseudo-normal)."""
    b, t = wp.tid()
    if row_skipped(row_on, b):
        return
    i = sphere_idx[t]
    e = row_env[b]
    ri = radii[e, i]
    if ri <= 0.0:
        return
    q = quat_wxyz(mesh_quat[e])
    p = wp.quat_rotate_inv(q, centers[b, i] - mesh_pos[e])
    res = wp.mesh_query_point_sign_normal(mesh, p, max_dist + ri, 1.0e-3)
    if not res.result:
        return
    x = wp.mesh_eval_position(mesh, res.face, res.u, res.v)
    v = p - x
    dist = wp.length(v)
    sd = res.sign * dist
    d = sd - ri
    sphere_min_out[b, i] = wp.min(sphere_min_out[b, i], d)
    if group_of.shape[0] > 0 and i < group_of.shape[0]:
        wp.atomic_min(group_min_out, b, group_of[i], d)
    wp.atomic_min(min_out, b, d)
    if d < eta:
        wp.atomic_add(cost_out, b, hinge_cost(d, eta))
    if d < eta and want_grad != 0:
        # d(sd)/dp = sign * v/|v| (the outward direction from the surface).
        g = res.sign * v / wp.max(dist, 1.0e-9)
        wp.atomic_add(grad_c_out, b, i, hinge_slope(d, eta) * wp.quat_rotate(q, g))


@wp.kernel
def sphere_grad_to_dofs(
    # Model:
    sphere_body: wp.array(dtype=int),
    body_dof_mask: wp.array2d(dtype=int),  # (nbody, nv): dof moves the body
    dof_rot: wp.array(dtype=int),
    # In:
    centers: wp.array2d(dtype=wp.vec3),
    grad_c: wp.array2d(dtype=wp.vec3),
    dof_axis: wp.array2d(dtype=wp.vec3),
    dof_anchor: wp.array2d(dtype=wp.vec3),
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    grad_q_out: wp.array2d(dtype=float),  # (B, nv), zeroed by the caller
):
    """Joint-space gradient: sum over spheres of grad_c . (d centre / d dof), one thread per
    (row, sphere) adding its dofs' terms. Only spheres within the activation distance have a
    gradient, so nearly every thread returns at once."""
    b, s = wp.tid()
    if row_skipped(row_on, b):
        return
    g = grad_c[b, s]
    if g[0] == 0.0 and g[1] == 0.0 and g[2] == 0.0:
        return
    body = sphere_body[s]
    c = centers[b, s]
    for d in range(grad_q_out.shape[1]):
        if body_dof_mask[body, d] != 0:
            if dof_rot[d] != 0:
                wp.atomic_add(grad_q_out, b, d, wp.dot(g, wp.cross(dof_axis[b, d], c - dof_anchor[b, d])))
            else:
                wp.atomic_add(grad_q_out, b, d, wp.dot(g, dof_axis[b, d]))


@wp.kernel
def interpolate_waypoints(
    # In:
    traj: wp.array3d(dtype=float),  # (B, T, nq)
    substeps: int,
    # Out:
    out: wp.array3d(dtype=float),  # (B, (T - 1) * substeps + 1, nq)
):
    """Linear interpolation between waypoints (quaternions renormalised)."""
    b, t, k = wp.tid()
    T = traj.shape[1]
    seg = t // substeps
    a = float(t - seg * substeps) / float(substeps)
    if seg >= T - 1:
        seg = T - 2
        a = 1.0
    if T == 1:
        seg = 0
        a = 0.0
    nxt = wp.min(seg + 1, T - 1)
    out[b, t, k] = (1.0 - a) * traj[b, seg, k] + a * traj[b, nxt, k]


@wp.kernel
def renormalise_quats(
    # Model:
    quat_adr: wp.array(dtype=int),
    # In/Out:
    q: wp.array3d(dtype=float),
):
    b, t, n = wp.tid()
    a = quat_adr[n]
    w = q[b, t, a]
    x = q[b, t, a + 1]
    y = q[b, t, a + 2]
    z = q[b, t, a + 3]
    s = wp.sqrt(w * w + x * x + y * y + z * z)
    if s > 0.0:
        q[b, t, a] = w / s
        q[b, t, a + 1] = x / s
        q[b, t, a + 2] = y / s
        q[b, t, a + 3] = z / s


@wp.kernel
def combine_min(
    # In:
    min_self: wp.array(dtype=float),
    min_world: wp.array(dtype=float),
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    min_out: wp.array(dtype=float),
    hit_out: wp.array(dtype=wp.int8),
):
    b = wp.tid()
    if row_skipped(row_on, b):
        return
    d = wp.min(min_self[b], min_world[b])
    min_out[b] = d
    hit_out[b] = wp.int8(1) if d < 0.0 else wp.int8(0)


@wp.kernel
def reset_rows(
    cap: float,
    wcap: float,
    wcap_rows: wp.array(dtype=float),  # (B,) per-row world cap instead of wcap; empty = wcap
    want_grad: int,
    per_sphere: int,  # 1: reset the per-sphere minima too
    row_on: wp.array(dtype=int),  # (B,) the rows to reset (the others keep their results); empty = all
    # Out:
    min_self: wp.array(dtype=float),
    min_world: wp.array(dtype=float),
    cost: wp.array(dtype=float),
    grad_c: wp.array2d(dtype=wp.vec3),  # (B, S)
    sphere_min: wp.array2d(dtype=float),  # (B, S)
    grad_q: wp.array2d(dtype=float),  # (B, nv) (unread without want_grad)
):
    """The per-row accumulators of a query, reset in the rows it computes (a masked launch;
    launch dim (B, max(S, nv)), or (B, 1) where neither the per-sphere minima nor gradients
    are reset)."""
    b, s = wp.tid()
    if row_skipped(row_on, b):
        return
    w = wcap
    if wcap_rows.shape[0] > 0:
        w = wcap_rows[b]
    if s == 0:
        min_self[b] = cap
        min_world[b] = w
        cost[b] = 0.0
    if s < sphere_min.shape[1]:
        if per_sphere != 0:
            sphere_min[b, s] = w
        if want_grad != 0:
            grad_c[b, s] = wp.vec3(0.0)
    if want_grad != 0 and s < grad_q.shape[1]:
        grad_q[b, s] = 0.0


@wp.kernel
def shrink_radii(
    # Model:
    sphere_allowed: wp.array(dtype=int),  # (S,) 1 where the sphere's body may touch
    margin: float,
    # In:
    sphere_min: wp.array2d(dtype=float),  # (E, S) world distance of each sphere, one row per env
    # In/Out:
    radii: wp.array2d(dtype=float),  # (E, S)
):
    """Shrink allowed spheres that penetrate the world until they just clear it."""
    e, s = wp.tid()
    d = sphere_min[e, s]
    if sphere_allowed[s] != 0 and d < 0.0:
        radii[e, s] = wp.max(radii[e, s] + d - margin, 0.0)
