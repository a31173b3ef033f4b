"""Batched forward kinematics and site Jacobians of a MuJoCo kinematic tree.

Same conventions as ``mujoco.mj_kinematics`` / ``mj_jacSite``: bodies in tree order (a parent
precedes its children), hinge and slide joints measured from ``qpos0``, free-joint angular
dofs in the body frame. Warp's ``wp.quat`` is xyzw; inputs and outputs here are wxyz.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

JNT_FREE = wp.constant(0)
JNT_BALL = wp.constant(1)
JNT_SLIDE = wp.constant(2)
JNT_HINGE = wp.constant(3)


@wp.func
def row_skipped(row_on: wp.array(dtype=int), b: int) -> bool:
    """A launch over rows leaves row b as it is: ``row_on`` (B,) marks the rows to compute
    (an empty array computes every row; the IK leaves out the rows of solved problems)."""
    return row_on.shape[0] > 0 and row_on[b] == 0


@wp.func
def _quat_wxyz(q: wp.quat) -> wp.vec4:
    return wp.vec4(q[3], q[0], q[1], q[2])


@wp.func
def _unit(q: wp.quat) -> wp.quat:
    # MuJoCo's rule (a zero quaternion means identity) but NaN stays NaN: wp.normalize
    # would turn a NaN rotation into a silent zero.
    n = wp.length(q)
    if n < 1.0e-10:
        return wp.quat_identity()
    return q / n


@wp.kernel
def fk_bodies(
    # Model:
    body_chain: wp.array2d(dtype=int),  # (nbody, maxdepth): ancestors from the root, then the body
    body_depth: wp.array(dtype=int),  # number of valid entries in body_chain
    body_jntadr: wp.array(dtype=int),
    body_jntnum: wp.array(dtype=int),
    body_pos: wp.array(dtype=wp.vec3),
    body_quat: wp.array(dtype=wp.quat),  # xyzw
    jnt_type: wp.array(dtype=int),
    jnt_qposadr: wp.array(dtype=int),
    jnt_dofadr: wp.array(dtype=int),
    jnt_pos: wp.array(dtype=wp.vec3),
    jnt_axis: wp.array(dtype=wp.vec3),
    qpos0: wp.array(dtype=float),
    # In:
    qpos: wp.array2d(dtype=float),
    body_idx: wp.array(dtype=int),  # (n,) the bodies to compute (launch dim (B, n))
    start_depth: wp.array(dtype=int),  # (n,) k > 0: start from chain entry k - 1's pose in the outputs
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    xpos_out: wp.array2d(dtype=wp.vec3),
    xquat_out: wp.array2d(dtype=wp.vec4),  # wxyz
    xquat_work: wp.array2d(dtype=wp.quat),  # xyzw copy for the sites kernel
    dof_axis_out: wp.array2d(dtype=wp.vec3),  # world axis of each dof
    dof_anchor_out: wp.array2d(dtype=wp.vec3),  # world point the rotational dofs turn about
):
    """World pose of one body of one row, and the world axes/anchors of that body's dofs.

    Each (row, body) thread walks its own chain from the root: a few times more arithmetic
    than a per-row tree walk, but every thread is independent and the writes are coalesced.
    With a start depth k the walk begins at the pose of the chain's entry k - 1, which an
    earlier launch left in the outputs (an ancestor this launch does not recompute).
    """
    b, t = wp.tid()
    if row_skipped(row_on, b):
        return
    i = body_idx[t]
    k0 = start_depth[t]
    pos = wp.vec3(0.0)
    quat = wp.quat_identity()
    if k0 > 0:
        a = body_chain[i, k0 - 1]
        pos = xpos_out[b, a]
        quat = xquat_work[b, a]
    for k in range(k0, body_depth[i]):
        c = body_chain[i, k]
        own = c == i
        pos = pos + wp.quat_rotate(quat, body_pos[c])
        quat = wp.mul(quat, body_quat[c])
        for n in range(body_jntnum[c]):
            j = body_jntadr[c] + n
            t = jnt_type[j]
            qa = jnt_qposadr[j]
            da = jnt_dofadr[j]
            if t == JNT_FREE:
                pos = wp.vec3(qpos[b, qa], qpos[b, qa + 1], qpos[b, qa + 2])
                quat = _unit(wp.quat(qpos[b, qa + 4], qpos[b, qa + 5], qpos[b, qa + 6], qpos[b, qa + 3]))
                if own:
                    dof_axis_out[b, da + 0] = wp.vec3(1.0, 0.0, 0.0)
                    dof_axis_out[b, da + 1] = wp.vec3(0.0, 1.0, 0.0)
                    dof_axis_out[b, da + 2] = wp.vec3(0.0, 0.0, 1.0)
                    dof_axis_out[b, da + 3] = wp.quat_rotate(quat, wp.vec3(1.0, 0.0, 0.0))
                    dof_axis_out[b, da + 4] = wp.quat_rotate(quat, wp.vec3(0.0, 1.0, 0.0))
                    dof_axis_out[b, da + 5] = wp.quat_rotate(quat, wp.vec3(0.0, 0.0, 1.0))
                    for r in range(6):
                        dof_anchor_out[b, da + r] = pos
            elif t == JNT_BALL:
                anchor = pos + wp.quat_rotate(quat, jnt_pos[j])
                qloc = _unit(wp.quat(qpos[b, qa + 1], qpos[b, qa + 2], qpos[b, qa + 3], qpos[b, qa]))
                quat = _unit(wp.mul(quat, qloc))
                pos = anchor - wp.quat_rotate(quat, jnt_pos[j])
                if own:
                    # Ball dofs are the child frame's axes (MuJoCo's cdof for mjJNT_BALL).
                    dof_axis_out[b, da + 0] = wp.quat_rotate(quat, wp.vec3(1.0, 0.0, 0.0))
                    dof_axis_out[b, da + 1] = wp.quat_rotate(quat, wp.vec3(0.0, 1.0, 0.0))
                    dof_axis_out[b, da + 2] = wp.quat_rotate(quat, wp.vec3(0.0, 0.0, 1.0))
                    for r in range(3):
                        dof_anchor_out[b, da + r] = anchor
            elif t == JNT_HINGE:
                anchor = pos + wp.quat_rotate(quat, jnt_pos[j])
                if own:
                    dof_axis_out[b, da] = wp.quat_rotate(quat, jnt_axis[j])
                    dof_anchor_out[b, da] = anchor
                qloc = wp.quat_from_axis_angle(jnt_axis[j], qpos[b, qa] - qpos0[qa])
                quat = _unit(wp.mul(quat, qloc))
                pos = anchor - wp.quat_rotate(quat, jnt_pos[j])
            else:  # slide
                axis = wp.quat_rotate(quat, jnt_axis[j])
                if own:
                    dof_axis_out[b, da] = axis
                    dof_anchor_out[b, da] = pos + wp.quat_rotate(quat, jnt_pos[j])
                pos = pos + axis * (qpos[b, qa] - qpos0[qa])
    xpos_out[b, i] = pos
    xquat_work[b, i] = quat
    xquat_out[b, i] = _quat_wxyz(quat)


@wp.kernel
def fk_sites(
    # Model:
    site_bodyid: wp.array(dtype=int),
    site_pos: wp.array(dtype=wp.vec3),
    site_quat: wp.array(dtype=wp.quat),  # xyzw
    # In:
    xpos: wp.array2d(dtype=wp.vec3),
    xquat_work: wp.array2d(dtype=wp.quat),
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    site_xpos_out: wp.array2d(dtype=wp.vec3),
    site_xquat_out: wp.array2d(dtype=wp.vec4),  # wxyz
):
    """World pose of one site of one row, from its body's pose."""
    b, s = wp.tid()
    if row_skipped(row_on, b):
        return
    bid = site_bodyid[s]
    q = xquat_work[b, bid]
    site_xpos_out[b, s] = xpos[b, bid] + wp.quat_rotate(q, site_pos[s])
    site_xquat_out[b, s] = _quat_wxyz(_unit(wp.mul(q, site_quat[s])))


@wp.func
def dof_column(dof_rot: wp.array(dtype=int), site_dof_mask: wp.array2d(dtype=int), s: int, d: int,
               site_pos: wp.vec3, axis: wp.vec3, anchor: wp.vec3):
    """(translational, rotational) Jacobian column of site s w.r.t. dof d from the dof's world
    axis and anchor; zero where the dof does not move the site."""
    jp = wp.vec3(0.0)
    jr = wp.vec3(0.0)
    if site_dof_mask[s, d] != 0:
        if dof_rot[d] != 0:
            jr = axis
            jp = wp.cross(axis, site_pos - anchor)
        else:
            jp = axis
    return jp, jr


@wp.kernel
def site_jacobian(
    # Model:
    dof_rot: wp.array(dtype=int),  # 1 for rotational dofs, 0 for translational
    site_ids: wp.array(dtype=int),  # (S,) sites to differentiate
    site_dof_mask: wp.array2d(dtype=int),  # (nsite, nv): dof moves the site
    # In:
    site_xpos: wp.array2d(dtype=wp.vec3),
    dof_axis: wp.array2d(dtype=wp.vec3),
    dof_anchor: wp.array2d(dtype=wp.vec3),
    row_on: wp.array(dtype=int),  # (B,) 0 = leave this row as it is; empty = every row
    # Out:
    jacp_out: wp.array4d(dtype=float),  # (B, S, 3, nv)
    jacr_out: wp.array4d(dtype=float),  # (B, S, 3, nv)
):
    """Translational and rotational Jacobian columns of one (row, site, dof)."""
    b, k, d = wp.tid()
    if row_skipped(row_on, b):
        return
    s = site_ids[k]
    jp, jr = dof_column(dof_rot, site_dof_mask, s, d, site_xpos[b, s], dof_axis[b, d], dof_anchor[b, d])
    for r in range(3):
        jacp_out[b, k, r, d] = jp[r]
        jacr_out[b, k, r, d] = jr[r]
