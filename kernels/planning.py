"""Warp kernels of the trajectory-sampling planners and the base path follower.

A candidate path of problem b, sample k is, for s in [0, 1] and each free variable j,

    x_j(s) = start_j + s (goal_j - start_j) + sum_m sin((m + 1) pi s) c[b, k, m, j]

(sine modes vanish at both ends, so every candidate starts and ends where it must, and the
curve is smooth with analytic derivatives). Sample 0 of every problem is the current mean
(the straight line on the first round): the best candidate is never lost.
"""

import warp as wp

from .collision import placed, quat_wxyz, root_pose

PI = wp.constant(3.14159265358979)


@wp.kernel
def sample_coeffs(mean: wp.array3d(dtype=float), sigma: wp.array(dtype=float), scale: float, seed: int,
                  keep_mean: int, coeffs: wp.array4d(dtype=float)):
    """coeffs[b, k] = mean[b] + N(0, (scale sigma_j / (m + 1))^2); with ``keep_mean``, k = 0
    is the mean itself."""
    b, k, m, j = wp.tid()
    c = mean[b, m, j]
    if k > 0 or keep_mean == 0:
        state = wp.rand_init(seed, ((b * coeffs.shape[1] + k) * coeffs.shape[2] + m) * coeffs.shape[3] + j)
        c = c + wp.randn(state) * scale * sigma[j] / float(m + 1)
    coeffs[b, k, m, j] = c


@wp.func
def path_value(a: float, g: float, s: float, coeffs: wp.array4d(dtype=float), b: int, k: int, j: int) -> float:
    x = a + s * (g - a)
    for m in range(coeffs.shape[2]):
        x += wp.sin(float(m + 1) * PI * s) * coeffs[b, k, m, j]
    return x


@wp.kernel
def joint_paths(q_start: wp.array2d(dtype=float), q_goal: wp.array2d(dtype=float),
                coeffs: wp.array4d(dtype=float), free_qadr: wp.array(dtype=int), lo: wp.array(dtype=float),
                hi: wp.array(dtype=float), s_of: wp.array2d(dtype=float),
                qpos: wp.array2d(dtype=float), violation: wp.array(dtype=float)):
    """Row (b, k, t) of qpos = q_start[b] with the free joints on path k at s_of[b, t]; the
    joint-limit excess [rad] goes to violation (the row itself is clamped into the limits)."""
    b, k, t = wp.tid()
    K = coeffs.shape[1]
    T = s_of.shape[1]
    row = (b * K + k) * T + t
    for i in range(qpos.shape[1]):
        qpos[row, i] = q_start[b, i]
    s = s_of[b, t]
    v = float(0.0)
    for j in range(free_qadr.shape[0]):
        a = free_qadr[j]
        x = path_value(q_start[b, a], q_goal[b, a], s, coeffs, b, k, j)
        v += wp.max(x - hi[j], 0.0) + wp.max(lo[j] - x, 0.0)
        qpos[row, a] = wp.clamp(x, lo[j], hi[j])
    violation[row] = v


@wp.kernel
def path_slope_bounds(q_start: wp.array2d(dtype=float), q_goal: wp.array2d(dtype=float),
                      coeffs: wp.array4d(dtype=float), free_qadr: wp.array(dtype=int), num_s: int,
                      d1: wp.array(dtype=float), d2: wp.array(dtype=float)):
    """Per problem b, path 0: the largest |dx_j/ds| (d1) and |d2x_j/ds2| (d2) over the free
    joints j and num_s evenly spaced s in [0, 1] (the time scaling's bounds)."""
    b = wp.tid()
    m1 = float(0.0)
    m2 = float(0.0)
    for i in range(num_s):
        s = float(i) / float(num_s - 1)
        for j in range(free_qadr.shape[0]):
            a = free_qadr[j]
            v = q_goal[b, a] - q_start[b, a]
            acc = float(0.0)
            for m in range(coeffs.shape[2]):
                w = float(m + 1) * PI
                c = coeffs[b, 0, m, j]
                v += w * wp.cos(w * s) * c
                acc -= w * w * wp.sin(w * s) * c
            m1 = wp.max(m1, wp.abs(v))
            m2 = wp.max(m2, wp.abs(acc))
    d1[b] = m1
    d2[b] = m2


@wp.kernel
def trapezoid_s(t_acc: wp.array(dtype=float), v_peak: wp.array(dtype=float), acc: wp.array(dtype=float),
                duration: wp.array(dtype=float), dt: float, s_out: wp.array2d(dtype=float)):
    """s at control tick k of problem b under a trapezoidal (or triangular) speed profile:
    accelerate at acc to v_peak, cruise, decelerate; 1 from the duration on."""
    b, k = wp.tid()
    t = float(k) * dt
    T = duration[b]
    ta = t_acc[b]
    a = acc[b]
    s = float(1.0)
    if t < T:
        if t < ta:
            s = 0.5 * a * t * t
        elif t <= T - ta:
            s = 0.5 * a * ta * ta + v_peak[b] * (t - ta)
        else:
            tr = wp.max(T - t, 0.0)
            s = 1.0 - 0.5 * a * tr * tr
        s = wp.clamp(s, 0.0, 1.0)
    s_out[b, k] = s


@wp.func
def route_at(route: wp.array2d(dtype=wp.vec2), route_s: wp.array2d(dtype=float), n: int, b: int,
             s: float) -> wp.vec2:
    """The point at arc-length fraction s of problem b's route (its n vertices)."""
    i = int(0)
    while i < n - 2 and route_s[b, i + 1] < s:
        i += 1
    s0 = route_s[b, i]
    u = wp.clamp((s - s0) / wp.max(route_s[b, i + 1] - s0, 1.0e-9), 0.0, 1.0)
    return route[b, i] + u * (route[b, i + 1] - route[b, i])


@wp.kernel
def base_paths(start: wp.array2d(dtype=float), goal: wp.array2d(dtype=float), coeffs: wp.array4d(dtype=float),
               posture: wp.array2d(dtype=float), legged: int, adr: wp.array(dtype=int),
               s_of: wp.array2d(dtype=float), route: wp.array2d(dtype=wp.vec2), route_s: wp.array2d(dtype=float),
               route_n: wp.array(dtype=int), qpos: wp.array2d(dtype=float), pose: wp.array2d(dtype=float)):
    """Row (b, k, t): the posture of problem b with its base at path k's pose [x, y, yaw, z]
    at s_of[b, t]. legged: base in the free joint (qpos 0..6, upright); else the slide/hinge
    joints at adr = (x, y, z, yaw). Where problem b has a route (``route_n[b]`` > 2 vertices,
    :func:`base_routes`; empty arrays: none), x and y follow it in place of the straight line
    (the sine modes added to it); yaw and z stay linear."""
    b, k, t = wp.tid()
    K = coeffs.shape[1]
    T = s_of.shape[1]
    row = (b * K + k) * T + t
    s = s_of[b, t]
    x = float(0.0)
    y = float(0.0)
    if route_n.shape[0] > 0 and route_n[b] > 2:
        p = route_at(route, route_s, route_n[b], b, s)
        x = p[0] + path_value(0.0, 0.0, s, coeffs, b, k, 0)
        y = p[1] + path_value(0.0, 0.0, s, coeffs, b, k, 1)
    else:
        x = path_value(start[b, 0], goal[b, 0], s, coeffs, b, k, 0)
        y = path_value(start[b, 1], goal[b, 1], s, coeffs, b, k, 1)
    yaw = path_value(start[b, 2], goal[b, 2], s, coeffs, b, k, 2)
    z = start[b, 3] + s * (goal[b, 3] - start[b, 3])
    for i in range(qpos.shape[1]):
        qpos[row, i] = posture[b, i]
    if legged != 0:
        qpos[row, 0] = x
        qpos[row, 1] = y
        qpos[row, 2] = z
        qpos[row, 3] = wp.cos(0.5 * yaw)
        qpos[row, 4] = 0.0
        qpos[row, 5] = 0.0
        qpos[row, 6] = wp.sin(0.5 * yaw)
    else:
        qpos[row, adr[0]] = x
        qpos[row, adr[1]] = y
        qpos[row, adr[2]] = z
        qpos[row, adr[3]] = yaw
    pose[row, 0] = x
    pose[row, 1] = y
    pose[row, 2] = yaw
    pose[row, 3] = z


# -- base routes: shortest paths around the obstacles' footprints ----------------------------
#
# Each obstacle (box, or object sphere as its bounding square) is a rectangle on the floor with
# a height range; the robot, in its walking posture and any heading, is a disc around its base
# axis whose radius for that obstacle is the farthest of its spheres that share the obstacle's
# height range (the reach). A route is the shortest polyline from start to goal whose segments
# keep every footprint at least its reach away: A* over the corners of the footprints grown by
# their reaches (the visibility graph). A route is a guide, not a certificate: the planner
# checks the paths along it sphere by sphere.

_UNUSED = wp.constant(-1.0)


@wp.kernel
def obstacle_footprints(box_pos: wp.array2d(dtype=wp.vec3), box_quat: wp.array2d(dtype=wp.vec4),
                        box_half: wp.array2d(dtype=wp.vec3), obj_centers: wp.array2d(dtype=wp.vec3),
                        obj_radii: wp.array2d(dtype=float), center: wp.array2d(dtype=wp.vec2),
                        axis: wp.array2d(dtype=wp.vec2), half: wp.array2d(dtype=wp.vec2),
                        z_range: wp.array2d(dtype=wp.vec2)):
    """Obstacle k of env e (the K boxes, then the object spheres) as a floor rectangle (centre,
    unit axis u, half extents along u and its normal) holding its projection, and its height
    range; half[e, k][0] = -1 marks an unused slot."""
    e, k = wp.tid()
    K = box_pos.shape[1]
    if k < K:
        h = box_half[e, k]
        if h[0] <= 0.0:
            half[e, k] = wp.vec2(_UNUSED, _UNUSED)
            return
        q = quat_wxyz(box_quat[e, k])
        ax = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
        ay = wp.quat_rotate(q, wp.vec3(0.0, 1.0, 0.0))
        az = wp.quat_rotate(q, wp.vec3(0.0, 0.0, 1.0))
        # The rectangle's axis: the most horizontal of the box's axes (its own x for a box on the floor).
        u = wp.vec2(ax[0], ax[1])
        if ay[0] * ay[0] + ay[1] * ay[1] > wp.dot(u, u) + 1.0e-6:
            u = wp.vec2(ay[0], ay[1])
        if az[0] * az[0] + az[1] * az[1] > wp.dot(u, u) + 1.0e-6:
            u = wp.vec2(az[0], az[1])
        u = wp.normalize(u)
        v = wp.vec2(-u[1], u[0])
        hu = (wp.abs(ax[0] * u[0] + ax[1] * u[1]) * h[0] + wp.abs(ay[0] * u[0] + ay[1] * u[1]) * h[1]
              + wp.abs(az[0] * u[0] + az[1] * u[1]) * h[2])
        hv = (wp.abs(ax[0] * v[0] + ax[1] * v[1]) * h[0] + wp.abs(ay[0] * v[0] + ay[1] * v[1]) * h[1]
              + wp.abs(az[0] * v[0] + az[1] * v[1]) * h[2])
        hz = wp.abs(ax[2]) * h[0] + wp.abs(ay[2]) * h[1] + wp.abs(az[2]) * h[2]
        p = box_pos[e, k]
        center[e, k] = wp.vec2(p[0], p[1])
        axis[e, k] = u
        half[e, k] = wp.vec2(hu, hv)
        z_range[e, k] = wp.vec2(p[2] - hz, p[2] + hz)
    else:
        r = obj_radii[e, k - K]
        if r <= 0.0:
            half[e, k] = wp.vec2(_UNUSED, _UNUSED)
            return
        c = obj_centers[e, k - K]
        center[e, k] = wp.vec2(c[0], c[1])
        axis[e, k] = wp.vec2(1.0, 0.0)
        half[e, k] = wp.vec2(r, r)
        z_range[e, k] = wp.vec2(c[2] - r, c[2] + r)


@wp.kernel
def obstacle_reach(centers: wp.array2d(dtype=wp.vec3), radii: wp.array2d(dtype=float),
                   row_env: wp.array(dtype=int), start: wp.array2d(dtype=float), goal: wp.array2d(dtype=float),
                   half: wp.array2d(dtype=wp.vec2), z_range: wp.array2d(dtype=wp.vec2), margin: wp.array(dtype=float),
                   scale: float, reach: wp.array2d(dtype=float)):
    """reach[b, k]: how far from its base axis problem b's robot (sphere ``centers`` at its
    start pose, the height moving linearly to the goal's) extends within obstacle k's height
    range, plus ``margin[b]``; 0: nothing of it shares that range (the obstacle is no obstacle)."""
    b, k = wp.tid()
    e = row_env[b]
    reach[b, k] = 0.0
    if half[e, k][0] < 0.0:
        return
    dz = goal[b, 3] - start[b, 3]
    lo = z_range[e, k][0]
    hi = z_range[e, k][1]
    base = wp.vec2(start[b, 0], start[b, 1])
    r_max = float(0.0)
    for s in range(centers.shape[1]):
        r = radii[e, s]
        if r > 0.0:
            c = centers[b, s]
            if c[2] + r + wp.max(dz, 0.0) > lo and c[2] - r + wp.min(dz, 0.0) < hi:
                r_max = wp.max(r_max, scale * wp.length(wp.vec2(c[0], c[1]) - base) + r)
    if r_max > 0.0:
        reach[b, k] = r_max + margin[b]


@wp.func
def footprint_dist(p: wp.vec2, c: wp.vec2, u: wp.vec2, h: wp.vec2) -> float:
    """Signed distance from p to the rectangle (centre c, axis u, half extents h)."""
    d = p - c
    lx = wp.abs(wp.dot(d, u)) - h[0]
    ly = wp.abs(u[0] * d[1] - u[1] * d[0]) - h[1]
    out = wp.length(wp.vec2(wp.max(lx, 0.0), wp.max(ly, 0.0)))
    if out > 0.0:
        return out
    return wp.max(lx, ly)


@wp.func
def point_segment_dist(p: wp.vec2, a: wp.vec2, b: wp.vec2) -> float:
    ab = b - a
    t = wp.clamp(wp.dot(p - a, ab) / wp.max(wp.dot(ab, ab), 1.0e-12), 0.0, 1.0)
    return wp.length(p - (a + t * ab))


@wp.func
def segment_footprint_dist(a: wp.vec2, b: wp.vec2, c: wp.vec2, u: wp.vec2, h: wp.vec2) -> float:
    """Distance from the segment ab to the rectangle (0 where they meet): slab clipping for the
    intersection, else the nearest of the segment's ends and the rectangle's corners."""
    la = wp.vec2(wp.dot(a - c, u), u[0] * (a[1] - c[1]) - u[1] * (a[0] - c[0]))
    lb = wp.vec2(wp.dot(b - c, u), u[0] * (b[1] - c[1]) - u[1] * (b[0] - c[0]))
    dl = lb - la
    t0 = float(0.0)
    t1 = float(1.0)
    meets = int(1)
    for i in range(2):
        if wp.abs(dl[i]) < 1.0e-12:
            if wp.abs(la[i]) > h[i]:
                meets = 0
        else:
            ta = (-h[i] - la[i]) / dl[i]
            tb = (h[i] - la[i]) / dl[i]
            t0 = wp.max(t0, wp.min(ta, tb))
            t1 = wp.min(t1, wp.max(ta, tb))
    if meets == 1 and t0 <= t1:
        return 0.0
    d = wp.min(footprint_dist(a, c, u, h), footprint_dist(b, c, u, h))
    for i in range(4):
        sx = float(2 * (i % 2) - 1)
        sy = float(2 * (i // 2) - 1)
        d = wp.min(d, point_segment_dist(wp.vec2(sx * h[0], sy * h[1]), la, lb))
    return d


@wp.func
def route_node(b: int, e: int, n: int, start: wp.array2d(dtype=float), goal: wp.array2d(dtype=float),
               center: wp.array2d(dtype=wp.vec2), axis: wp.array2d(dtype=wp.vec2), half: wp.array2d(dtype=wp.vec2),
               reach: wp.array2d(dtype=float)) -> wp.vec2:
    """Node n of problem b's graph: 0 the start, 1 the goal, 2 + 4 k + i corner i of obstacle
    k's footprint grown by its reach (and 1 mm)."""
    if n == 0:
        return wp.vec2(start[b, 0], start[b, 1])
    if n == 1:
        return wp.vec2(goal[b, 0], goal[b, 1])
    k = (n - 2) // 4
    i = (n - 2) % 4
    u = axis[e, k]
    w = reach[b, k] + 1.0e-3
    h = half[e, k]
    sx = float(2 * (i % 2) - 1)
    sy = float(2 * (i // 2) - 1)
    return center[e, k] + (sx * (h[0] + w)) * u + (sy * (h[1] + w)) * wp.vec2(-u[1], u[0])


@wp.func
def route_edge_ok(b: int, e: int, m: int, n: int, pm: wp.vec2, pn: wp.vec2, center: wp.array2d(dtype=wp.vec2),
                  axis: wp.array2d(dtype=wp.vec2), half: wp.array2d(dtype=wp.vec2),
                  reach: wp.array2d(dtype=float)) -> int:
    """The segment between nodes m and n keeps every obstacle its reach away. A start or goal
    already nearer an obstacle (the robot stands at a table) may come no nearer to it."""
    for k in range(reach.shape[1]):
        need = reach[b, k]
        if need > 0.0:
            c = center[e, k]
            u = axis[e, k]
            h = half[e, k]
            if m <= 1:
                need = wp.min(need, footprint_dist(pm, c, u, h) - 1.0e-4)
            if n <= 1:
                need = wp.min(need, footprint_dist(pn, c, u, h) - 1.0e-4)
            if need > 0.0:
                if segment_footprint_dist(pm, pn, c, u, h) < need:
                    return 0
    return 1


@wp.kernel
def base_routes(start: wp.array2d(dtype=float), goal: wp.array2d(dtype=float), row_env: wp.array(dtype=int),
                center: wp.array2d(dtype=wp.vec2), axis: wp.array2d(dtype=wp.vec2), half: wp.array2d(dtype=wp.vec2),
                reach: wp.array2d(dtype=float), pos: wp.array2d(dtype=wp.vec2), cost: wp.array2d(dtype=float),
                prev: wp.array2d(dtype=int), state: wp.array2d(dtype=int), route: wp.array2d(dtype=wp.vec2),
                route_s: wp.array2d(dtype=float), route_n: wp.array(dtype=int), retry: int):
    """Problem b's shortest route (A*, straight-line heuristic, edges tested as they are
    relaxed) into route[b, :route_n[b]] with its arc-length fractions; route_n 0 where the
    straight line is the route, -1 where none exists. ``retry``: only the rows left at -1 by
    an earlier launch are searched (with other reaches). pos, cost, prev, state: (B, 2 + 4 K)
    scratch."""
    b = wp.tid()
    if retry != 0 and route_n[b] != -1:
        return
    e = row_env[b]
    NN = pos.shape[1]
    for n in range(NN):
        p = route_node(b, e, n, start, goal, center, axis, half, reach)
        pos[b, n] = p
        cost[b, n] = 1.0e30
        prev[b, n] = -1
        ok = int(1)
        if n > 1:
            k = (n - 2) // 4
            if reach[b, k] <= 0.0:
                ok = 0
            else:
                for j in range(reach.shape[1]):
                    if j != k and reach[b, j] > 0.0:
                        if footprint_dist(p, center[e, j], axis[e, j], half[e, j]) < reach[b, j]:
                            ok = 0
        state[b, n] = ok - 1  # 0 open, -1 unusable, 1 closed
    cost[b, 0] = 0.0
    pg = pos[b, 1]
    found = int(0)
    for it in range(NN):
        if found == 0:
            best = int(-1)
            bf = float(1.0e30)
            for n in range(NN):
                if state[b, n] == 0 and cost[b, n] < 1.0e29:
                    f = cost[b, n] + wp.length(pos[b, n] - pg)
                    if f < bf:
                        bf = f
                        best = n
            if best < 0:
                found = -1
            elif best == 1:
                found = 1
            else:
                state[b, best] = 1
                pu = pos[b, best]
                gu = cost[b, best]
                for n in range(NN):
                    if state[b, n] == 0:
                        pn = pos[b, n]
                        g = gu + wp.length(pn - pu)
                        if g < cost[b, n]:
                            if route_edge_ok(b, e, best, n, pu, pn, center, axis, half, reach) == 1:
                                cost[b, n] = g
                                prev[b, n] = best
    route_n[b] = 0
    if found != 1:
        route_n[b] = -1
    else:
        count = int(0)
        n = int(1)
        while n >= 0:
            count += 1
            n = prev[b, n]
        if count > 2:
            i = count - 1
            n = int(1)
            while n >= 0:
                route[b, i] = pos[b, n]
                route_s[b, i] = cost[b, n] / wp.max(cost[b, 1], 1.0e-9)
                i -= 1
                n = prev[b, n]
            route_n[b] = count


@wp.func
def sphere_clear(r: int, s: int, ca: float, cb: float, centers: wp.array2d(dtype=wp.vec3),
                 local: wp.array2d(dtype=wp.vec3), per: int, pa: wp.vec3, qa: wp.quat, pb: wp.vec3, qb: wp.quat,
                 resolution: float, sag: float, margin: float) -> int:
    """segment_clear's test of one sphere with end clearances ca (row r - 1) and cb (row r)."""
    chord = wp.length(placed(r, s, centers, local, per, pb, qb) - placed(r - 1, s, centers, local, per, pa, qa))
    if chord > resolution and 0.5 * (ca + cb - chord) - sag < margin:
        return 0
    return 1


@wp.kernel
def segment_clear(centers: wp.array2d(dtype=wp.vec3), radii: wp.array2d(dtype=float),
                  sphere_min: wp.array2d(dtype=float), row_env: wp.array(dtype=int), qpos: wp.array2d(dtype=float),
                  free_qadr: wp.array(dtype=int), lever: wp.array(dtype=float), T: int, margin: float,
                  resolution: float, caps: wp.array(dtype=float), group_min: wp.array2d(dtype=float),
                  group_start: wp.array(dtype=int), local: wp.array2d(dtype=wp.vec3),
                  body_pos: wp.array2d(dtype=wp.vec3), body_quat: wp.array2d(dtype=wp.vec4), root: int, per: int,
                  alive: wp.array(dtype=int), seg_ok: wp.array(dtype=int)):
    """seg_ok[r]: the segment from checked point r - 1 to r cannot hide a world collision.

    Per sphere: it moved at most ``resolution`` (consecutive spheres overlap, nothing passes
    between them), or its clearances at the two ends, c_a and c_b, satisfy
    (c_a + c_b - chord) / 2 - sag >= margin. Signed distance is 1-Lipschitz in the centre, so
    at a fraction u along the chord it is at least max(c_a - u chord, c_b - (1 - u) chord),
    never less than the mean of the two, (c_a + c_b - chord) / 2; sag <= lever * (sum |dx|)^2 / 8
    bounds how far the sphere's arc bulges from the chord, summed over the rotations (lever > 0;
    lever 0 marks a translation ahead of every rotation in the chain, such as the base's x and
    y, which moves every sphere along a straight line). (One end near an obstacle is fine
    when the other is far enough: a start 5 cm from a table does not force fine steps.)
    ``caps`` (rows,): the world caps of segment_caps, with the launch's ``group_min`` (empty:
    exact clearances in ``sphere_min``): a group at its cap at both ends passes by their
    construction, so neither its spheres' minima nor their centres are read; held-object
    slots (past the groups) are read one by one. ``local``, ``body_pos``, ``body_quat``,
    ``root``, ``per``: a rigid sweep's centres (collision.placed); an empty ``local`` reads
    ``centers``. ``alive`` (candidates,): 0 marks a candidate the coarse pass rejected (its
    other points were not computed), whose segments fail unread; empty: every candidate."""
    r = wp.tid()
    if r % T == 0:
        seg_ok[r] = 1
        return
    if alive.shape[0] > 0:
        if alive[r / T] == 0:
            seg_ok[r] = 0
            return
    turn = float(0.0)
    lev = float(0.0)
    for j in range(free_qadr.shape[0]):
        if lever[j] > 0.0:  # a rotation (translations before every rotation bend no path)
            turn += wp.abs(qpos[r, free_qadr[j]] - qpos[r - 1, free_qadr[j]])
            lev = wp.max(lev, lever[j])
    sag = lev * turn * turn / 8.0
    e = row_env[r]
    ok = int(1)
    pa, qa = root_pose(r - 1, local, body_pos, body_quat, root)
    pb, qb = root_pose(r, local, body_pos, body_quat, root)
    if caps.shape[0] == 0:
        for s in range(radii.shape[1]):
            if radii[e, s] > 0.0:
                ok = wp.min(ok, sphere_clear(r, s, sphere_min[r - 1, s], sphere_min[r, s], centers, local, per,
                                             pa, qa, pb, qb, resolution, sag, margin))
        seg_ok[r] = ok
        return
    wa = caps[r - 1]
    wb = caps[r]
    G = group_min.shape[1]
    for g in range(G):
        ga = group_min[r - 1, g]
        gb = group_min[r, g]
        if ga < wa or gb < wb:
            for s in range(group_start[g], group_start[g + 1]):
                if radii[e, s] > 0.0:
                    ca = wa
                    if ga < wa:
                        ca = wp.min(sphere_min[r - 1, s], wa)
                    cb = wb
                    if gb < wb:
                        cb = wp.min(sphere_min[r, s], wb)
                    ok = wp.min(ok, sphere_clear(r, s, ca, cb, centers, local, per, pa, qa, pb, qb, resolution,
                                                 sag, margin))
    for s in range(group_start[G], radii.shape[1]):
        if radii[e, s] > 0.0:
            ok = wp.min(ok, sphere_clear(r, s, wp.min(sphere_min[r - 1, s], wa), wp.min(sphere_min[r, s], wb),
                                         centers, local, per, pa, qa, pb, qb, resolution, sag, margin))
    seg_ok[r] = ok


@wp.kernel
def segment_caps(qpos: wp.array2d(dtype=float), qadr: wp.array(dtype=int), lever: wp.array(dtype=float), T: int,
                 margin: float, eta: float, caps_out: wp.array(dtype=float)):
    """caps_out[r]: a world cap for checked point r under which segment_clear decides both of
    its segments as with exact clearances, so the world query may skip whatever lies farther.

    A segment's test reads c_a + c_b >= 2 (margin + sag) + chord at every sphere (c the end
    clearances). Capping an end at W >= margin + 2 sag + chord_max changes no outcome where
    both ends clear the margin (the capped end alone then passes it; a point below the margin
    fails its path anyway). chord_max <= sum_j reach_j |dq_j| (a joint moves no sphere farther
    than its lever times its change; a translation, lever 0, by its change); sag as in
    segment_clear. Never below eta (the cost needs that far), plus 1 mm for rounding."""
    r = wp.tid()
    t = r % T
    w = eta
    for side in range(2):
        a = r - 1 + side  # the segment from row a to row a + 1
        if (side == 0 and t > 0) or (side == 1 and t < T - 1):
            turn = float(0.0)
            lev = float(0.0)
            chord = float(0.0)
            for j in range(qadr.shape[0]):
                dq = wp.abs(qpos[a + 1, qadr[j]] - qpos[a, qadr[j]])
                if lever[j] > 0.0:
                    turn += dq
                    lev = wp.max(lev, lever[j])
                    chord += lever[j] * dq
                else:
                    chord += dq
            w = wp.max(w, margin + 0.25 * lev * turn * turn + chord)
    caps_out[r] = w + 1.0e-3


@wp.kernel
def score_paths(min_dist: wp.array(dtype=float), cost: wp.array(dtype=float), violation: wp.array(dtype=float),
                qpos: wp.array2d(dtype=float), free_qadr: wp.array(dtype=int), weight: wp.array(dtype=float),
                seg_ok: wp.array(dtype=int), coeffs: wp.array4d(dtype=float), T: int, margin: float, smooth_weight: float,
                collision_weight: float, alive: wp.array(dtype=int), coarse: wp.array(dtype=int),
                traj_min: wp.array2d(dtype=float), traj_score: wp.array2d(dtype=float),
                traj_ok: wp.array2d(dtype=int)):
    """Per candidate (b, k): minimum distance along it, feasibility and a score = weighted path
    length + smoothness + collision cost.

    Feasible: within limits, clear by ``margin`` at every checked point, and every segment
    between checked points swept clear of the world (``seg_ok``, see segment_clear). A
    candidate the coarse pass rejected (``alive`` 0; empty: none was) is infeasible, its
    minimum taken over its ``coarse`` points, the only ones computed (the score of an
    infeasible candidate is never compared)."""
    b, k = wp.tid()
    K = coeffs.shape[1]
    base = (b * K + k) * T
    if alive.shape[0] > 0:
        if alive[b * K + k] == 0:
            low = float(1.0e9)
            for t in range(T):
                if coarse[base + t] != 0:
                    low = wp.min(low, min_dist[base + t])
            traj_min[b, k] = low
            traj_score[b, k] = 1.0e9
            traj_ok[b, k] = 0
            return
    dmin = float(1.0e9)
    length = float(0.0)
    col = float(0.0)
    viol = float(0.0)
    swept = int(1)
    for t in range(T):
        r = base + t
        dmin = wp.min(dmin, min_dist[r])
        col += cost[r]
        viol += violation[r]
        if t > 0:
            step = float(0.0)
            for j in range(free_qadr.shape[0]):
                d = qpos[r, free_qadr[j]] - qpos[r - 1, free_qadr[j]]
                step += weight[j] * d * d
            length += wp.sqrt(step)
            if seg_ok[r] == 0:
                swept = 0
    smooth = float(0.0)
    for m in range(coeffs.shape[2]):
        for j in range(coeffs.shape[3]):
            c = coeffs[b, k, m, j] * float(m + 1)
            smooth += c * c
    traj_min[b, k] = dmin
    traj_score[b, k] = length + smooth_weight * smooth + collision_weight * col + 100.0 * viol
    ok = int(0)
    if dmin >= margin and viol <= 0.0 and swept == 1:
        ok = 1
    traj_ok[b, k] = ok


@wp.kernel
def coarse_survivors(min_dist: wp.array(dtype=float), violation: wp.array(dtype=float), coarse: wp.array(dtype=int),
                     T: int, margin: float, alive: wp.array(dtype=int), fine_on: wp.array(dtype=int)):
    """The first pass of a two-pass check, per candidate c (rows c * T .. c * T + T - 1):
    alive[c] = 1 where every point marked in ``coarse`` (computed) clears ``margin`` and no
    point leaves the limits (``violation``, computed for all); fine_on marks the other points
    of the candidates alive, the second pass's rows (a candidate colliding at a coarse point
    costs no more)."""
    c = wp.tid()
    base = c * T
    ok = int(1)
    for t in range(T):
        r = base + t
        if violation[r] > 0.0 or (coarse[r] != 0 and min_dist[r] < margin):
            ok = 0
    alive[c] = ok
    for t in range(T):
        r = base + t
        fine_on[r] = ok * int(coarse[r] == 0)


@wp.kernel
def select_best(traj_min: wp.array2d(dtype=float), traj_score: wp.array2d(dtype=float),
                traj_ok: wp.array2d(dtype=int), coeffs: wp.array4d(dtype=float),
                best_score: wp.array(dtype=float), best_ok: wp.array(dtype=int), best_min: wp.array(dtype=float),
                mean: wp.array3d(dtype=float)):
    """Keep, per problem, the best candidate so far: feasible before infeasible, then by score
    (infeasible ones by the largest clearance), over one chunk of samples."""
    b = wp.tid()
    K = traj_score.shape[1]
    pick = int(-1)
    ok = best_ok[b]
    score = best_score[b]
    dmin = best_min[b]
    for k in range(K):
        s = traj_score[b, k]
        o = traj_ok[b, k]
        better = False
        if o > ok:
            better = True
        elif o == ok:
            if o == 1:
                better = s < score
            else:
                better = traj_min[b, k] > dmin
        if better:
            pick = k
            ok = o
            score = s
            dmin = traj_min[b, k]
    if pick >= 0:
        best_score[b] = score
        best_ok[b] = ok
        best_min[b] = dmin
        for m in range(mean.shape[1]):
            for j in range(mean.shape[2]):
                mean[b, m, j] = coeffs[b, pick, m, j]


@wp.func
def wrap_angle(a: float) -> float:
    return wp.atan2(wp.sin(a), wp.cos(a))


@wp.kernel
def follow_paths(path: wp.array3d(dtype=float), n_wp: wp.array(dtype=int), pose: wp.array2d(dtype=float),
                 lookahead: float, vx_min: float, vx_max: float, vy_max: float, yaw_rate_max: float,
                 kp_pos: float, kp_yaw: float, tol_pos: float, tol_yaw: float, min_speed: float,
                 min_yaw_rate: float, progress: wp.array(dtype=int), command: wp.array2d(dtype=float), done: wp.array(dtype=int)):
    """Pure pursuit on waypoints [x, y, yaw, z] from the measured base pose [x, y, yaw, z]:
    command [vx, vy (heading frame), yaw_rate, z] within the policy's ranges, done on arrival."""
    e = wp.tid()
    n = n_wp[e]
    px = pose[e, 0]
    py = pose[e, 1]
    pyaw = pose[e, 2]
    if n <= 0:
        command[e, 0] = 0.0
        command[e, 1] = 0.0
        command[e, 2] = 0.0
        command[e, 3] = pose[e, 3]
        done[e] = 1
        return
    # Progress only moves forward: the closest waypoint at or after the last one.
    p = progress[e]
    best = float(1.0e9)
    bi = p
    for i in range(p, n):
        dx = path[e, i, 0] - px
        dy = path[e, i, 1] - py
        d = dx * dx + dy * dy
        if d < best:
            best = d
            bi = i
        if d > best + 4.0 * lookahead * lookahead:
            break
    p = bi
    progress[e] = p
    # Target: the first waypoint a lookahead away, else the last.
    ti = n - 1
    for i in range(p, n):
        dx = path[e, i, 0] - px
        dy = path[e, i, 1] - py
        if dx * dx + dy * dy >= lookahead * lookahead:
            ti = i
            break
    lx = path[e, n - 1, 0] - px
    ly = path[e, n - 1, 1] - py
    dist_end = wp.sqrt(lx * lx + ly * ly)
    yaw_end = wrap_angle(path[e, n - 1, 2] - pyaw)
    if dist_end <= tol_pos and wp.abs(yaw_end) <= tol_yaw:
        command[e, 0] = 0.0
        command[e, 1] = 0.0
        command[e, 2] = 0.0
        command[e, 3] = path[e, n - 1, 3]
        done[e] = 1
        return
    done[e] = 0
    tx = path[e, ti, 0] - px
    ty = path[e, ti, 1] - py
    dt = wp.sqrt(tx * tx + ty * ty)
    speed = wp.min(kp_pos * dist_end, vx_max)
    if dist_end > tol_pos:  # (a leg policy barely steps for a small command: at least min_speed)
        speed = wp.max(speed, wp.min(min_speed, vx_max))
    vwx = float(0.0)
    vwy = float(0.0)
    if dt > 1.0e-6:
        vwx = tx / dt * speed
        vwy = ty / dt * speed
    c = wp.cos(pyaw)
    s = wp.sin(pyaw)
    vx = c * vwx + s * vwy
    vy = -s * vwx + c * vwy
    # Scale (keeping the direction) into the trained command box.
    f = float(1.0)
    if vx > vx_max:
        f = wp.min(f, vx_max / vx)
    if vx < vx_min:
        f = wp.min(f, vx_min / vx)
    if wp.abs(vy) > vy_max:
        f = wp.min(f, vy_max / wp.abs(vy))
    yaw_t = path[e, ti, 2]
    if ti == n - 1:
        yaw_t = path[e, n - 1, 2]
    yerr = wrap_angle(yaw_t - pyaw)
    wz = wp.clamp(kp_yaw * yerr, -yaw_rate_max, yaw_rate_max)
    if ti == n - 1 and wp.abs(yaw_end) > tol_yaw and wp.abs(wz) < min_yaw_rate:
        wz = wp.sign(yerr) * wp.min(min_yaw_rate, yaw_rate_max)
    command[e, 0] = vx * f
    command[e, 1] = vy * f
    command[e, 2] = wz
    command[e, 3] = path[e, ti, 3]
