"""Sphere-fitting kernels: shrinking medial balls and greedy coverage."""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def shrinking_ball(
    # Model:
    mesh: wp.uint64,
    # In:
    points: wp.array(dtype=wp.vec3),
    inward: wp.array(dtype=wp.vec3),  # unit inward normals at points
    r_init: float,
    r_min: float,
    iterations: int,
    # Out:
    centers_out: wp.array(dtype=wp.vec3),
    radii_out: wp.array(dtype=float),
):
    """Largest ball tangent to the surface at a point (centre on the inward normal) that
    holds no other surface point: shrink it onto the nearest other surface point until empty
    (the shrinking-ball medial-axis construction, with exact mesh closest-point queries)."""
    i = wp.tid()
    p = points[i]
    n = inward[i]
    r = r_init
    for _ in range(iterations):
        c = p + n * r
        q = wp.mesh_query_point_no_sign(mesh, c, r * 2.0 + 1.0)
        if not q.result:
            break
        x = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        d = wp.length(c - x)
        if d >= r * 0.999:
            break  # the ball holds no surface point closer than its radius: done
        # The ball through p, tangent there, and through x has radius |x - p|^2 / (2 n.(x - p)).
        dx = x - p
        denom = 2.0 * wp.dot(n, dx)
        if denom <= 1.0e-9:
            break
        r_new = wp.dot(dx, dx) / denom
        if r_new >= r:
            break
        r = wp.max(r_new, r_min)
        if r <= r_min:
            break
    centers_out[i] = p + n * r
    radii_out[i] = r


@wp.kernel
def coverage_gain(
    # In:
    candidates: wp.array(dtype=wp.vec3),
    cand_radii: wp.array(dtype=float),
    samples: wp.array(dtype=wp.vec3),
    covered: wp.array(dtype=int),  # (S,) 1 once a chosen sphere holds the sample
    # Out:
    gain_out: wp.array(dtype=int),  # (K,) uncovered samples each candidate would cover
):
    """Uncovered surface samples inside each candidate sphere."""
    k = wp.tid()
    c = candidates[k]
    r2 = cand_radii[k] * cand_radii[k]
    g = int(0)
    for s in range(samples.shape[0]):
        if covered[s] == 0:
            d = samples[s] - c
            if wp.dot(d, d) <= r2:
                g += 1
    gain_out[k] = g


@wp.kernel
def mark_covered(
    # In:
    center: wp.vec3,
    radius: float,
    samples: wp.array(dtype=wp.vec3),
    # In/Out:
    covered: wp.array(dtype=int),
):
    """Mark the samples inside one chosen sphere as covered."""
    s = wp.tid()
    d = samples[s] - center
    if wp.dot(d, d) <= radius * radius:
        covered[s] = 1


@wp.kernel
def sphere_protrusion(
    # Model:
    mesh: wp.uint64,
    # In:
    points: wp.array(dtype=wp.vec3),  # points on the spheres' surfaces
    # Out:
    outside_out: wp.array(dtype=float),  # distance outside the mesh (0 inside)
):
    """How far each sphere-surface point lies outside the (watertight) mesh."""
    i = wp.tid()
    p = points[i]
    q = wp.mesh_query_point_sign_normal(mesh, p, 1.0e6, 1.0e-3)
    d = float(0.0)
    if q.result:
        x = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        if q.sign > 0.0:
            d = wp.length(p - x)
    outside_out[i] = d


@wp.kernel
def voxel_occupancy(
    # Model:
    mesh: wp.uint64,  # built with support_winding_number=True
    origin: wp.vec3,
    pitch: float,
    band: float,
    # Out:
    occ_out: wp.array3d(dtype=wp.int8),
):
    """1 where a voxel centre is inside the mesh (winding number > 0.5, so overlapping
    shells count once) or within ``band`` of its surface (thin covers and plates)."""
    i, j, k = wp.tid()
    p = origin + wp.vec3(float(i), float(j), float(k)) * pitch
    q = wp.mesh_query_point_sign_winding_number(mesh, p, 1.0e6, 2.0, 0.5)
    v = wp.int8(0)
    if q.result:
        x = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        if q.sign < 0.0 or wp.length(p - x) <= band:
            v = wp.int8(1)
    occ_out[i, j, k] = v
