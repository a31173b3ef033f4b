"""Whole-body IK on the CPU device: reachable targets, the stage preference, unreachable
targets, the leg height table and bad input."""

import warnings

import mujoco
import numpy as np
import pytest

from conftest import CPU, random_qpos, requires_cuda
from hmg_warp.ik import IKCfg, WholeBodyIK, leg_height_table
from hmg_warp.kinematics import fk_sites


@pytest.fixture(scope="module")
def ik_legged(g1_legged):
    return WholeBodyIK(g1_legged, IKCfg(), device=CPU)


@pytest.fixture(scope="module")
def ik_floating(g1_floating):
    return WholeBodyIK(g1_floating, IKCfg(), device=CPU)


def hand_targets(robot, q):
    sp, sq = fk_sites(robot, q, device=CPU)
    return {s: np.c_[sp[:, robot.site_id(s)], sq[:, robot.site_id(s)]].astype(np.float64)
            for s in ("left_hand", "right_hand")}


def reachable_configs(robot, ik, n, seed):
    """Random in-limit upper bodies on random base poses the solver can stand in."""
    rng = np.random.default_rng(seed)
    q0 = np.tile(robot.stand_qpos(), (n, 1))
    x = ik.variables_of(random_qpos(robot, n, seed=seed))
    loco = np.nonzero(ik.var_group == "locomotion")[0]
    x[:, loco] = np.c_[rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n),
                       rng.uniform(0.55, 0.78, n), rng.uniform(-1.0, 1.0, n)]
    return q0, ik.to_qpos(x, q0)


def test_leg_table_keeps_feet_flat_on_the_floor(g1_legged):
    zs, names, vals, res = leg_height_table(g1_legged)
    assert zs[0] <= 0.45 and zs[-1] >= 0.76  # deep squat (box on the floor) to standing
    assert np.abs(res[:, 0]).max() < 1e-3  # sole on the floor
    assert np.abs(res[:, 1]).max() < 0.01  # flat
    m = g1_legged.model
    d = mujoco.MjData(m)
    for z, v in zip(zs[::8], vals[::8]):
        q = g1_legged.stand_qpos()
        q[2] = z
        for n, a in zip(names, v):
            q[m.joint(n).qposadr[0]] = a
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        assert abs(d.site("left_foot").xpos[2] - d.site("right_foot").xpos[2]) < 1e-6  # symmetric


def test_reachable_targets_are_solved(g1_legged, ik_legged):
    q0, goal = reachable_configs(g1_legged, ik_legged, 256, seed=21)
    res = ik_legged.solve(q0, hand_targets(g1_legged, goal))
    assert res.success.mean() >= 0.99, (res.success.mean(), np.bincount(res.stage + 1))
    ok = res.success
    assert (res.pos_err[ok] <= 2e-3).all() and (res.rot_err[ok] <= 0.02).all()
    # The reported errors are the truth: re-check the returned configurations with FK.
    t = hand_targets(g1_legged, res.q[ok])
    want = hand_targets(g1_legged, goal[ok])
    for s in t:
        assert np.abs(t[s][:, :3] - want[s][:, :3]).max() < 2.1e-3
    assert res.q_all.shape == (256, 8, g1_legged.nq)


def test_stages_out_of_reach_are_skipped_without_changing_a_solution(g1_legged):
    """The reach bound of a fixed-base stage (the gaps between successive joint anchors up to
    the site) is never beaten by FK of random in-limit configurations, and problems beyond it
    skip the stage: every solution equals the one of a solver that runs them all."""
    import warp as wp

    robot, m = g1_legged, g1_legged.model
    ik = WholeBodyIK(robot, IKCfg(num_seeds=4, iterations=15), device=CPU)
    q = random_qpos(robot, 512, seed=8)
    d = mujoco.MjData(m)
    for stage in (("arms",), ("arms", "waist")):
        mask = ik.stage_mask(stage)
        for site in ("left_hand", "right_hand"):
            sid = robot.site_id(site)
            dof, reach = ik._reach(sid, mask)
            jnt = int(np.nonzero(m.jnt_dofadr == dof)[0][0])
            dist = []
            for qi in q:
                d.qpos[:] = qi
                mujoco.mj_kinematics(m, d)
                dist.append(np.linalg.norm(d.site_xpos[sid] - d.xanchor[jnt]))
            assert max(dist) <= reach + 1e-9 and max(dist) > 0.8 * reach, (stage, site, max(dist), reach)
        assert ik._reach(robot.site_id("left_hand"), ik.stage_mask(("arms", "locomotion"))) is None
    q0, goal = reachable_configs(robot, ik, 48, seed=9)
    targets = hand_targets(robot, goal)
    res = ik.solve(q0, targets)
    plain = WholeBodyIK(robot, IKCfg(num_seeds=4, iterations=15), device=CPU)
    plain._unreachable = lambda mask, sites, tpos, *a: np.zeros(len(tpos), bool)
    want = plain.solve(q0, targets)
    np.testing.assert_array_equal(res.q_all, want.q_all)
    np.testing.assert_array_equal(res.stage, want.stage)
    sites = [robot.site_id(s) for s in targets]
    fk = ik.kin.buffers(len(q0))
    ik.kin.launch_fk(wp.array(q0.astype(np.float32), dtype=float, device=CPU), fk)
    skipped = ik._unreachable(ik.stage_mask(("arms",)), sites, np.stack([t[:, :3] for t in targets.values()], 1),
                              np.ones((len(q0), 2)), fk.site_pos.numpy()[:, sites], fk.dof_anchor.numpy())
    assert 0 < skipped.sum() < len(q0)


def test_one_arm_targets_solve_at_stage_one_moving_only_that_arm(g1_floating, ik_floating):
    robot, ik = g1_floating, ik_floating
    n = 64
    q0 = random_qpos(robot, n, seed=4)
    q0[:, robot.group_qpos["base"]] = [0.0, 0.0, 0.76, 0.0]
    goal = q0.copy()
    arm = robot.group_qpos["left_arm"]
    lo, hi = robot.joint_limits()
    goal[:, arm] = np.clip(q0[:, arm] + np.random.default_rng(5).uniform(-0.4, 0.4, (n, len(arm))), lo[arm], hi[arm])
    res = ik.solve(q0, hand_targets(robot, goal))
    others = np.setdiff1d(np.arange(robot.nq), arm)
    unchanged = np.abs(res.q[:, others] - q0[:, others]).max(axis=1) < 1e-4
    good = res.success & (res.stage == 0) & unchanged
    assert good.mean() >= 0.95, (res.success.mean(), np.bincount(res.stage + 1), unchanged.mean())


def test_unreachable_targets_fail(g1_floating, ik_floating):
    robot = g1_floating
    q0 = np.tile(robot.stand_qpos(), (4, 1))
    t = hand_targets(robot, q0)
    for s in t:
        t[s][:, 0] += 2.0  # 2 m ahead of a robot whose base may not move
    res = ik_floating.solve(q0, t, free=["arms", "waist"])
    assert not res.success.any() and (res.pos_err > 1.0).all() and (res.stage == -1).all()


def test_masks_and_free_orientation(g1_floating, ik_floating):
    robot = g1_floating
    q0 = np.tile(robot.stand_qpos(), (3, 1))
    t = hand_targets(robot, q0)
    t["left_hand"][:, 2] += 0.1
    # Right hand inactive; left hand position only (orientation free).
    res = ik_floating.solve(q0, {"left_hand": {"pose": t["left_hand"], "rot_weight": 0.0},
                                 "right_hand": (t["right_hand"] + np.r_[1.0, 1.0, 1.0, 0, 0, 0, 0], np.zeros(3))})
    assert res.success.all()
    right = robot.group_qpos["right_arm"]
    assert np.abs(res.q[:, right] - q0[:, right]).max() < 1e-6


def test_bad_input(g1_floating, ik_floating):
    robot = g1_floating
    q0 = np.tile(robot.stand_qpos(), (2, 1))
    t = hand_targets(robot, q0)
    with pytest.raises(ValueError, match="targets: unknown end-effector 'nose'"):
        ik_floating.solve(q0, {"nose": t["left_hand"]})
    bad = t["left_hand"].copy()
    bad[0, 3:] *= 2.0
    with pytest.raises(ValueError, match=r"targets\['left_hand'\]: quaternions of rows \[0\]"):
        ik_floating.solve(q0, {"left_hand": bad})
    with pytest.raises(ValueError, match=r"targets\['left_hand'\]: expected shape \(2, 7\)"):
        ik_floating.solve(q0, {"left_hand": t["left_hand"][:, :3]})
    with pytest.raises(ValueError, match=r"q0: expected shape \(B, 25\)"):
        ik_floating.solve(q0[:, :5], t)
    near = t["left_hand"].copy()
    near[:, 3:] *= 1.0 + 1e-4
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        ik_floating.solve(q0, {"left_hand": near}, free=["arms"])
    assert any("normalising" in str(x.message) for x in w)
    nan = t["left_hand"].copy()
    nan[1, 0] = np.nan
    res = ik_floating.solve(q0, {"left_hand": nan}, free=["arms"])
    assert res.success[0] and not res.success[1]


def test_collision_aware_solutions_are_collision_free(g1_floating):
    from hmg_warp.collision import SphereCollision, World
    from hmg_warp.spheres import robot_spheres

    robot = g1_floating
    n = 32
    col = SphereCollision(robot, robot_spheres(robot, device=CPU), device=CPU, num_envs=n)
    ik = WholeBodyIK(robot, IKCfg(), device=CPU, collision=col)
    goal = np.tile(robot.stand_qpos(), (n, 1))
    arm = robot.group_qpos["right_arm"]
    lo, hi = robot.joint_limits()
    goal[:, arm] = np.clip(goal[:, arm] + np.random.default_rng(40).uniform(-0.9, 0.9, (n, len(arm))), lo[arm], hi[arm])
    t = hand_targets(robot, goal)
    # One table per environment, its top 10 cm under that environment's right-hand target.
    hand = t["right_hand"][:, :3]
    top = hand[:, 2] - 0.10
    world = World.make(n, boxes=(np.c_[hand[:, 0], hand[:, 1], top - 0.02][:, None], np.tile([1.0, 0, 0, 0], (n, 1, 1)),
                                 np.tile([0.25, 0.25, 0.02], (n, 1, 1))), device=CPU)
    env = np.arange(n)
    goal_free = col.query(goal, world, row_env=env).min_distance >= 0  # a collision-free solution exists
    assert goal_free.sum() >= 10
    q0 = np.tile(robot.stand_qpos(), (n, 1))
    targets = {"right_hand": t["right_hand"]}
    res = ik.solve(q0, targets, world=world, env=env)
    assert res.collision_free is not None
    check = col.query(res.q, world, row_env=env)
    assert (check.min_distance[res.success] >= 0).all()  # every reported success is free
    assert res.success[goal_free].mean() >= 0.8, (res.success[goal_free].mean(), goal_free.sum())
    # Without the world the same targets give colliding solutions: the term is doing work.
    plain = ik.solve(q0, targets)
    assert (col.query(plain.q, world, row_env=env).min_distance < 0).any()


def test_tracking_fast_path_follows_a_moving_target(g1_floating, ik_floating):
    """Per-step adaptation: warm-started from the last solution, 3 iterations a step keep the
    hands on targets that move 1 cm a step, moving only torso and arms."""
    robot = g1_floating
    n = 16
    q = np.tile(robot.stand_qpos(), (n, 1))
    start = hand_targets(robot, q)
    rng = np.random.default_rng(2)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    errs = []
    for step in range(1, 11):
        t = {s: v.copy() for s, v in start.items()}
        t["left_hand"][:, :3] += 0.01 * step * direction
        q, pe, re = ik_floating.track(q, t, iterations=3)
        errs.append(pe.max())
    assert max(errs) < 2e-3, errs
    base = robot.group_qpos["base"]
    assert np.abs(q[:, base] - robot.stand_qpos()[base]).max() < 1e-6


def test_tracking_reuses_buffers_without_aliasing_results(g1_floating, ik_floating):
    """Repeated track calls of one shape use cached buffers: results match a fresh solver and
    an earlier result is not overwritten by the next call (torch in, torch out)."""
    import torch

    robot = g1_floating
    q = torch.as_tensor(np.tile(robot.stand_qpos(), (8, 1)), dtype=torch.float32)
    t0 = hand_targets(robot, q.numpy().astype(np.float64))
    t1 = {s: v.copy() for s, v in t0.items()}
    t1["right_hand"][:, 2] += 0.05
    a, _, _ = ik_floating.track(q, t1)
    a_copy = a.clone()
    b, _, _ = ik_floating.track(a, t0)  # the last result as input, the same shape
    torch.testing.assert_close(a, a_copy)
    fresh = WholeBodyIK(robot, IKCfg(), device=CPU)
    fa, _, _ = fresh.track(q, t1)
    fb, _, _ = fresh.track(fa.clone(), t0)
    torch.testing.assert_close(a, fa, atol=1e-6, rtol=0)
    torch.testing.assert_close(b, fb, atol=1e-6, rtol=0)
    # Torch targets (the generator's, on its device) take the device path: the same result
    # (from a fresh damping: the solver carries it from call to call).
    ik_floating.reset_tracking()
    c, _, _ = ik_floating.track(q, {k: torch.as_tensor(v, dtype=torch.float32) for k, v in t1.items()})
    torch.testing.assert_close(c, a_copy, atol=1e-5, rtol=0)
    # Masks and weights in dict specs (the generator's: a bool mask per site, a per-row weight)
    # write the same targets on the device path as on the host path.
    mask, pw = np.arange(8) % 2 == 0, np.linspace(0.5, 1.5, 8)
    host = {"left_hand": {"pose": t1["left_hand"], "mask": mask, "rot_weight": 0.0},
            "right_hand": {"pose": t1["right_hand"], "pos_weight": pw, "rot_weight": 0.3}}
    dev = {"left_hand": {"pose": torch.as_tensor(t1["left_hand"], dtype=torch.float32),
                         "mask": torch.as_tensor(mask), "rot_weight": 0.0},
           "right_hand": {"pose": torch.as_tensor(t1["right_hand"], dtype=torch.float32),
                          "pos_weight": torch.as_tensor(pw, dtype=torch.float32), "rot_weight": 0.3}}
    ik_floating.reset_tracking()
    h, hpe, _ = ik_floating.track(q, host)
    ik_floating.reset_tracking()
    d, dpe, _ = ik_floating.track(q, dev)
    torch.testing.assert_close(d, h, atol=1e-5, rtol=0)
    torch.testing.assert_close(dpe, hpe, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="right_hand.*shape"):
        ik_floating.track(q, {"right_hand": torch.zeros(3, 7)})


def _problems(robot, ik, n, seed):
    q0, q = reachable_configs(robot, ik, n, seed)
    return q0, hand_targets(robot, q)


def _solve_twice(robot, ik, seed):
    q0, targets = _problems(robot, ik, 16, seed)
    first = ik.solve(q0, targets)
    again = ik.solve(q0, targets)  # the cached workspace (and, on CUDA, the captured graphs)
    return first, again


@pytest.mark.parametrize("device", [CPU, pytest.param("cuda:0", marks=requires_cuda)])
@pytest.mark.parametrize("embodiment", ["legged", "floating"])
def test_variable_jacobian_matches_finite_differences(embodiment, device, g1_legged, g1_floating):
    """ik_var_jacobian (from the FK's dof axes and anchors; the free base's yaw a turn about
    world z through the pelvis) against central differences of FK through to_qpos, in float64
    with MuJoCo; on CPU and CUDA."""
    import warp as wp
    from scipy.spatial.transform import Rotation

    from hmg_warp.kernels import ik as _k

    robot = g1_legged if embodiment == "legged" else g1_floating
    ik = WholeBodyIK(robot, IKCfg(), device=device)
    m, R = robot.model, 3
    q0 = random_qpos(robot, R, seed=2)
    x = ik.variables_of(q0).astype(np.float64)
    sites = np.array([robot.site_id("left_hand"), robot.site_id("right_hand")], np.int32)
    qpos = ik.to_qpos(x, q0)
    fk = ik.kin.buffers(R)
    ik.kin.launch_fk(wp.array(qpos, dtype=float, device=device), fk)
    nx, T = ik.nx, len(sites)
    jx = wp.zeros((T, 6, nx, R), dtype=float, device=device)
    free_idx = wp.array(np.arange(nx, dtype=np.int32), dtype=int, device=device)
    wp.launch(_k.ik_var_jacobian, dim=(T, nx, R), device=device,
              inputs=[ik.var_kind, ik.var_dof, int(ik.free_base), ik.kin._dof_rot, ik.kin._site_dof_mask,
                      wp.array(sites, dtype=int, device=device), fk.site_pos, fk.dof_axis, fk.dof_anchor, free_idx,
                      wp.zeros(0, dtype=int, device=device)],
              outputs=[jx])
    got = jx.numpy()
    d = mujoco.MjData(m)

    def poses(xx):
        q = ik.to_qpos(xx[None], q0[r:r + 1]).astype(np.float64)[0]  # the legs follow the height table
        if ik.free_base:
            q[3:7] /= np.linalg.norm(q[3:7])
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        return d.site_xpos[sites].copy(), d.site_xmat[sites].reshape(T, 3, 3).copy()

    h = 1e-3
    for r in range(R):
        for v in range(nx):
            xp, xm = x[r].copy(), x[r].copy()
            xp[v] += h
            xm[v] -= h
            (pp, Rp), (pm, Rm) = poses(xp), poses(xm)
            want_p = (pp - pm) / (2 * h)
            want_r = np.stack([Rotation.from_matrix(Rp[t] @ Rm[t].T).as_rotvec() for t in range(T)]) / (2 * h)
            np.testing.assert_allclose(got[:, :3, v, r], want_p, atol=2e-3, err_msg=f"pos var {v} row {r}")
            np.testing.assert_allclose(got[:, 3:, v, r], want_r, atol=2e-3, err_msg=f"rot var {v} row {r}")


def test_lm_step_solves_the_free_block_as_numpy_does():
    """ik_lm_accept + ik_lm_step against numpy: accept/reject, the damped system over the free variables
    only (a compact block) with the variables held that sit at a limit they are pushed
    against, the trust region and the limits; a frozen row keeps its best; a row stops on an
    accepted point within the stop errors (collision-free) or on a step below stop_step."""
    import warp as wp

    from hmg_warp.kernels import ik as _k

    rng = np.random.default_rng(0)
    R, nx = 8, 7
    free = np.array([1, 0, 1, 1, 0, 1, 1], bool)
    idx = np.flatnonzero(free)
    J = rng.normal(size=(R, 9, nx))
    H = np.einsum("rka,rkb->abr", J, J)  # (nx, nx, R), rows last
    g = rng.normal(size=(nx, R))
    cost = np.array([1.0, 5.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    best_cost = np.full(R, 2.0)  # row 1 rejects its trial
    active = np.array([1, 1, 1, 1, 0, 1, 1, 1])
    perr = np.full(R, 1.0)
    rerr = np.full(R, 1.0)
    perr[5] = rerr[5] = 1e-4  # row 5's accepted trial is within the stop errors: it stops there
    perr[7] = rerr[7] = 1e-4  # ... but row 7's collides: it goes on
    col_min = np.full(R, 0.1)
    col_min[7] = -0.01
    x = rng.uniform(-0.5, 0.5, (R, nx))
    best_x = rng.uniform(-0.5, 0.5, (R, nx))
    Hb = np.einsum("rka,rkb->abr", *(2 * [rng.normal(size=(R, 9, nx))]))
    gb = rng.normal(size=(nx, R))
    lam = np.array([1e-2, 1e-2, 1e-2, 10.0, 1e-2, 1e-2, 1e6, 1e-2])
    lo, hi = np.full(nx, -0.6), np.full(nx, 0.6)
    g[:, 2] *= 1e3  # row 2's step is cut by the trust region
    x[3, idx[0]], g[idx[0], 3] = -0.6, -5.0  # row 3: at its lower limit, pushed below it (held)
    x[3, idx[1]], g[idx[1], 3] = 0.6, -5.0  # ... at its upper limit, pulled back in (free)
    cost[6], gb[:, 6] = 5.0, 1e-9  # row 6 rejects, and its damped step is below stop_step: it stops
    max_step, stop_pos, stop_rot, stop_step = 0.3, 2e-4, 2e-3, 1e-5
    f32 = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device=CPU)  # noqa: E731
    arrs = {"active": wp.array(active.astype(np.int32), dtype=int, device=CPU), "x": f32(x), "best_x": f32(best_x),
            "best_cost": f32(best_cost), "Hb": f32(Hb), "gb": f32(gb), "lam": f32(lam)}
    idx_w = wp.array(idx.astype(np.int32), dtype=int, device=CPU)
    wp.launch(_k.ik_lm_accept, dim=(idx.size, R), device=CPU,
              inputs=[idx_w, f32(H), f32(g), f32(cost), arrs["best_cost"], arrs["active"]],
              outputs=[arrs["Hb"], arrs["gb"]])
    wp.launch(_k.ik_lm_step, dim=R, device=CPU,
              inputs=[f32(lo), f32(hi), max_step, idx_w, arrs["Hb"], arrs["gb"], f32(cost), f32(perr), f32(rerr),
                      f32(col_min), stop_pos, stop_rot, stop_step],
              outputs=[arrs[k] for k in ("active", "x", "best_x", "best_cost", "lam")])
    got = {k: v.numpy() for k, v in arrs.items()}
    np.testing.assert_array_equal(got["active"], [1, 1, 1, 1, 0, 0, 0, 1])
    for r in range(R):
        if not active[r]:
            np.testing.assert_allclose(got["x"][r], best_x[r], atol=1e-6)
            assert got["lam"][r] == np.float32(lam[r])
            continue
        accept = cost[r] < best_cost[r]
        bx = x[r] if accept else best_x[r]
        np.testing.assert_allclose(got["best_x"][r], bx, atol=1e-6)
        if r in (5, 6):  # stopped at its best point
            np.testing.assert_allclose(got["x"][r], bx, atol=1e-6)
            continue
        Hr, gr = (H[..., r], g[:, r]) if accept else (Hb[..., r], gb[:, r])
        l = lam[r] * (0.3 if accept else 5.0)
        held = ((bx <= lo + 1e-6) & (gr < 0)) | ((bx >= hi - 1e-6) & (gr > 0))
        sub = idx[~held[idx]]
        A = np.triu(Hr) + np.triu(Hr, 1).T
        A = A[np.ix_(sub, sub)]
        A[np.diag_indices_from(A)] = A.diagonal() * (1 + l) + l * 1e-3 + 1e-9
        dx = np.zeros(nx)
        dx[sub] = np.linalg.solve(A, gr[sub])
        dx *= min(1.0, max_step / np.linalg.norm(dx))
        want = bx.copy()
        want[idx] = np.clip(bx[idx] + dx[idx], lo[idx], hi[idx])
        np.testing.assert_allclose(got["x"][r], want, atol=2e-4, err_msg=str(r))
        np.testing.assert_allclose(got["lam"][r], l, rtol=1e-5)
    assert np.linalg.norm(got["x"][2] - x[2]) == pytest.approx(max_step, rel=1e-3)  # the trust region bit
    assert got["x"][3, idx[0]] == np.float32(-0.6) and got["x"][3, idx[1]] < 0.6  # held / released


def _record_and_rank_reference(solved, reach, cost, perr, rerr, col_min, qpos, best_x, x0, group, tol):
    """numpy: one stage's record (rows of unsolved problems) and the seed ranking, as the host
    did it before both moved to the device."""
    P, K = len(solved), len(cost) // len(solved)
    c, pe, re = (a.reshape(P, K) for a in (cost, perr, rerr))
    ok = np.isfinite(c) & (pe <= tol[0]) & (re <= tol[1]) & reach[:, None].astype(bool) & (col_min.reshape(P, K) >= 0)
    delta = np.abs(best_x.reshape(P, K, -1) - x0[:, None])
    moved = sum((delta[..., group == g].max(axis=2) > 1e-3) for g in range(group.max() + 1))
    change = delta.sum(axis=2)
    key_ok = np.where(np.isnan(change), np.inf, change)
    cost_c = np.clip(np.nan_to_num(c, nan=1e5, posinf=1e5), 0.0, 1e5)
    order = np.stack([np.lexsort((np.where(ok[p], key_ok[p], 0), np.where(ok[p], moved[p], 0),
                                  np.where(ok[p], 0, cost_c[p]), ~ok[p])) for p in range(P)])
    return ok, moved, change, order


def test_stage_record_and_seed_ranking_match_numpy():
    """ik_record_stage, ik_mark_solved and ik_rank_seeds against numpy: only unsolved problems
    are recorded; success needs finite cost, both tolerances, reach and no collision; seeds
    rank successful first by groups moved then total change, failed by clipped cost (NaN and
    inf last), ties in seed order."""
    import warp as wp

    from hmg_warp.kernels import ik as _k

    rng = np.random.default_rng(3)
    P, K, nx, nq = 7, 5, 6, 4
    R = P * K
    group = np.array([0, 0, 1, 1, 2, -1], np.int32)
    solved = np.array([0, 0, 1, 0, 0, 0, 0], np.int32)
    reach = np.array([1, 1, 1, 0, 1, 1, 1], np.int32)
    cost = rng.uniform(0, 2, R).astype(np.float32)
    cost[[1, 7, 30]] = [np.nan, np.inf, 1e7]
    perr = rng.choice([1e-3, 0.1], R).astype(np.float32)
    rerr = rng.choice([1e-3, 0.1], R, p=[0.8, 0.2]).astype(np.float32)
    col_min = rng.choice([0.05, -0.01], R, p=[0.85, 0.15]).astype(np.float32)
    x0 = rng.normal(size=(P, nx)).astype(np.float32)
    best_x = np.repeat(x0, K, axis=0) + rng.choice([0.0, 0.3], (R, nx), p=[0.7, 0.3]).astype(np.float32)
    perr[25:30] = rerr[25:30] = 1e-3  # problem 5: every seed succeeds, two tie exactly
    col_min[25:30] = 0.05
    best_x[27] = best_x[26]
    qpos = rng.normal(size=(R, nq)).astype(np.float32)
    tol = (0.01, 0.05)
    i32 = lambda a: wp.array(np.asarray(a, np.int32), dtype=int, device=CPU)  # noqa: E731
    f32 = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device=CPU)  # noqa: E731
    out = {k: wp.zeros(R, dtype=dt, device=CPU) for k, dt in
           (("cost", float), ("ok", int), ("perr", float), ("rerr", float), ("free", int), ("moved", int),
            ("change", float))}
    q_rec = wp.zeros((R, nq), dtype=float, device=CPU)
    for k in out:  # recognisable values where nothing is recorded
        out[k].fill_(-7)
    solved_w, stage_of = i32(solved), i32(np.full(P, -1))
    wp.launch(_k.ik_record_stage, dim=R, device=CPU,
              inputs=[i32(group), 3, tol[0], tol[1], 1e-3, i32(np.repeat(np.arange(P), K)), solved_w, i32(reach),
                      f32(cost), f32(perr), f32(rerr), f32(col_min), f32(qpos), f32(best_x), f32(x0)],
              outputs=[q_rec, *(out[k] for k in ("cost", "ok", "perr", "rerr", "free", "moved", "change"))])
    wp.launch(_k.ik_mark_solved, dim=P, device=CPU, inputs=[K, 2, out["ok"]], outputs=[solved_w, stage_of])
    ok, moved, change, order = _record_and_rank_reference(solved, reach, cost, perr, rerr, col_min, qpos, best_x,
                                                          x0, group, tol)
    got = {k: v.numpy().reshape(P, K) for k, v in out.items()}
    skip = solved.astype(bool)
    assert (got["ok"][skip] == -7).all() and (got["moved"][skip] == -7).all()  # problem 2 was not recorded
    np.testing.assert_array_equal(got["ok"][~skip], ok[~skip])
    np.testing.assert_array_equal(got["moved"][~skip], moved[~skip])
    np.testing.assert_allclose(got["change"][~skip], change[~skip], rtol=1e-6)
    np.testing.assert_array_equal(got["free"][~skip], (col_min.reshape(P, K) >= 0)[~skip])
    np.testing.assert_array_equal(got["cost"][~skip], np.where(np.isfinite(cost), cost, np.inf).reshape(P, K)[~skip])
    np.testing.assert_array_equal(q_rec.numpy().reshape(P, K, nq)[~skip], qpos.reshape(P, K, nq)[~skip])
    assert not ok[3].any()  # out of reach
    newly = ~skip & ok.any(axis=1)
    np.testing.assert_array_equal(solved_w.numpy(), skip | newly)
    np.testing.assert_array_equal(stage_of.numpy(), np.where(newly, 2, -1))

    keep = ~skip  # rank the recorded problems (problem 2's rows hold the fill values)
    rank = {k: wp.zeros(P, dtype=dt, device=CPU) for k, dt in (("success", int), ("perr", float), ("rerr", float),
                                                              ("free", int))}
    order_w, q_all = wp.zeros((P, K), dtype=int, device=CPU), wp.zeros((P, K, nq), dtype=float, device=CPU)
    wp.launch(_k.ik_rank_seeds, dim=P, device=CPU,
              inputs=[K, q_rec, *(out[k] for k in ("cost", "ok", "perr", "rerr", "free", "moved", "change"))],
              outputs=[order_w, q_all, rank["success"], rank["perr"], rank["rerr"], rank["free"]])
    np.testing.assert_array_equal(order_w.numpy()[keep], order[keep])
    np.testing.assert_array_equal(q_all.numpy()[keep], np.take_along_axis(qpos.reshape(P, K, nq), order[..., None],
                                                                           axis=1)[keep])
    best = order[:, 0]
    np.testing.assert_array_equal(rank["success"].numpy()[keep], ok[np.arange(P), best][keep])
    np.testing.assert_array_equal(rank["perr"].numpy()[keep], perr.reshape(P, K)[np.arange(P), best][keep])
    assert list(order_w.numpy()[5]).index(1) < list(order_w.numpy()[5]).index(2)  # the tie keeps seed order


def test_repeated_solves_reuse_the_workspace_without_carrying_state(g1_floating, ik_floating):
    first, again = _solve_twice(g1_floating, ik_floating, 11)
    np.testing.assert_array_equal(first.success, again.success)
    np.testing.assert_allclose(first.q_all, again.q_all, atol=1e-6)
    kept = {f: getattr(first, f).copy() for f in ("q", "q_all", "success", "pos_err", "rot_err", "stage")}
    other, _ = _solve_twice(g1_floating, ik_floating, 12)  # same shape, new problems
    for f, v in kept.items():  # a result owns its arrays: the next solve's buffers are not its own
        np.testing.assert_array_equal(getattr(first, f), v, err_msg=f)
    fresh = WholeBodyIK(g1_floating, IKCfg(), device=CPU).solve(*_problems(g1_floating, ik_floating, 16, 12))
    np.testing.assert_allclose(other.q_all, fresh.q_all, atol=1e-6)


@requires_cuda
def test_cuda_solves_and_tracking_match_cpu(g1_floating):
    """The same problems on CUDA (graphs on) and on the CPU: staged solves and the generator's
    collision-free ones (arms and waist, no world: the DexMimicGen+ baseline's), then a few
    tracking calls. Float rounding may send a seed elsewhere, so success and errors agree per
    problem set, not bit for bit."""
    import torch

    robot = g1_floating
    q0, staged = _problems(robot, WholeBodyIK(robot, device=CPU), 64, 7)
    # Upper bodies in the middle of their ranges on the standing base: reachable by arms and waist.
    rng = np.random.default_rng(7)
    lo, hi = robot.joint_limits()
    up = np.concatenate([robot.group_qpos[g] for g in ("left_arm", "right_arm", "waist")])
    q = np.tile(robot.stand_qpos(), (64, 1))
    q[:, up] = lo[up] + (hi[up] - lo[up]) * rng.uniform(0.3, 0.7, (64, up.size))
    upper = hand_targets(robot, q)
    cuda, cpu = WholeBodyIK(robot, IKCfg(), device="cuda:0"), WholeBodyIK(robot, IKCfg(), device=CPU)
    for free, targets in ((None, staged), (("arms", "waist"), upper)):
        a, b = cuda.solve(q0, targets, free=free), cpu.solve(q0, targets, free=free)
        assert abs(int(a.success.sum()) - int(b.success.sum())) <= 3, free
        both = a.success & b.success
        assert both.mean() > 0.6, free
        assert a.pos_err[both].max() <= IKCfg().pos_tol_m and b.pos_err[both].max() <= IKCfg().pos_tol_m
    qa = torch.as_tensor(a.q, dtype=torch.float32, device="cuda:0")
    qb = torch.as_tensor(a.q, dtype=torch.float32)
    for k in range(3):
        t = {s: v.copy() for s, v in upper.items()}
        t["right_hand"][:, 2] += 0.01 * (k + 1)
        qa, pa, _ = cuda.track(qa, t)
        qb, pb, _ = cpu.track(qb, t)
        # Arms and waist are redundant for two hand poses and each row's LM damping accepts or
        # rejects a step on a float comparison, so a few joints may take another null-space
        # path (H100, 037ebc3: 15 of 1600 joints off by up to 4.5e-3 rad); the hands agree.
        np.testing.assert_allclose(pa.cpu().numpy(), pb.numpy(), atol=1e-3)
        np.testing.assert_allclose(qa.cpu().numpy(), qb.numpy(), atol=2e-2)
        assert (np.abs(qa.cpu().numpy() - qb.numpy()) > 2e-3).mean() < 0.05


@requires_cuda
def test_cuda_graph_solve_matches_uncaptured(g1_floating):
    q0, targets = _problems(g1_floating, WholeBodyIK(g1_floating, device=CPU), 64, 5)
    graphed = WholeBodyIK(g1_floating, IKCfg(graph=True), device="cuda:0")
    plain = WholeBodyIK(g1_floating, IKCfg(graph=False), device="cuda:0")
    a, b = graphed.solve(q0, targets), plain.solve(q0, targets)
    a2 = graphed.solve(q0, targets)
    np.testing.assert_array_equal(a.success, b.success)
    np.testing.assert_allclose(a.q, b.q, atol=1e-5)
    np.testing.assert_allclose(a2.q, b.q, atol=1e-5)


@requires_cuda
def test_cuda_graph_tracking_matches_uncaptured(g1_floating):
    """The tracking fast path replays one captured graph per shape: the same results as plain
    launches over calls that move the targets, carry the damping and reset some rows."""
    import torch

    robot = g1_floating
    q = torch.as_tensor(np.tile(robot.stand_qpos(), (16, 1)), dtype=torch.float32, device="cuda:0")
    t0 = hand_targets(robot, q.cpu().numpy().astype(np.float64))
    graphed = WholeBodyIK(robot, IKCfg(graph=True), device="cuda:0")
    plain = WholeBodyIK(robot, IKCfg(graph=False), device="cuda:0")
    qa, qb = q.clone(), q.clone()
    for k in range(4):
        t = {s: torch.as_tensor(v, dtype=torch.float32, device="cuda:0") for s, v in t0.items()}
        t["right_hand"][:, 2] += 0.02 * (k + 1)
        if k == 2:
            graphed.reset_tracking([1, 5])
            plain.reset_tracking([1, 5])
        qa, pa, _ = graphed.track(qa, t)
        qb, pb, _ = plain.track(qb, t)
        torch.testing.assert_close(qa, qb, atol=1e-5, rtol=0)
        torch.testing.assert_close(pa, pb, atol=1e-6, rtol=0)
    assert len(next(iter(graphed._workspaces.values()))["graphs"]) == 1
