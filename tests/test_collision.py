"""Sphere collision queries against a numpy brute force (CPU device), gradients against
finite differences, the table scenario, shrink-in-collision and held objects."""

import mujoco
import numpy as np
import pytest
import trimesh

from conftest import CPU, random_qpos, requires_cuda
from hmg_warp.collision import CollisionCfg, SphereCollision, World


@pytest.fixture(scope="module")
def g1f_spheres(g1_floating):
    from hmg_warp.spheres import robot_spheres

    return robot_spheres(g1_floating, device=CPU)


def hinge(d, eta):
    return np.where(d < 0, -d + eta / 2, np.where(d < eta, (eta - d) ** 2 / (2 * eta), 0.0))


def world_centers(robot, col, q, env):
    """Sphere centres from plain MuJoCo FK (independent of the Warp FK)."""
    m = robot.model
    d = mujoco.MjData(m)
    local = col.sphere_local.numpy()
    out = np.zeros((len(q), col.S, 3))
    for r in range(len(q)):
        d.qpos[:] = q[r]
        mujoco.mj_kinematics(m, d)
        R = d.xmat[col.sphere_body_np].reshape(-1, 3, 3)
        out[r] = d.xpos[col.sphere_body_np] + np.einsum("sij,sj->si", R, local[env[r]])
    return out


def box_sdf(p, h):
    q = np.abs(p) - h
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def quat_mat(q):
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    return R.reshape(3, 3)


def brute_force(robot, col, world_np, q, env, eta, moves=None):
    """Per row: (min self, min world, cost) by explicit loops over all pairs and obstacles;
    ``moves`` (S,) bool: only pairs with a moving sphere and moving spheres against the world."""
    c = world_centers(robot, col, q, env)
    radii = col.radii.numpy()
    pi, pj = col.spheres.pairs.T  # robot_spheres' own pair list (no held objects here)
    moves = np.ones(col.S, bool) if moves is None else moves
    out = []
    for r in range(len(q)):
        e, rr, cr = env[r], radii[env[r]], c[r]
        act = (rr[pi] > 0) & (rr[pj] > 0) & (moves[pi] | moves[pj])
        ds = np.linalg.norm(cr[pi] - cr[pj], axis=-1) - rr[pi] - rr[pj]
        ds = ds[act]
        live = (rr > 0) & moves
        dw = []
        sc, sr = world_np["spheres"]
        ok = sr[e] > 0
        dw.append((np.linalg.norm(cr[live][:, None] - sc[e][ok][None], axis=-1) - rr[live][:, None] - sr[e][ok][None]).ravel())
        bp, bq, bh = world_np["boxes"]
        for k in range(bp.shape[1]):
            if bh[e, k, 0] > 0:
                R = quat_mat(bq[e, k])
                p = (cr[live] - bp[e, k]) @ R
                dw.append(box_sdf(p, bh[e, k]) - rr[live])
        pn, po = world_np["planes"]
        dw.append((cr[live] @ pn[0].T - po[0]).ravel() - np.repeat(rr[live], pn.shape[1]))
        for mesh, pos, quat in world_np.get("meshes", []):  # meshes are boxes here: exact SDF
            R = quat_mat(quat)
            p = (cr[live] - pos) @ R
            dw.append(box_sdf(p, mesh.extents / 2) - rr[live])
        dw = np.concatenate(dw)
        out.append((ds.min(), dw.min(), hinge(ds, eta).sum() + hinge(dw, eta).sum()))
    return np.array(out)


def make_world(E, seed=0, mesh=False):
    rng = np.random.default_rng(seed)
    sc = rng.uniform([-0.1, -0.5, 0.5], [0.6, 0.5, 1.2], (E, 64, 3))
    sr = rng.uniform(0.02, 0.06, (E, 64))
    sr[:, -4:] = 0.0  # unused slots
    bp = rng.uniform([0.2, -0.5, 0.3], [0.7, 0.5, 1.0], (E, 8, 3))
    bq = rng.normal(size=(E, 8, 4))
    bq /= np.linalg.norm(bq, axis=-1, keepdims=True)
    bh = rng.uniform(0.03, 0.15, (E, 8, 3))
    planes = (np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]), np.array([0.0, -0.9]))
    meshes = []
    if mesh:
        box = trimesh.creation.box((0.3, 0.5, 0.1))
        meshes = [(box, np.array([0.45, 0.0, 0.75]), np.array([0.98, 0.0, 0.0, 0.2]) / np.linalg.norm([0.98, 0, 0, 0.2]))]
    w = World.make(E, spheres=(sc, sr), boxes=(bp, bq, bh), planes=planes, meshes=meshes, device=CPU)
    return w, {"spheres": (sc, sr), "boxes": (bp, bq, bh), "planes": (planes[0][None], planes[1][None]),
               "meshes": meshes}


def test_queries_match_brute_force(g1_floating, g1f_spheres):
    E, B = 3, 12
    col = SphereCollision(g1_floating, g1f_spheres, device=CPU, num_envs=E)
    world, world_np = make_world(E, mesh=True)
    q = random_qpos(g1_floating, B, seed=11)
    q[:, g1_floating.group_qpos["base"]] = np.random.default_rng(1).uniform([-0.2, -0.2, 0.6, -0.5],
                                                                             [0.2, 0.2, 0.8, 0.5], (B, 4))
    env = np.arange(B) % E
    res = col.query(q, world, row_env=env)
    ref = brute_force(g1_floating, col, world_np, q, env, col.cfg.activation_m)
    assert np.abs(res.min_self - ref[:, 0]).max() < 1e-5
    assert np.abs(res.min_world - ref[:, 1]).max() < 1e-5
    assert np.abs(res.min_distance - ref[:, :2].min(1)).max() < 1e-5
    assert np.abs(res.cost - ref[:, 2]).max() < 1e-5 * max(1.0, np.abs(ref[:, 2]).max())
    assert np.array_equal(res.in_collision, ref[:, :2].min(1) < 0)
    assert len(set(np.round(res.min_distance, 6))) > 3  # the rows differ


def test_self_kernels_agree_with_brute_force(g1_floating, g1f_spheres):
    """Both self-collision kernels (bounds-pruned groups, the flat pair list) give the brute
    force's distances, costs and the same gradients: uncapped, capped and on a moving subset."""
    E, B, eta = 2, 8, 0.005
    world, world_np = make_world(E, seed=4)
    q = random_qpos(g1_floating, B, seed=12)
    env = np.arange(B) % E
    la = g1_floating.group_qpos["left_arm"]
    out = {}
    for kind in ("groups", "dense", "pairs", "auto"):
        col = SphereCollision(g1_floating, g1f_spheres, CollisionCfg(activation_m=eta, self_kernel=kind,
                                                                     pairs_per_thread=7), device=CPU, num_envs=E)
        full = col.query(q, world, row_env=env, grad=True)
        capped = col.query(q, world, row_env=env, self_cap_m=0.005, grad=True)
        sub = col.query(q, world, row_env=env, subset=col.moving(la))
        out[kind] = (full, capped, sub)
    ref = brute_force(g1_floating, col, world_np, q, env, eta)
    moves = np.zeros(col.S, bool)
    moves[col.moving(la).all_idx.numpy()] = True
    ref_sub = brute_force(g1_floating, col, world_np, q, env, eta, moves=moves)
    assert (ref[:, 0] < 0.005).any() and (ref[:, 0] > 0.005).any()  # the cap clips some rows
    for kind, (full, capped, sub) in out.items():
        assert np.abs(full.min_self - ref[:, 0]).max() < 1e-5, kind
        assert np.abs(capped.min_self - np.minimum(ref[:, 0], 0.005)).max() < 1e-5, kind
        assert np.abs(sub.min_self - ref_sub[:, 0]).max() < 1e-5, kind
        for r in (full, capped):
            assert np.abs(r.cost - ref[:, 2]).max() < 1e-5 * max(1.0, np.abs(ref[:, 2]).max()), kind
    g = out["groups"][0].grad
    assert np.abs(g).max() > 1e-3
    for kind in ("dense", "pairs"):
        assert np.abs(g - out[kind][0].grad).max() < 1e-4 * max(1.0, np.abs(g).max()), kind
    with pytest.raises(ValueError, match="self_kernel='bvh' must be"):
        SphereCollision(g1_floating, g1f_spheres, CollisionCfg(self_kernel="bvh"), device=CPU)


def sphere_world_minima(robot, col, world_np, q, env):
    """(B, num_robot) every robot sphere's world minimum by brute force (no meshes)."""
    c = world_centers(robot, col, q, env)[:, :col.num_robot]
    out = np.full(c.shape[:2], np.inf)
    for r in range(len(q)):
        e, rr, cr = env[r], col.radii.numpy()[env[r], :col.num_robot], c[r]
        sc, sr = world_np["spheres"]
        ok = sr[e] > 0
        out[r] = (np.linalg.norm(cr[:, None] - sc[e][ok][None], axis=-1) - rr[:, None] - sr[e][ok][None]).min(1)
        bp, bq, bh = world_np["boxes"]
        for k in range(bp.shape[1]):
            out[r] = np.minimum(out[r], box_sdf((cr - bp[e, k]) @ quat_mat(bq[e, k]), bh[e, k]) - rr)
        pn, po = world_np["planes"]
        out[r] = np.minimum(out[r], (cr @ pn[0].T - po[0]).min(1) - rr)
    return out


def test_per_sphere_world_minima_are_exact_below_their_cap(g1_floating, g1f_spheres):
    """buf.sphere_min: exact everywhere in a plain launch (one thread per sphere); below the
    activation distance under a world_cap_m (a sphere group skips obstacles farther than its
    nearest one), below each row's cap with world_cap_rows (the planners' segment test), reading
    that cap beyond; min_world (up to its cap) and the cost exact in all three."""
    import warp as wp

    E, B, eta, wcap = 2, 10, 0.05, 0.8
    col = SphereCollision(g1_floating, g1f_spheres, CollisionCfg(activation_m=eta), device=CPU, num_envs=E)
    world, world_np = make_world(E, seed=5)
    q = random_qpos(g1_floating, B, seed=21)
    q[:, g1_floating.group_qpos["base"]] = np.random.default_rng(2).uniform([-0.2, -0.2, 0.6, -0.5],
                                                                             [0.2, 0.2, 0.8, 0.5], (B, 4))
    env = np.arange(B) % E
    ref = sphere_world_minima(g1_floating, col, world_np, q, env)
    full = brute_force(g1_floating, col, world_np, q, env, eta)
    caps = np.linspace(0.06, 0.6, B)
    rows = wp.array(env.astype(np.int32), dtype=int, device=CPU)
    for mode in ("plain", "world_cap_m", "row caps"):
        row_caps = wp.array(caps, dtype=float, device=CPU) if mode == "row caps" else None
        buf = col.buffers(B, grad=False)
        col.launch(wp.array(q.astype(np.float32), dtype=float, device=CPU), world, rows, buf,
                   world_cap_m=wcap if mode == "world_cap_m" else None, world_cap_rows=row_caps)
        got = col.sphere_world_minima(buf, row_caps)[:, :col.num_robot]
        if mode == "plain":
            np.testing.assert_allclose(got, ref, atol=1e-5)
            np.testing.assert_allclose(buf.min_world.numpy(), full[:, 1], atol=1e-5)
        else:
            lim = np.full((B, 1), eta) if mode == "world_cap_m" else caps[:, None]
            below = ref < lim
            assert below.sum() > 20 and (~below).sum() > 20, mode
            assert np.abs(got[below] - ref[below]).max() < 1e-5
            if mode == "world_cap_m":
                assert (got[~below] >= eta - 1e-6).all()
                np.testing.assert_allclose(buf.min_world.numpy(), np.minimum(full[:, 1], wcap), atol=1e-5)
            else:
                np.testing.assert_allclose(got[~below], np.broadcast_to(lim, got.shape)[~below], rtol=1e-6)
                np.testing.assert_allclose(buf.min_world.numpy(), np.minimum(full[:, 1], caps), atol=1e-5)
        np.testing.assert_allclose(buf.cost.numpy(), full[:, 2], rtol=1e-4, atol=1e-6)


def test_sphere_groups_are_compact_runs_of_one_body(g1_floating, g1f_spheres):
    col = SphereCollision(g1_floating, g1f_spheres, CollisionCfg(group_size=8), device=CPU)
    sp, st = col.spheres, col.group_start_np
    assert (np.diff(st) >= 1).all() and (np.diff(st) <= 8).all() and st[-1] == len(g1f_spheres)
    for a, z in zip(st[:-1], st[1:]):
        assert len(set(sp.body[a:z].tolist())) == 1
    # The same spheres and pairs, reordered.
    key = lambda s, i: (int(s.body[i]), *np.round(s.centers[i], 6), round(float(s.radii[i]), 6))  # noqa: E731
    assert sorted(key(sp, i) for i in range(len(sp))) == sorted(key(g1f_spheres, i) for i in range(len(sp)))
    pairs = lambda s: sorted(tuple(sorted((key(s, i), key(s, j)))) for i, j in s.pairs)  # noqa: E731
    assert pairs(sp) == pairs(g1f_spheres)
    assert (sp.pairs[:, 0] < sp.pairs[:, 1]).all()


def test_moving_subset_matches_brute_force_on_the_spheres_that_move(g1_floating, g1f_spheres):
    """The planner's restricted query: only the spheres below the free joints and the pairs
    with a moving end; the rest of the robot is where the start left it."""
    col = SphereCollision(g1_floating, g1f_spheres, device=CPU, num_envs=2)
    world, world_np = make_world(2, seed=3)
    m = g1_floating.model
    la = g1_floating.group_qpos["left_arm"]
    sub = col.moving(la)
    arm_bodies = {int(m.jnt_bodyid[j]) for j in range(m.njnt) if m.jnt_qposadr[j] in set(la.tolist())}
    below = [b for b in range(m.nbody) if any(x in arm_bodies for x in _chain(m, b))]
    moves = np.isin(col.sphere_body_np, below)
    assert set(sub.robot_idx.numpy()) == set(np.nonzero(moves[:col.num_robot])[0])
    assert 0 < sub.num_spheres < col.num_robot and 0 < sub.num_pairs < len(g1f_spheres.pairs)
    q = np.tile(g1_floating.stand_qpos(), (10, 1))
    q[:, la] = random_qpos(g1_floating, 10, seed=5)[:, la]
    env = np.arange(10) % 2
    res = col.query(q, world, row_env=env, subset=sub)
    ref = brute_force(g1_floating, col, world_np, q, env, col.cfg.activation_m, moves=moves)
    assert np.abs(res.min_self - ref[:, 0]).max() < 1e-5
    assert np.abs(res.min_world - ref[:, 1]).max() < 1e-5
    assert np.abs(res.cost - ref[:, 2]).max() < 1e-5 * max(1.0, np.abs(ref[:, 2]).max())
    full = col.query(q, world, row_env=env)
    assert (full.min_distance <= res.min_distance + 1e-6).all()
    # Self distances resolved up to a cap (the planners' candidates): min(true, cap), the world
    # and the cost unchanged.
    cap, eta = 0.01, 0.005
    fine = SphereCollision(g1_floating, g1f_spheres, CollisionCfg(activation_m=eta), device=CPU, num_envs=2)
    ref = brute_force(g1_floating, fine, world_np, q, env, eta, moves=moves)
    assert (ref[:, 0] < cap).any() and (ref[:, 0] > cap).any()  # the cap clips some
    capped = fine.query(q, world, row_env=env, subset=fine.moving(la), self_cap_m=cap)
    assert np.abs(capped.min_self - np.minimum(ref[:, 0], cap)).max() < 1e-5
    assert np.abs(capped.min_world - ref[:, 1]).max() < 1e-5
    assert np.abs(capped.cost - ref[:, 2]).max() < 1e-5 * max(1.0, np.abs(ref[:, 2]).max())
    both = fine.query(q, world, row_env=env, subset=fine.moving(la), self_cap_m=cap, world_cap_m=cap)
    assert (ref[:, 1] < cap).any() and (ref[:, 1] > cap).any()
    assert np.abs(both.min_world - np.minimum(ref[:, 1], cap)).max() < 1e-5
    assert np.abs(both.cost - ref[:, 2]).max() < 1e-5 * max(1.0, np.abs(ref[:, 2]).max())
    with pytest.raises(ValueError, match="self_cap_m=0.001: must be >= the activation distance"):
        fine.query(q, world, row_env=env, self_cap_m=0.001)
    with pytest.raises(ValueError, match="world_cap_m=0.001: must be >= the activation distance"):
        fine.query(q, world, row_env=env, world_cap_m=0.001)
    # A later launch of the same rows that changes only the moving joints recomputes only what
    # moves (moving_only) and matches a fresh launch.
    import warp as wp

    q2 = q.copy()
    q2[:, la] = random_qpos(g1_floating, 10, seed=6)[:, la]
    rows = wp.array(env.astype(np.int32), dtype=int, device=CPU)
    buf, fk = col.buffers(10, grad=False), col.kin.buffers(10)
    col.launch(wp.array(q.astype(np.float32), dtype=float, device=CPU), world, rows, buf, fk=fk, subset=sub)
    col.launch(wp.array(q2.astype(np.float32), dtype=float, device=CPU), world, rows, buf, fk=fk, subset=sub,
               moving_only=True)
    fresh = col.query(q2, world, row_env=env, subset=sub)
    assert np.abs(buf.min_all.numpy() - fresh.min_distance).max() < 1e-6
    assert np.abs(buf.cost.numpy() - fresh.cost).max() < 1e-6
    ref2 = brute_force(g1_floating, col, world_np, q2, env, col.cfg.activation_m, moves=moves)
    assert np.abs(buf.min_self.numpy() - ref2[:, 0]).max() < 1e-5
    with pytest.raises(ValueError, match="moving_only: needs the subset"):
        col.launch(wp.array(q2.astype(np.float32), dtype=float, device=CPU), world, rows, buf, moving_only=True)
    everything = col.moving(np.arange(m.nq))  # the free joint moves every body
    assert everything.num_pairs == len(g1f_spheres.pairs) and everything.num_spheres == col.num_robot


def _chain(m, b):
    while b > 0:
        yield b
        b = int(m.body_parentid[b])


def test_gradient_matches_finite_differences(g1_floating, g1f_spheres):
    col = SphereCollision(g1_floating, g1f_spheres, CollisionCfg(activation_m=0.05), device=CPU)
    world, _ = make_world(1, seed=2, mesh=True)
    q = random_qpos(g1_floating, 4, seed=5)
    q[:, g1_floating.group_qpos["base"]] = [0.0, 0.0, 0.7, 0.0]
    res = col.query(q, world, grad=True)
    m = g1_floating.model
    eps = 1e-3
    checked = 0
    for k in range(m.nv):
        dq = np.zeros(m.nv)
        dq[k] = 1.0
        qp, qm = q.copy(), q.copy()
        for r in range(len(q)):
            mujoco.mj_integratePos(m, qp[r], dq, eps)
            mujoco.mj_integratePos(m, qm[r], dq, -eps)
        fd = (col.query(qp, world).cost - col.query(qm, world).cost) / (2 * eps)
        assert np.abs(fd - res.grad[:, k]).max() < 2e-2 * max(1.0, np.abs(fd).max()), k
        checked += int(np.abs(fd).max() > 1e-3)
    assert checked >= 5  # the test exercised real gradients


def test_buffer_cache_keeps_the_recent_shapes_only(g1_floating, g1f_spheres):
    """buffers() returns the same set for a shape asked again, and keeps only the few most
    recently used shapes (the planners ask for a new row count at nearly every call)."""
    from hmg_warp.collision import _CACHED_SHAPES

    col = SphereCollision(g1_floating, g1f_spheres, CollisionCfg(), device=CPU, num_envs=1)
    kept = col.buffers(3, grad=True)
    for n in range(10, 10 + 3 * _CACHED_SHAPES):
        col.buffers(n, grad=False)
        assert col.buffers(3, grad=True) is kept  # used again each time: never the oldest
        assert len(col._bufs) <= _CACHED_SHAPES
    assert (10, False) not in col._bufs and (9 + 3 * _CACHED_SHAPES, False) in col._bufs
    assert kept.centers.shape == (3, col.S) and kept.grad_q.shape == (3, g1_floating.model.nv)


def test_masked_launch_computes_only_the_marked_rows(g1_floating, g1f_spheres):
    """row_on (the IK's solved rows): the marked rows equal a fresh launch at the new
    configurations, every output of the others stays what the earlier launch left, FK included."""
    import warp as wp

    from hmg_warp.collision import _Buffers

    col = SphereCollision(g1_floating, g1f_spheres, CollisionCfg(activation_m=0.05), device=CPU, num_envs=2)
    world, _ = make_world(2, seed=4, mesh=True)
    q1, q2 = random_qpos(g1_floating, 8, seed=7), random_qpos(g1_floating, 8, seed=8)
    for q in (q1, q2):
        q[:, g1_floating.group_qpos["base"]] = [0.0, 0.0, 0.7, 0.0]
    env = np.arange(8) % 2
    rows = wp.array(env.astype(np.int32), dtype=int, device=CPU)
    on = np.array([1, 0, 1, 1, 0, 0, 1, 0], np.int32)
    fields = ("centers", "min_self", "min_world", "min_all", "hit", "cost", "grad_q", "sphere_min")

    def launch(q, row_on=None, buf=None, fk=None):
        buf, fk = buf or col.buffers(8, grad=True), fk or col.kin.buffers(8)
        mask = None if row_on is None else wp.array(row_on, dtype=int, device=CPU)
        col.launch(wp.array(q.astype(np.float32), dtype=float, device=CPU), world, rows, buf, fk=fk, row_on=mask)
        return buf, fk

    def snap(buf, fk):
        out = {k: getattr(buf, k).numpy().copy() for k in fields}
        out["body_pos"] = fk.body_pos.numpy().copy()
        return out

    buf, fk = launch(q1)
    before = snap(buf, fk)
    launch(q2, on, buf, fk)
    after = snap(buf, fk)
    fresh = snap(*launch(q2, buf=_Buffers(8, col.S, col.num_groups, col.model.nv, CPU, True), fk=col.kin.buffers(8)))
    assert (before["min_all"][on == 1] != fresh["min_all"][on == 1]).all()  # the rows did change
    for k in after:
        np.testing.assert_allclose(after[k][on == 1], fresh[k][on == 1], atol=1e-6, err_msg=k)
        np.testing.assert_array_equal(after[k][on == 0], before[k][on == 0], err_msg=k)


def test_trajectory_matches_waypoint_queries(g1_floating, g1f_spheres):
    col = SphereCollision(g1_floating, g1f_spheres, device=CPU)
    world, _ = make_world(1, seed=3)
    q0 = random_qpos(g1_floating, 2, seed=8)
    q1 = random_qpos(g1_floating, 2, seed=9)
    for q in (q0, q1):
        q[:, g1_floating.group_qpos["base"]] = [0.0, 0.0, 0.7, 0.0]
    traj = np.stack([q0, 0.5 * (q0 + q1), q1], axis=1)  # (B=2, T=3, nq)
    res = col.query_trajectory(traj, world, substeps=4)
    assert res.min_distance.shape == (2, 9)
    direct = col.query(traj[:, 1], world).min_distance
    assert np.allclose(res.min_distance[:, 4], direct, atol=1e-6)  # waypoint 1 = dense index 4
    assert np.allclose(res.traj_min_distance, res.min_distance.min(1))


def test_thin_obstacle_between_waypoints_is_caught(g1_floating, g1f_spheres):
    """A 2 cm wall the hand jumps across between two waypoints: caught only with substeps."""
    col = SphereCollision(g1_floating, g1f_spheres, CollisionCfg(self_collision=False), device=CPU)
    robot = g1_floating
    q = np.tile(robot.stand_qpos(), (1, 1))
    qa, qb = q.copy(), q.copy()
    base_y = robot.group_qpos["base"][1]
    qa[0, base_y], qb[0, base_y] = -0.8, 0.8  # the whole robot slides 1.6 m sideways
    wall = World.make(1, boxes=(np.array([[0.0, 0.0, 0.8]]), np.array([[1.0, 0, 0, 0]]),
                                np.array([[1.0, 0.01, 1.0]])), device=CPU)
    traj = np.stack([qa, qb], axis=1)
    coarse = col.query_trajectory(traj, wall, substeps=1)
    fine = col.query_trajectory(traj, wall, substeps=32)
    assert not coarse.in_collision[0] and fine.in_collision[0]


def test_arm_in_table_collides_standing_pose_does_not(g1_floating, g1f_spheres):
    robot = g1_floating
    col = SphereCollision(robot, g1f_spheres, device=CPU)
    # A table top 30-60 cm in front of the pelvis, 80-86 cm high.
    table = World.make(1, boxes=(np.array([[0.45, 0.0, 0.83]]), np.array([[1.0, 0, 0, 0]]),
                                 np.array([[0.15, 0.4, 0.03]])), planes=World.floor(), device=CPU)
    stand = robot.stand_qpos()
    reach = stand.copy()
    # Right forearm straight forward at elbow height: the hand (x 0.36, z 0.86) is in the top.
    for j in ("right_shoulder_pitch_joint", "right_shoulder_roll_joint", "right_elbow_joint"):
        reach[robot.model.joint(j).qposadr[0]] = 0.0
    res = col.query(np.stack([stand, reach]), table)
    assert not res.in_collision[0], res.min_distance
    assert res.in_collision[1], res.min_distance
    assert res.min_world[1] < 0 < res.min_world[0]


def test_shrink_in_collision_and_restore(g1_floating, g1f_spheres):
    robot = g1_floating
    col = SphereCollision(robot, g1f_spheres, CollisionCfg(self_collision=False), device=CPU, num_envs=2)
    stand = robot.stand_qpos()
    hand = col.sphere_bodies(["right_wrist_yaw_link", "right_hand_finger_a", "right_hand_finger_b"])
    centers = world_centers(robot, col, stand[None], [0])[0]
    # An object sphere touching the right hand (a grasped object) in env 0 only.
    # (one whose object sphere reaches no sphere outside the allowed bodies)
    r = col.radii.numpy()[0]
    other = (hand == 0) & (r > 0)
    gap = np.array([(np.linalg.norm(centers[other] - c, axis=1) - r[other]).min() for c in centers])
    k = int(np.nonzero((hand != 0) & (r > 0) & (gap > 0.035))[0][0])
    obj = np.zeros((2, 1, 3))
    obj[:] = centers[k]
    rad = np.array([[0.03], [0.0]])
    world = World.make(2, spheres=(obj, rad), device=CPU)
    before = col.query(np.stack([stand, stand]), world, row_env=[0, 1])
    assert before.in_collision[0] and not before.in_collision[1]
    r0 = col.radii.numpy().copy()
    with col.shrink_in_collision(np.stack([stand, stand]), world,
                                 ["right_wrist_yaw_link", "right_hand_finger_a", "right_hand_finger_b"]):
        during = col.query(np.stack([stand, stand]), world, row_env=[0, 1])
        shrunk = col.radii.numpy()
        assert not during.in_collision[0]
        assert np.array_equal(shrunk[1], r0[1])  # env 1 had nothing to shrink
        assert np.array_equal(shrunk[0][hand == 0], r0[0][hand == 0])  # only allowed bodies change
    assert np.array_equal(col.radii.numpy(), r0)


def test_held_object_spheres_move_with_the_hand(g1_floating, g1f_spheres):
    robot = g1_floating
    col = SphereCollision(robot, g1f_spheres, device=CPU, num_envs=2)
    stand = robot.stand_qpos()
    T = np.eye(4)
    T[:3, 3] = [0.25, 0.0, 0.0]  # 10 cm beyond the grasp point
    col.attach("right", [0], np.zeros((1, 3)), np.array([0.05]), T)
    # A box just where the held sphere is in env 0.
    m = robot.model
    d = mujoco.MjData(m)
    d.qpos[:] = stand
    mujoco.mj_kinematics(m, d)
    hb = col.hand_body["right"]
    p = d.xpos[hb] + d.xmat[hb].reshape(3, 3) @ T[:3, 3]
    box = World.make(2, boxes=(np.array([p]), np.array([[1.0, 0, 0, 0]]), np.array([[0.02, 0.02, 0.02]])),
                     device=CPU)
    res = col.query(np.stack([stand, stand]), box, row_env=[0, 1])
    assert res.min_world[0] < 0 < res.min_world[1]
    # Held spheres also collide with the rest of the robot: move one onto the left hand.
    lh = col.hand_body["left"]
    T_left = np.eye(4)
    T_left[:3, 3] = d.xmat[hb].reshape(3, 3).T @ (d.xpos[lh] - d.xpos[hb])
    free = col.query(np.stack([stand, stand]), row_env=[0, 1]).min_self
    col.attach("right", [1], np.zeros((1, 3)), np.array([0.03]), T_left)
    hit = col.query(np.stack([stand, stand]), row_env=[0, 1]).min_self
    assert hit[1] < 0 < free[1]
    # ... unless the object is carried in both hands: then the left hand holds it too.
    col.attach("right", [1], np.zeros((1, 3)), np.array([0.03]), T_left, both_hands=True)
    both = col.query(np.stack([stand, stand]), row_env=[0, 1]).min_self
    assert both[1] == pytest.approx(free[1], abs=1e-6)
    col.attach("right", [1], np.zeros((1, 3)), np.array([0.03]), T_left)  # one hand again: it hits
    assert col.query(np.stack([stand, stand]), row_env=[0, 1]).min_self[1] < 0
    col.detach("right", [0, 1])
    assert col.query(stand[None], box).min_world[0] > 0 and not col.held_active


def test_bad_input(g1_floating, g1f_spheres):
    col = SphereCollision(g1_floating, g1f_spheres, device=CPU, num_envs=2)
    with pytest.raises(ValueError, match=r"qpos: expected shape \(B, 25\)"):
        col.query(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="row_env: indices must lie in"):
        col.query(np.tile(g1_floating.stand_qpos(), (2, 1)), row_env=[0, 5])
    with pytest.raises(ValueError, match="world: built for num_envs=1"):
        col.query(np.tile(g1_floating.stand_qpos(), (2, 1)), World.make(1, device=CPU))
    with pytest.raises(ValueError, match=r"boxes\[0\] \(pos\)"):
        World.make(2, boxes=(np.zeros((3, 4, 3)), np.zeros((4, 4)), np.zeros((4, 3))), device=CPU)


@requires_cuda
def test_cuda_matches_cpu(g1_floating, g1f_spheres):
    world_c, _ = make_world(2, seed=4)
    world_g, _ = make_world(2, seed=4)
    world_g = World.make(2, spheres=(world_c.sphere_centers.numpy(), world_c.sphere_radii.numpy()),
                         boxes=(world_c.box_pos.numpy(), world_c.box_quat.numpy(), world_c.box_half.numpy()),
                         planes=World.floor(), device="cuda:0")
    world_c = World.make(2, spheres=(world_g.sphere_centers.numpy(), world_g.sphere_radii.numpy()),
                         boxes=(world_g.box_pos.numpy(), world_g.box_quat.numpy(), world_g.box_half.numpy()),
                         planes=World.floor(), device=CPU)
    q = random_qpos(g1_floating, 64, seed=12)
    env = np.arange(64) % 2
    import warp as wp

    a = SphereCollision(g1_floating, g1f_spheres, device=CPU, num_envs=2).query(q, world_c, env, grad=True)

    qg = wp.array(q.astype(np.float32), dtype=float, device="cuda:0")
    col_c = SphereCollision(g1_floating, g1f_spheres, device=CPU, num_envs=2)
    col_g = SphereCollision(g1_floating, g1f_spheres, device="cuda:0", num_envs=2)
    b = col_g.query(qg, world_g, env, grad=True)
    assert np.abs(a.min_distance - b.min_distance.numpy()).max() < 1e-5
    assert np.abs(a.cost - b.cost.numpy()).max() < 1e-4 * max(1.0, np.abs(a.cost).max())
    assert np.abs(a.grad - b.grad.numpy()).max() < 1e-3 * max(1.0, np.abs(a.grad).max())
    # Each kernel by name too (the default, "auto", is the dense one here: uncapped on a GPU).
    for kind in ("groups", "dense", "pairs"):
        c = SphereCollision(g1_floating, g1f_spheres, CollisionCfg(self_kernel=kind), device="cuda:0",
                            num_envs=2).query(qg, world_g, env, grad=True)
        assert np.abs(a.min_distance - c.min_distance.numpy()).max() < 1e-5, kind
        assert np.abs(a.grad - c.grad.numpy()).max() < 1e-3 * max(1.0, np.abs(a.grad).max()), kind
    # The planners' paths: the moving subset with a self cap, then a moving-only relaunch.
    la = g1_floating.group_qpos["left_arm"]
    q1 = np.tile(g1_floating.stand_qpos(), (64, 1))
    q1[:, la] = q[:, la]
    q2 = q1.copy()
    q2[:, la] = random_qpos(g1_floating, 64, seed=13)[:, la]
    out = []
    for col, world, dev in ((col_c, world_c, CPU), (col_g, world_g, "cuda:0")):
        sub = col.moving(la)
        rows = wp.array(env.astype(np.int32), dtype=int, device=dev)
        buf, fk = col.buffers(64, grad=False), col.kin.buffers(64)
        col.launch(wp.array(q1.astype(np.float32), dtype=float, device=dev), world, rows, buf, fk=fk, subset=sub,
                   self_cap_m=0.05)
        col.launch(wp.array(q2.astype(np.float32), dtype=float, device=dev), world, rows, buf, fk=fk, subset=sub,
                   self_cap_m=0.05, moving_only=True)
        out.append((buf.min_self.numpy(), buf.min_world.numpy(), buf.cost.numpy(), buf.sphere_min.numpy()))
    for x, y in zip(*out):
        live = np.abs(x) < 1e8  # untested spheres and rows keep the fill value on both
        assert np.array_equal(live, np.abs(y) < 1e8)
        assert np.abs(x[live] - y[live]).max() < 1e-5 * max(1.0, np.abs(x[live]).max())
