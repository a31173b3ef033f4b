"""Warp FK and site Jacobians against plain MuJoCo (mj_kinematics, mj_jacSite), CPU device."""

import mujoco
import numpy as np
import pytest
import torch
import warp as wp

from conftest import CPU, random_qpos, requires_cuda
from hmg_warp.kinematics import Kinematics, fk, fk_sites, site_jacobians


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle between unit quaternions (wxyz), sign-invariant."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    w = (a * b).sum(-1)
    v = a[..., :1] * b[..., 1:] - b[..., :1] * a[..., 1:] - np.cross(a[..., 1:], b[..., 1:])
    return 2.0 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w))


def mujoco_reference(model, q):
    d = mujoco.MjData(model)
    out = {k: [] for k in ("xpos", "xquat", "site_xpos", "site_xquat", "jacp", "jacr")}
    for row in q:
        d.qpos[:] = row
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        out["xpos"].append(d.xpos.copy())
        out["xquat"].append(d.xquat.copy())
        out["site_xpos"].append(d.site_xpos.copy())
        sq = np.zeros((model.nsite, 4))
        for s in range(model.nsite):
            mujoco.mju_mat2Quat(sq[s], d.site_xmat[s])
        out["site_xquat"].append(sq)
        jp = np.zeros((model.nsite, 3, model.nv))
        jr = np.zeros((model.nsite, 3, model.nv))
        for s in range(model.nsite):
            mujoco.mj_jacSite(model, d, jp[s], jr[s], s)
        out["jacp"].append(jp)
        out["jacr"].append(jr)
    return {k: np.stack(v) for k, v in out.items()}


def test_fk_and_jacobians_match_mujoco(g1):
    q = random_qpos(g1, 64, seed=1)
    ref = mujoco_reference(g1.model, q)
    body_pos, body_quat = fk(g1, q, device=CPU)
    site_pos, site_quat = fk_sites(g1, q, device=CPU)
    jacp, jacr = site_jacobians(g1, q, device=CPU)
    assert body_pos.shape == (64, g1.model.nbody, 3) and body_quat.shape == (64, g1.model.nbody, 4)
    assert np.abs(body_pos - ref["xpos"]).max() < 1e-5
    assert quat_angle(body_quat, ref["xquat"]).max() < 1e-5
    assert np.abs(site_pos - ref["site_xpos"]).max() < 1e-5
    assert quat_angle(site_quat, ref["site_xquat"]).max() < 1e-5
    assert jacp.shape == (64, g1.model.nsite, 3, g1.model.nv)
    assert np.abs(jacp - ref["jacp"]).max() < 1e-5
    assert np.abs(jacr - ref["jacr"]).max() < 1e-5


def test_jacobian_is_the_derivative_of_fk(g1_legged):
    """Finite differences of Warp FK along qvel directions (independent of mj_jacSite)."""
    m = g1_legged.model
    q = random_qpos(g1_legged, 4, seed=2)
    site = "right_hand"
    jacp, _ = site_jacobians(g1_legged, q, sites=[site], device=CPU)
    eps = 1e-3
    sid = g1_legged.site_id(site)
    for k in (0, 4, 10, 30):  # base translation, base rotation, a leg and an arm dof
        dq = np.zeros(m.nv)
        dq[k] = 1.0
        qp, qm = q.copy(), q.copy()
        for i in range(len(q)):
            mujoco.mj_integratePos(m, qp[i], dq, eps)
            mujoco.mj_integratePos(m, qm[i], dq, -eps)
        p_plus = fk_sites(g1_legged, qp, device=CPU)[0][:, sid]
        p_minus = fk_sites(g1_legged, qm, device=CPU)[0][:, sid]
        fd = (p_plus - p_minus) / (2 * eps)
        assert np.abs(fd - jacp[:, 0, :, k]).max() < 2e-3


def test_input_kinds_round_trip(g1_floating):
    q = random_qpos(g1_floating, 5, seed=3)
    ref_pos, ref_quat = fk(g1_floating, q, device=CPU)
    wq = wp.array(q.astype(np.float32), dtype=float, device=CPU)
    wpos, wquat = fk(g1_floating, wq)
    assert isinstance(wpos, wp.array) and np.allclose(wpos.numpy(), ref_pos, atol=1e-6)
    tq = torch.from_numpy(q.astype(np.float32))
    tpos, tquat = fk(g1_floating, tq)
    assert isinstance(tpos, torch.Tensor) and tpos.shape == ref_pos.shape
    assert np.allclose(tpos.numpy(), ref_pos, atol=1e-6) and np.allclose(tquat.numpy(), ref_quat, atol=1e-6)
    jp, jr = site_jacobians(g1_floating, tq, sites="left_hand")
    assert isinstance(jp, torch.Tensor) and tuple(jp.shape) == (5, 1, 3, g1_floating.nv)


def test_torch_input_is_zero_copy(g1_floating):
    """A float32 contiguous tensor is read in place: changing it changes the next result."""
    kin = Kinematics(g1_floating, CPU)
    q = torch.from_numpy(random_qpos(g1_floating, 3, seed=4).astype(np.float32))
    inc, _ = kin.forward(q)
    assert inc.array.ptr == q.data_ptr()


def test_bad_input_names_the_argument(g1_legged):
    nq = g1_legged.nq
    with pytest.raises(ValueError, match=rf"qpos: expected shape \(B, {nq}\), got \(3, 7\)"):
        fk(g1_legged, np.zeros((3, 7)), device=CPU)
    with pytest.raises(ValueError, match=r"qpos: expected shape \(B, 40\), got \(40,\)"):
        fk(g1_legged, np.zeros(nq), device=CPU)
    with pytest.raises(ValueError, match="qpos: expected float"):
        fk(g1_legged, np.zeros((2, nq), dtype=np.int64), device=CPU)
    with pytest.raises(ValueError, match="qpos: expected a float32 tensor"):
        fk(g1_legged, torch.zeros((2, nq), dtype=torch.int32))
    with pytest.raises(ValueError, match="sites: no site 'nose'"):
        site_jacobians(g1_legged, np.zeros((2, nq)), sites=["nose"], device=CPU)
    with pytest.raises(ValueError, match="robot: expected"):
        fk("g1", np.zeros((2, nq)), device=CPU)
    if wp.get_cuda_device_count() > 0:
        with pytest.raises(ValueError, match="qpos: .*cpu"):
            fk(g1_legged, wp.zeros((2, nq), dtype=float, device=CPU), device="cuda:0")
        # A model on the CPU takes numpy qpos there, not to Warp's default device (cuda:0 here;
        # this used to be refused, which broke the sphere fit on GPU machines).
        inc, out = Kinematics(g1_legged, device=CPU).forward(np.zeros((2, nq)))
        assert inc.device == wp.get_device(CPU) and out.body_pos.device == wp.get_device(CPU)
        with pytest.raises(ValueError, match="qpos: is on cuda:0 but cpu is needed here"):
            Kinematics(g1_legged, device=CPU).forward(wp.zeros((2, nq), dtype=float, device="cuda:0"))


def test_nan_row_only_poisons_its_row(g1_legged):
    q = random_qpos(g1_legged, 4, seed=5)
    q[2, 10] = np.nan
    pos, quat = fk(g1_legged, q, device=CPU)
    jp, _ = site_jacobians(g1_legged, q, device=CPU)
    assert np.isnan(pos[2]).any()
    for r in (0, 1, 3):
        assert np.isfinite(pos[r]).all() and np.isfinite(quat[r]).all() and np.isfinite(jp[r]).all()
    clean, _ = fk(g1_legged, np.delete(q, 2, axis=0), device=CPU)
    assert np.array_equal(np.delete(pos, 2, axis=0), clean)


def test_partial_fk_recomputes_the_moving_bodies_from_their_static_ancestor(g1_floating):
    m = g1_floating.model
    kin = Kinematics(g1_floating, device=CPU)
    la = g1_floating.group_qpos["left_arm"]
    q1 = random_qpos(g1_floating, 6, seed=1)
    q2 = q1.copy()
    q2[:, la] = random_qpos(g1_floating, 6, seed=2)[:, la]
    dofs = [int(m.jnt_dofadr[np.nonzero(m.jnt_qposadr == a)[0][0]]) for a in la]
    moving = np.array([any(m.dof_bodyid[k] in _ancestors(m, b) for k in dofs) for b in range(m.nbody)])
    ids, start = kin.partial(moving)
    assert 0 < len(ids) < m.nbody and start.numpy().min() > 0  # each chain starts at the shoulder
    out, ref = kin.buffers(6), kin.buffers(6)
    w = lambda q: wp.array(q.astype(np.float32), dtype=float, device=CPU)  # noqa: E731
    kin.launch_fk(w(q1), out)
    kin.launch_fk(w(q2), out, bodies=ids, start=start)
    kin.launch_fk(w(q2), ref)
    np.testing.assert_allclose(out.body_pos.numpy(), ref.body_pos.numpy(), atol=1e-6)
    np.testing.assert_allclose(out.body_quat.numpy(), ref.body_quat.numpy(), atol=1e-6)
    with pytest.raises(ValueError, match="pass bodies and start together"):
        kin.launch_fk(w(q2), out, bodies=ids)


def _ancestors(m, b):
    out = set()
    while b > 0:
        out.add(b)
        b = int(m.body_parentid[b])
    return out


@requires_cuda
def test_cuda_matches_cpu(g1_legged):
    q = random_qpos(g1_legged, 256, seed=6)
    cpu_pos, cpu_quat = fk(g1_legged, q, device=CPU)
    gpu_pos, gpu_quat = fk(g1_legged, q, device="cuda:0")
    assert np.abs(cpu_pos - gpu_pos).max() < 1e-5
    assert quat_angle(cpu_quat, gpu_quat).max() < 1e-5
