"""Whole-body IK kernels: variables <-> qpos, LM normal equations, damped Cholesky steps.

A problem row has nx variables x: hinge joint angles, and the locomotion group (base x, y,
yaw, pelvis height z). ``var_kind`` says how each variable enters qpos and the Jacobian:
0 hinge/slide joint (qpos address and dof), 1/2/3 base x/y/z, 4 base yaw.
"""

import warp as wp

from .fk import dof_column, row_skipped

wp.set_module_options({"enable_backward": False})

VAR_JOINT = wp.constant(0)
VAR_BASE_X = wp.constant(1)
VAR_BASE_Y = wp.constant(2)
VAR_BASE_Z = wp.constant(3)
VAR_BASE_YAW = wp.constant(4)

# The LM step factorises a row's damped system in a thread-local packed triangle (local memory:
# the thread's own writes read back from L1 where they can, where a global scratch went to L2
# and back per entry) of at most NX_MAX variables; WholeBodyIK checks its robot's count.
NX_MAX = 24
VecNX = wp.types.vector(length=NX_MAX, dtype=wp.float32)
VecTri = wp.types.vector(length=NX_MAX * (NX_MAX + 1) // 2, dtype=wp.float32)  # a packed lower triangle


@wp.func
def _tri(i: int, j: int) -> int:
    """Index of entry (i, j), j <= i, of a packed lower triangle."""
    return i * (i + 1) // 2 + j


@wp.func
def _q(w: float, x: float, y: float, z: float) -> wp.quat:
    return wp.quat(x, y, z, w)


@wp.func
def _yaw_of(w: float, x: float, y: float, z: float) -> float:
    f = wp.quat_rotate(wp.normalize(_q(w, x, y, z)), wp.vec3(1.0, 0.0, 0.0))
    return wp.atan2(f[1], f[0])


@wp.kernel
def ik_vars_to_qpos(
    # Model:
    var_kind: wp.array(dtype=int),  # (nx,)
    var_qadr: wp.array(dtype=int),  # (nx,) qpos address of joint variables (or base joint)
    free_base: int,  # 1: legged (free joint at qpos 0..6), 0: floating (base joints)
    loco_free: int,  # 1 when the locomotion group moves in this stage (else q0's base and legs stay)
    leg_qadr: wp.array(dtype=int),  # (L,) qpos addresses the height table drives
    leg_table: wp.array2d(dtype=float),  # (H, L) leg joint values per table height
    table_z0: float,
    table_dz: float,
    # In:
    x: wp.array2d(dtype=float),  # (R, nx)
    q0: wp.array2d(dtype=float),  # (P, nq)
    row_problem: wp.array(dtype=int),  # (R,)
    row_on: wp.array(dtype=int),  # (R,) 0 = leave this row as it is (solved or converged)
    # Out:
    qpos_out: wp.array2d(dtype=float),  # (R, nq)
):
    """qpos of each row: its problem's q0 with the variables written in (legs from the table)."""
    r = wp.tid()
    if row_skipped(row_on, r):
        return
    p = row_problem[r]
    nq = q0.shape[1]
    for k in range(nq):
        qpos_out[r, k] = q0[p, k]
    nx = var_kind.shape[0]
    yaw = float(0.0)
    has_yaw = int(0)
    z = float(0.0)
    has_z = int(0)
    for v in range(nx):
        kind = var_kind[v]
        if kind == VAR_JOINT:
            qpos_out[r, var_qadr[v]] = x[r, v]
        elif loco_free == 0:
            continue
        elif kind == VAR_BASE_YAW:
            yaw = x[r, v]
            has_yaw = 1
            if free_base == 0:
                qpos_out[r, var_qadr[v]] = yaw
        else:
            if free_base != 0:
                qpos_out[r, kind - VAR_BASE_X] = x[r, v]
            else:
                qpos_out[r, var_qadr[v]] = x[r, v]
            if kind == VAR_BASE_Z:
                z = x[r, v]
                has_z = 1
    if free_base != 0 and has_yaw != 0:
        # Keep q0's roll/pitch (tilt) and replace its yaw: q = q_yaw(new) * q_tilt.
        q = wp.normalize(_q(q0[p, 3], q0[p, 4], q0[p, 5], q0[p, 6]))
        yaw0 = _yaw_of(q0[p, 3], q0[p, 4], q0[p, 5], q0[p, 6])
        tilt = wp.mul(wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), -yaw0), q)
        qn = wp.mul(wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), yaw), tilt)
        qpos_out[r, 3] = qn[3]
        qpos_out[r, 4] = qn[0]
        qpos_out[r, 5] = qn[1]
        qpos_out[r, 6] = qn[2]
    if free_base != 0 and has_z != 0 and leg_qadr.shape[0] > 0:
        H = leg_table.shape[0]
        f = wp.clamp((z - table_z0) / table_dz, 0.0, float(H - 1))
        i0 = wp.min(int(f), H - 2)
        a = f - float(i0)
        for k in range(leg_qadr.shape[0]):
            qpos_out[r, leg_qadr[k]] = (1.0 - a) * leg_table[i0, k] + a * leg_table[i0 + 1, k]


@wp.func
def _rot_error(qt: wp.quat, qc: wp.quat) -> wp.vec3:
    """World-frame rotation vector taking the current orientation qc to the target qt."""
    e = wp.mul(qt, wp.quat_inverse(qc))
    w = e[3]
    v = wp.vec3(e[0], e[1], e[2])
    if w < 0.0:
        w = -w
        v = -v
    s = wp.length(v)
    if s < 1.0e-9:
        return 2.0 * v
    return (2.0 * wp.atan2(s, w) / s) * v


@wp.func
def _pelvis_z_in_body(q: wp.vec4) -> wp.vec3:
    """World z in the frame of a pelvis with orientation q (wxyz)."""
    return wp.quat_rotate_inv(_q(q[0], q[1], q[2], q[3]), wp.vec3(0.0, 0.0, 1.0))


@wp.func
def _dof_to_var(kind: int, free_base: int, ez: wp.vec3, v3: float, v4: float, v5: float, vd: float) -> float:
    """A dof-space quantity for one IK variable: its own dof's entry ``vd``, or for the yaw of a
    free base the world-z turn in the free joint's body-frame angular dofs (v3, v4, v5)."""
    if kind == VAR_BASE_YAW and free_base != 0:
        return ez[0] * v3 + ez[1] * v4 + ez[2] * v5
    return vd


@wp.kernel
def ik_var_jacobian(
    # Model:
    var_kind: wp.array(dtype=int),
    var_dof: wp.array(dtype=int),  # (nx,) dof column of joint / floating-base variables
    free_base: int,
    dof_rot: wp.array(dtype=int),  # (nv,) 1 for rotational dofs
    site_dof_mask: wp.array2d(dtype=int),  # (nsite, nv): the dof moves the site
    # In:
    target_site: wp.array(dtype=int),  # (T,)
    site_pos: wp.array2d(dtype=wp.vec3),  # (R, nsite) from FK
    dof_axis: wp.array2d(dtype=wp.vec3),  # (R, nv) world axis of each dof
    dof_anchor: wp.array2d(dtype=wp.vec3),  # (R, nv) world anchor
    free_idx: wp.array(dtype=int),  # (nf,) the variables to differentiate (launch dim (T, nf, R))
    row_on: wp.array(dtype=int),  # (R,) 0 = leave this row as it is (solved or converged)
    # Out:
    jx_out: wp.array4d(dtype=float),  # (T, 6, nx, R): position rows, then rotation rows; rows last (coalesced)
):
    """Jacobian of each target w.r.t. one IK variable, from the FK's dof axes and anchors: a
    dof's column, or for the yaw of a free base a turn about world z through the pelvis."""
    t, vi, r = wp.tid()
    if row_skipped(row_on, r):
        return
    v = free_idx[vi]
    s = target_site[t]
    d = var_dof[v]
    jp, jr = dof_column(dof_rot, site_dof_mask, s, d, site_pos[r, s], dof_axis[r, d], dof_anchor[r, d])
    if var_kind[v] == VAR_BASE_YAW and free_base != 0:
        jr = wp.vec3(0.0, 0.0, 1.0)  # every site rides on the root
        jp = wp.cross(jr, site_pos[r, s] - dof_anchor[r, 3])
    for k in range(3):
        jx_out[t, k, v, r] = jp[k]
        jx_out[t, 3 + k, v, r] = jr[k]


@wp.kernel
def ik_normal_equations(
    # In:
    row_problem: wp.array(dtype=int),
    site_pos: wp.array2d(dtype=wp.vec3),  # (R, nsite) from FK
    site_quat: wp.array2d(dtype=wp.vec4),  # (R, nsite) wxyz
    target_site: wp.array(dtype=int),  # (T,) site index of each target slot
    jx: wp.array4d(dtype=float),  # (T, 6, nx, R) from ik_var_jacobian
    target_pos: wp.array2d(dtype=wp.vec3),  # (P, T)
    target_quat: wp.array2d(dtype=wp.vec4),  # (P, T) wxyz
    w_pos: wp.array2d(dtype=float),  # (P, T); 0 = target inactive
    w_rot: wp.array2d(dtype=float),  # (P, T); 0 = orientation free
    free_idx: wp.array(dtype=int),  # (nf,) the variables free in this stage: H and g are written only there
    row_on: wp.array(dtype=int),  # (R,) 0 = leave this row as it is (solved or converged)
    # Out:
    H_out: wp.array3d(dtype=float),  # (nx, nx, R) J^T W J (upper triangle); rows last (coalesced)
    g_out: wp.array2d(dtype=float),  # (nx, R) J^T W r
    cost_out: wp.array(dtype=float),  # (R,) r^T W r
    pos_err_out: wp.array(dtype=float),  # (R,) max over active targets [m]
    rot_err_out: wp.array(dtype=float),  # (R,) max over active targets with orientation [rad]
):
    """Residuals of every target of a row and the Gauss-Newton normal equations in x: thread
    (i, r) writes row i of H (its upper part) and g[i] (launch dim (max(nf, 1), R): a row's
    work spread over nf threads, not walked by one), thread (0, r) the cost and errors."""
    i, r = wp.tid()
    if row_skipped(row_on, r):
        return
    p = row_problem[r]
    nf = free_idx.shape[0]
    a = int(-1)
    if i < nf:
        a = free_idx[i]
        for j in range(i, nf):
            H_out[a, free_idx[j], r] = 0.0
    ga = float(0.0)
    cost = float(0.0)
    perr = float(0.0)
    rerr = float(0.0)
    for t in range(target_site.shape[0]):
        wpos = w_pos[p, t]
        if wpos > 0.0:
            s = target_site[t]
            ep = target_pos[p, t] - site_pos[r, s]
            sq = site_quat[r, s]
            tq = target_quat[p, t]
            er = _rot_error(_q(tq[0], tq[1], tq[2], tq[3]), _q(sq[0], sq[1], sq[2], sq[3]))
            wrot = w_rot[p, t]
            perr = wp.max(perr, wp.length(ep))
            if wrot > 0.0:
                rerr = wp.max(rerr, wp.length(er))
            cost += wpos * wp.dot(ep, ep) + wrot * wp.dot(er, er)
            if a >= 0:
                ja_p = wp.vec3(jx[t, 0, a, r], jx[t, 1, a, r], jx[t, 2, a, r])
                ja_r = wp.vec3(jx[t, 3, a, r], jx[t, 4, a, r], jx[t, 5, a, r])
                ga = ga + wpos * wp.dot(ja_p, ep) + wrot * wp.dot(ja_r, er)
                for j in range(i, nf):
                    b = free_idx[j]
                    jb_p = wp.vec3(jx[t, 0, b, r], jx[t, 1, b, r], jx[t, 2, b, r])
                    jb_r = wp.vec3(jx[t, 3, b, r], jx[t, 4, b, r], jx[t, 5, b, r])
                    H_out[a, b, r] = H_out[a, b, r] + wpos * wp.dot(ja_p, jb_p) + wrot * wp.dot(ja_r, jb_r)
    if a >= 0:
        g_out[a, r] = ga
    if i == 0:
        cost_out[r] = cost
        pos_err_out[r] = perr
        rot_err_out[r] = rerr


@wp.kernel
def ik_lm_accept(
    free_idx: wp.array(dtype=int),  # (nf,) launch dim (nf, R)
    H: wp.array3d(dtype=float),  # (nx, nx, R) trial normal equations
    g: wp.array2d(dtype=float),
    cost: wp.array(dtype=float),
    best_cost: wp.array(dtype=float),
    active: wp.array(dtype=int),
    # Out:
    H_best: wp.array3d(dtype=float),
    g_best: wp.array2d(dtype=float),
):
    """The first half of an LM iteration, before ik_lm_step: where the trial improves on the
    row's best, its normal equations become the best's (thread (i, r): row i of H and g)."""
    i, r = wp.tid()
    if active[r] == 0 or not cost[r] < best_cost[r]:
        return
    nf = free_idx.shape[0]
    a = free_idx[i]
    g_best[a, r] = g[a, r]
    for j in range(i, nf):
        b = free_idx[j]
        H_best[a, b, r] = H[a, b, r]


@wp.kernel
def ik_lm_step(
    # Model:
    var_lo: wp.array(dtype=float),
    var_hi: wp.array(dtype=float),
    max_step: float,
    # In:
    free_idx: wp.array(dtype=int),  # (nf,) the variables free in this stage, ascending
    H_best: wp.array3d(dtype=float),  # (nx, nx, R) normal equations at the best point (ik_lm_accept)
    g_best: wp.array2d(dtype=float),
    cost: wp.array(dtype=float),
    perr: wp.array(dtype=float),  # (R,) errors at the trial point
    rerr: wp.array(dtype=float),
    col_min: wp.array(dtype=float),  # (R,) sphere-model clearance at the trial (empty: no world)
    stop_pos: float,  # a row whose accepted trial is within these errors (and collision-free) stops
    stop_rot: float,
    stop_step: float,  # ... as does a row whose next step is shorter than this
    # In/Out:
    active: wp.array(dtype=int),  # (R,) 0 = frozen row (its problem is solved, or it stopped)
    x: wp.array2d(dtype=float),  # trial point in, next trial point out
    best_x: wp.array2d(dtype=float),
    best_cost: wp.array(dtype=float),
    lam: wp.array(dtype=float),
):
    """One Levenberg-Marquardt iteration (after ik_lm_accept): accept or reject the trial, then a damped step
    (H + lam (diag H + 1e-6)) dx = g over the free variables (a compact system of the nf
    of them) with the variables held that sit at a limit they are pushed against, clamped to
    the limits. A row stops (``active`` 0, x = best_x) once an accepted trial meets the stop
    errors or its step falls below ``stop_step``."""
    r = wp.tid()
    nx = x.shape[1]
    nf = free_idx.shape[0]
    if active[r] == 0:
        for a in range(nx):
            x[r, a] = best_x[r, a]
        return
    if cost[r] < best_cost[r]:
        best_cost[r] = cost[r]
        for a in range(nx):
            best_x[r, a] = x[r, a]
        if perr[r] <= stop_pos and rerr[r] <= stop_rot and (col_min.shape[0] == 0 or col_min[r] >= 0.0):
            active[r] = 0  # x is best_x
            return
        lam[r] = wp.max(lam[r] * 0.3, 1.0e-6)
    else:
        lam[r] = wp.min(lam[r] * 5.0, 1.0e6)
    l = lam[r]
    # Damped system over the free variables (compact: row i is variable free_idx[i]), its lower
    # triangle packed in a thread-local vector.
    L = VecTri()
    dx = VecNX()
    for i in range(nf):
        a = free_idx[i]
        for j in range(i):
            L[_tri(i, j)] = H_best[free_idx[j], a, r]
        L[_tri(i, i)] = H_best[a, a, r] * (1.0 + l) + l * 1.0e-3 + 1.0e-9
        dx[i] = g_best[a, r]
    # A variable at a limit whose descent direction points out of it is held there (its row and
    # column leave the system): the step of the others then accounts for it instead of being
    # clamped after the fact.
    for i in range(nf):
        a = free_idx[i]
        ga = g_best[a, r]
        xa = best_x[r, a]
        if (xa <= var_lo[a] + 1.0e-6 and ga < 0.0) or (xa >= var_hi[a] - 1.0e-6 and ga > 0.0):
            for j in range(i):
                L[_tri(i, j)] = 0.0
            for j in range(i + 1, nf):
                L[_tri(j, i)] = 0.0
            L[_tri(i, i)] = 1.0
            dx[i] = 0.0
    # In-place Cholesky and two triangular solves.
    for j in range(nf):
        s = L[_tri(j, j)]
        for k in range(j):
            s -= L[_tri(j, k)] * L[_tri(j, k)]
        s = wp.sqrt(wp.max(s, 1.0e-12))
        L[_tri(j, j)] = s
        for i in range(j + 1, nf):
            t = L[_tri(i, j)]
            for k in range(j):
                t -= L[_tri(i, k)] * L[_tri(j, k)]
            L[_tri(i, j)] = t / s
    for i in range(nf):
        t = dx[i]
        for k in range(i):
            t -= L[_tri(i, k)] * dx[k]
        dx[i] = t / L[_tri(i, i)]
    for ii in range(nf):
        i = nf - 1 - ii
        t = dx[i]
        for k in range(i + 1, nf):
            t -= L[_tri(k, i)] * dx[k]
        dx[i] = t / L[_tri(i, i)]
    # Trust region on the step size, then the limits.
    n2 = float(0.0)
    for i in range(nf):
        n2 += dx[i] * dx[i]
    sc = float(1.0)
    if n2 > max_step * max_step:
        sc = max_step / wp.sqrt(n2)
    for a in range(nx):
        x[r, a] = best_x[r, a]
    if sc * sc * n2 < stop_step * stop_step:
        active[r] = 0
        return
    for i in range(nf):
        a = free_idx[i]
        x[r, a] = wp.clamp(best_x[r, a] + sc * dx[i], var_lo[a], var_hi[a])


@wp.kernel
def ik_seed(
    # Model:
    var_kind: wp.array(dtype=int),
    var_qadr: wp.array(dtype=int),
    free_base: int,
    var_lo: wp.array(dtype=float),
    var_hi: wp.array(dtype=float),
    var_noise: wp.array(dtype=float),  # (nx,) perturbation half-width of each variable
    free: wp.array(dtype=int),  # (nx,)
    num_seeds: int,
    rng_seed: int,
    lambda0: float,
    # In:
    q0: wp.array2d(dtype=float),
    row_problem: wp.array(dtype=int),
    active: wp.array(dtype=int),
    loco_seed: wp.array2d(dtype=float),  # (P, 4) base x, y, z, yaw guess for seed 1
    use_loco_seed: int,
    # Out:
    x_out: wp.array2d(dtype=float),
    best_x_out: wp.array2d(dtype=float),
    best_cost_out: wp.array(dtype=float),
    lam_out: wp.array(dtype=float),
):
    """Seeds of a stage: seed 0 of a problem is q0; seed 1 takes the base guess when the
    locomotion group is free; the others perturb the free variables."""
    r = wp.tid()
    if active[r] == 0:
        return
    p = row_problem[r]
    k = r - p * num_seeds
    state = wp.rand_init(rng_seed, r)
    for v in range(var_kind.shape[0]):
        kind = var_kind[v]
        val = float(0.0)
        if kind == VAR_JOINT:
            val = q0[p, var_qadr[v]]
        elif free_base != 0 and kind == VAR_BASE_YAW:
            val = _yaw_of(q0[p, 3], q0[p, 4], q0[p, 5], q0[p, 6])
        elif free_base != 0:
            val = q0[p, kind - VAR_BASE_X]
        else:
            val = q0[p, var_qadr[v]]
        if k == 1 and use_loco_seed != 0 and kind != VAR_JOINT:
            val = loco_seed[p, kind - VAR_BASE_X]
        elif k > 0 and free[v] != 0:
            val = val + var_noise[v] * (2.0 * wp.randf(state) - 1.0)
        val = wp.clamp(val, var_lo[v], var_hi[v])
        x_out[r, v] = val
        best_x_out[r, v] = val
    best_cost_out[r] = 1.0e30
    lam_out[r] = lambda0


@wp.kernel
def ik_add_collision(
    # Model:
    var_kind: wp.array(dtype=int),
    var_dof: wp.array(dtype=int),
    free_base: int,
    weight: float,
    # In:
    body_quat: wp.array2d(dtype=wp.vec4),  # (R, nbody) wxyz (pelvis = body 1)
    col_cost: wp.array(dtype=float),  # (R,) hinge cost c >= 0
    col_grad: wp.array2d(dtype=float),  # (R, nv) dc/d(dof)
    free_idx: wp.array(dtype=int),  # (nf,) the variables free in this stage
    row_on: wp.array(dtype=int),  # (R,) 0 = leave this row as it is (solved or converged)
    # In/Out:
    H: wp.array3d(dtype=float),
    g: wp.array2d(dtype=float),
    cost: wp.array(dtype=float),
):
    """Add w*c to the cost as the squared residual sqrt(w c): J = w grad / (2 sqrt(w c))."""
    r = wp.tid()
    if row_skipped(row_on, r):
        return
    c = col_cost[r]
    if c <= 0.0:
        return
    cost[r] = cost[r] + weight * c
    nf = free_idx.shape[0]
    ez = _pelvis_z_in_body(body_quat[r, 1])
    scale = weight / (4.0 * weight * c + 1.0e-12)
    for i in range(nf):
        a = free_idx[i]
        ga = _dof_to_var(var_kind[a], free_base, ez, col_grad[r, 3], col_grad[r, 4], col_grad[r, 5],
                         col_grad[r, var_dof[a]])
        g[a, r] = g[a, r] - 0.5 * weight * ga
        for j in range(i, nf):
            b = free_idx[j]
            gb = _dof_to_var(var_kind[b], free_base, ez, col_grad[r, 3], col_grad[r, 4], col_grad[r, 5],
                             col_grad[r, var_dof[b]])
            H[a, b, r] = H[a, b, r] + scale * weight * ga * gb


# -- per-stage bookkeeping and the seed ranking (on the device: no host round trip per stage) --
@wp.kernel
def ik_stage_rows(
    row_problem: wp.array(dtype=int),
    solved: wp.array(dtype=int),  # (P,) 1 = solved in an earlier stage
    reach: wp.array(dtype=int),  # (P,) 0 = out of this stage's reach (skips it)
    active_out: wp.array(dtype=int),
    stage_on_out: wp.array(dtype=int),
):
    """The rows a stage iterates: those of problems still unsolved and within its reach."""
    r = wp.tid()
    p = row_problem[r]
    on = int(0)
    if solved[p] == 0 and reach[p] != 0:
        on = 1
    active_out[r] = on
    stage_on_out[r] = on


@wp.kernel
def ik_record_stage(
    var_group: wp.array(dtype=int),  # (nx,) ranking group of each variable (-1: none)
    num_groups: int,
    pos_tol: float,
    rot_tol: float,
    moved_tol: float,
    # In:
    row_problem: wp.array(dtype=int),
    solved: wp.array(dtype=int),  # (P,) before this stage
    reach: wp.array(dtype=int),  # (P,)
    cost: wp.array(dtype=float),  # (R,) the stage's final evaluation
    perr: wp.array(dtype=float),
    rerr: wp.array(dtype=float),
    col_min: wp.array(dtype=float),  # (R,) robot min distance, or empty without a world
    qpos: wp.array2d(dtype=float),  # (R, nq) at the stage's best variables
    best_x: wp.array2d(dtype=float),  # (R, nx)
    x0: wp.array2d(dtype=float),  # (P, nx) variables of q0
    # Out: every seed's result of the last stage its problem took part in
    q_out: wp.array2d(dtype=float),
    cost_out: wp.array(dtype=float),
    ok_out: wp.array(dtype=int),
    perr_out: wp.array(dtype=float),
    rerr_out: wp.array(dtype=float),
    free_out: wp.array(dtype=int),  # collision-free (1 without a world)
    moved_out: wp.array(dtype=int),  # joint groups the seed moves (a variable by > moved_tol)
    change_out: wp.array(dtype=float),  # sum of |x - x0| over every variable
):
    """Record a stage's outcome in the rows of problems unsolved before it: success (finite
    cost, both errors within tolerance, within reach, collision-free with a world), errors,
    qpos, and what the seed ranking reads (groups moved, total change)."""
    r = wp.tid()
    p = row_problem[r]
    if solved[p] != 0:
        return
    c = cost[r]
    finite = wp.isfinite(c)
    ok = finite and perr[r] <= pos_tol and rerr[r] <= rot_tol and reach[p] != 0
    free = True
    if col_min.shape[0] > 0:
        free = col_min[r] >= 0.0
    ok = ok and free
    for i in range(qpos.shape[1]):
        q_out[r, i] = qpos[r, i]
    if finite:
        cost_out[r] = c
    else:
        cost_out[r] = wp.inf
    ok_out[r] = int(ok)
    perr_out[r] = perr[r]
    rerr_out[r] = rerr[r]
    free_out[r] = int(free)
    nx = best_x.shape[1]
    change = float(0.0)
    for v in range(nx):
        change += wp.abs(best_x[r, v] - x0[p, v])
    moved = int(0)
    for g in range(num_groups):
        big = int(0)
        for v in range(nx):
            if var_group[v] == g and wp.abs(best_x[r, v] - x0[p, v]) > moved_tol:
                big = 1
        moved += big
    moved_out[r] = moved
    change_out[r] = change


@wp.kernel
def ik_mark_solved(
    num_seeds: int,
    stage: int,
    ok: wp.array(dtype=int),  # (R,) from ik_record_stage
    solved: wp.array(dtype=int),  # (P,) in/out
    stage_of: wp.array(dtype=int),  # (P,) out: the stage that solved the problem
):
    p = wp.tid()
    if solved[p] != 0:
        return
    for k in range(num_seeds):
        if ok[p * num_seeds + k] != 0:
            solved[p] = 1
            stage_of[p] = stage
            return


@wp.func
def _clip_cost(c: float) -> float:
    if wp.isnan(c) or c > 1.0e5:
        return 1.0e5
    return wp.max(c, 0.0)


@wp.func
def _ranks_before(ok_a: int, moved_a: int, change_a: float, cost_a: float,
                  ok_b: int, moved_b: int, change_b: float, cost_b: float) -> bool:
    """Seed a before seed b: successful ones first, by groups moved then total change (NaN
    last); failed ones by cost."""
    if ok_a != ok_b:
        return ok_a > ok_b
    if ok_a != 0:
        if moved_a != moved_b:
            return moved_a < moved_b
        if wp.isnan(change_b):
            return not wp.isnan(change_a)
        return change_a < change_b
    return _clip_cost(cost_a) < _clip_cost(cost_b)


@wp.kernel
def ik_rank_seeds(
    num_seeds: int,
    q: wp.array2d(dtype=float),  # (R, nq) the recorded results
    cost: wp.array(dtype=float),
    ok: wp.array(dtype=int),
    perr: wp.array(dtype=float),
    rerr: wp.array(dtype=float),
    free: wp.array(dtype=int),
    moved: wp.array(dtype=int),
    change: wp.array(dtype=float),
    # Out:
    order: wp.array2d(dtype=int),  # (P, K) seeds best first
    q_all: wp.array3d(dtype=float),  # (P, K, nq) in that order
    success_out: wp.array(dtype=int),  # (P,) of the best seed
    perr_out: wp.array(dtype=float),
    rerr_out: wp.array(dtype=float),
    free_out: wp.array(dtype=int),
):
    """Each problem's seeds best first (a stable insertion sort over its K seeds)."""
    p = wp.tid()
    base = p * num_seeds
    for k in range(num_seeds):
        order[p, k] = k
    for i in range(1, num_seeds):
        s = order[p, i]
        a = base + s
        j = i
        while j > 0:
            b = base + order[p, j - 1]
            if not _ranks_before(ok[a], moved[a], change[a], cost[a], ok[b], moved[b], change[b], cost[b]):
                break
            order[p, j] = order[p, j - 1]
            j -= 1
        order[p, j] = s
    for k in range(num_seeds):
        src = base + order[p, k]
        for i in range(q.shape[1]):
            q_all[p, k, i] = q[src, i]
    best = base + order[p, 0]
    success_out[p] = ok[best]
    perr_out[p] = perr[best]
    rerr_out[p] = rerr[best]
    free_out[p] = free[best]
