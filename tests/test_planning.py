"""Motion planning (CPU device, small K): arm motions, base paths, the path follower."""

from dataclasses import replace

import numpy as np
import pytest

from conftest import CPU, requires_cuda
from hmg_warp.collision import SphereCollision, World
from hmg_warp.planning import (BasePathFollower, BasePlanCfg, FollowerCfg, PlanCfg, clear_base_goal,
                               plan_base_path, plan_joint_motion)


@pytest.fixture(scope="module")
def col(g1_floating):
    from hmg_warp.spheres import robot_spheres

    return SphereCollision(g1_floating, robot_spheres(g1_floating, device=CPU), device=CPU)


def _boxes(pos, half):
    pos = np.asarray(pos, float)
    return World.make(1, boxes=(pos, np.tile([1.0, 0, 0, 0], (len(pos), 1)), np.asarray(half, float)), device=CPU)


def _base_configs(robot, poses):
    """Floating-G1 configurations of base poses (N, 4) [x, y, yaw, z] in the standing posture."""
    q = np.tile(robot.stand_qpos(), (len(poses), 1))
    m = robot.model
    for i, name in enumerate(("base_x", "base_y", "base_yaw", "base_z")):
        q[:, m.joint(name).qposadr[0]] = poses[:, i]
    return q


def _dense_base_clearance(col, robot, waypoints, world, n=400):
    """An independent check: the path resampled at n points (linear between waypoints)."""
    T = waypoints.shape[0]
    s = np.linspace(0, T - 1, n)
    i = np.minimum(s.astype(int), T - 2)
    f = (s - i)[:, None]
    poses = waypoints[i] * (1 - f) + waypoints[i + 1] * f
    q = _base_configs(robot, poses)
    res = col.query(q.astype(np.float32), world)
    return float(res.min_world.min())


@pytest.mark.parametrize("route", [False, True], ids=["sampled", "route"])
def test_base_path_goes_around_a_wall(g1_floating, col, route):
    """The straight line hits the wall; the sampler (around the straight line) and the route
    (the shortest way round the wall's footprint, alone: one candidate) both go round it."""
    wall = _boxes([[1.0, 0.0, 0.5]], [[0.1, 0.6, 0.5]])
    start = np.tile([0.0, 0.0, 0.0, 0.76], (2, 1))
    goal = np.tile([2.0, 0.0, 0.0, 0.76], (2, 1))
    straight = plan_base_path(start, goal, wall, BasePlanCfg(num_samples=1, refine_rounds=0, route=False),
                              collision=col, posture=g1_floating.stand_qpos())
    assert not straight.success.any() and (straight.reason == 3).all()
    cfg = (BasePlanCfg(num_samples=1, num_waypoints=32, refine_rounds=0) if route else
           BasePlanCfg(num_samples=64, num_waypoints=32, refine_rounds=2, route=False))
    res = plan_base_path(start, goal, wall, cfg, collision=col, posture=g1_floating.stand_qpos())
    assert res.success.all() and (res.reason == 0).all()
    for b in range(2):
        wpts = res.waypoints[b]
        np.testing.assert_allclose(wpts[0], start[b], atol=1e-5)
        np.testing.assert_allclose(wpts[-1], goal[b], atol=1e-5)
        assert np.abs(wpts[:, 1]).max() > 0.6  # it went around the wall's end
        assert _dense_base_clearance(col, g1_floating, wpts, wall) > 0.0
        # The candidates placed the posture's spheres rigidly (root FK only): the reported
        # clearance matches a full-FK query at the returned (checked) points.
        at_points = col.query(_base_configs(g1_floating, wpts).astype(np.float32), wall).min_world.min()
        assert res.min_distance[b] == pytest.approx(at_points, abs=1e-5)


def _ref_segment_rect_dist(a, b, c, yaw, h):
    """Distance from segment ab to a yaw-rotated rectangle: 0 if an end is inside or the segment
    crosses an edge, else the least of the segment-to-edge distances (numpy reference)."""
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    la, lb = R.T @ (a - c), R.T @ (b - c)
    corners = np.array([[-h[0], -h[1]], [h[0], -h[1]], [h[0], h[1]], [-h[0], h[1]]])

    def pt_seg(p, q0, q1):
        d = q1 - q0
        t = np.clip(np.dot(p - q0, d) / max(np.dot(d, d), 1e-12), 0, 1)
        return np.linalg.norm(p - (q0 + t * d))

    def cross(o, p, q):
        return (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])

    if any(np.all(np.abs(p) <= h) for p in (la, lb)):
        return 0.0
    best = np.inf
    for i in range(4):
        q0, q1 = corners[i], corners[(i + 1) % 4]
        if cross(la, lb, q0) * cross(la, lb, q1) < 0 and cross(q0, q1, la) * cross(q0, q1, lb) < 0:
            return 0.0
        best = min(best, pt_seg(la, q0, q1), pt_seg(lb, q0, q1), pt_seg(q0, la, lb), pt_seg(q1, la, lb))
    return best


def _ref_point_rect_dist(p, c, yaw, h):
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    q = np.abs(R.T @ (p - c)) - h
    out = np.linalg.norm(np.maximum(q, 0))
    return out if out > 0 else q.max()


def _ref_route(start, goal, centers, radii, rects, margin):
    """Numpy reference of kernels.planning.base_routes: rects (K, 7) [cx, cy, yaw, hx, hy, zlo, zhi];
    Dijkstra over the start, the goal and the corners of the rectangles grown by their reaches."""
    dz = goal[3] - start[3]
    reach = []
    for cx, cy, yaw, hx, hy, zlo, zhi in rects:
        live = (radii > 0) & (centers[:, 2] + radii + max(dz, 0) > zlo) & (centers[:, 2] - radii + min(dz, 0) < zhi)
        rr = (np.linalg.norm(centers[live, :2] - start[:2], axis=1) + radii[live]).max() if live.any() else 0.0
        reach.append(rr + margin if rr > 0 else 0.0)
    nodes, valid = [start[:2], goal[:2]], [True, True]
    for k, (cx, cy, yaw, hx, hy, _, _) in enumerate(rects):
        w = reach[k] + 1e-3
        R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        for i in range(4):
            sx, sy = 2 * (i % 2) - 1, 2 * (i // 2) - 1
            p = np.array([cx, cy]) + R @ [sx * (hx + w), sy * (hy + w)]
            nodes.append(p)
            valid.append(reach[k] > 0 and all(_ref_point_rect_dist(p, r[:2], r[2], r[3:5]) >= reach[j]
                                              for j, r in enumerate(rects) if j != k and reach[j] > 0))
    n = len(nodes)

    def edge_ok(i, j):
        for k, r in enumerate(rects):
            need = reach[k]
            for m in (i, j):
                if m <= 1:
                    need = min(need, _ref_point_rect_dist(nodes[m], r[:2], r[2], r[3:5]) - 1e-4)
            if need > 0 and _ref_segment_rect_dist(nodes[i], nodes[j], r[:2], r[2], r[3:5]) < need:
                return False
        return True

    dist, prev, done = np.full(n, np.inf), np.full(n, -1), np.zeros(n, bool)
    dist[0] = 0
    while True:
        open_ = np.where(~done & np.array(valid) & np.isfinite(dist))[0]
        if open_.size == 0:
            return None
        u = open_[np.argmin(dist[open_])]
        if u == 1:
            break
        done[u] = True
        for v in range(n):
            if valid[v] and not done[v] and dist[u] + np.linalg.norm(nodes[v] - nodes[u]) < dist[v] and edge_ok(u, v):
                dist[v], prev[v] = dist[u] + np.linalg.norm(nodes[v] - nodes[u]), u
    path, v = [], 1
    while v >= 0:
        path.append(nodes[v])
        v = prev[v]
    return np.array(path[::-1])


def _route_scene(device):
    """Boxes (one turned 30 degrees), an object sphere, a low box; six start/goal pairs, the
    last goal 35 cm in front of the wall (nearer than its reach). Returns the world, its
    footprints as [cx, cy, yaw, hx, hy, zlo, zhi] rows, start and goal (6, 4)."""
    yaws = np.array([0.0, np.pi / 6, 0.0, 0.0])
    pos = np.array([[1.0, 0.0, 0.5], [2.5, 1.0, 0.5], [1.8, -1.2, 0.5], [3.0, -0.3, 0.2]])
    half = np.array([[0.1, 0.6, 0.5], [0.4, 0.2, 0.5], [0.3, 0.3, 0.5], [0.3, 0.6, 0.2]])
    quat = np.c_[np.cos(yaws / 2), np.zeros((4, 2)), np.sin(yaws / 2)]
    sphere = (np.array([[0.4, 1.4, 0.9]]), np.array([0.15]))
    world = World.make(1, spheres=sphere, boxes=(pos, quat, half), device=device)
    rects = np.c_[pos[:, :2], yaws, half[:, :2], pos[:, 2] - half[:, 2], pos[:, 2] + half[:, 2]]
    rects = np.r_[rects, [[0.4, 1.4, 0.0, 0.15, 0.15, 0.75, 1.05]]]
    rng = np.random.default_rng(3)
    start = np.c_[rng.uniform(-0.5, 0.2, (6, 2)), rng.uniform(-np.pi, np.pi, 6), np.full(6, 0.76)]
    goal = np.c_[rng.uniform(3.0, 4.0, (6, 1)), rng.uniform(-1.5, 1.5, (6, 1)), rng.uniform(-np.pi, np.pi, 6),
                 np.full(6, 0.76)]
    goal[5] = [1.0 - 0.1 - 0.35, 0.0, 0.0, 0.76]
    start[0], goal[0] = [0.0, 0.0, 0.0, 0.76], [2.0, 0.0, 0.0, 0.76]
    return world, rects, start, goal


def _routes(robot, col, world, start, goal, retry_scales=()):
    import warp as wp

    from hmg_warp.planning import base_routes

    d = col.device
    q = wp.array(_base_configs(robot, start).astype(np.float32), dtype=float, device=d)
    out = base_routes(col, wp.array(start.astype(np.float32), dtype=float, device=d),
                      wp.array(goal.astype(np.float32), dtype=float, device=d), q, world,
                      np.zeros(len(start), np.int32), 0.1, retry_scales)
    return [a.numpy() for a in out]


def test_base_route_retry_squeezes_through_a_door(g1_floating, col):
    """A room with an 80 cm door: the robot's full reach (plus 10 cm) does not fit through it
    (no route: -1); the retry at 0.6 of the reach goes through the door, and the path along
    that route, the robot sideways to it (facing +y, its depth across the door), is certified
    sphere by sphere."""
    walls = _boxes([[-1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, -1.0, 0.5], [1.0, 0.75, 0.5], [1.0, -0.75, 0.5]],
                   [[0.05, 1.05, 0.5], [1.05, 0.05, 0.5], [1.05, 0.05, 0.5], [0.05, 0.35, 0.5], [0.05, 0.35, 0.5]])
    start, goal = np.array([[0.0, 0.3, np.pi / 2, 0.76]]), np.array([[2.5, -0.8, np.pi / 2, 0.76]])
    assert _routes(g1_floating, col, walls, start, goal)[2][0] == -1
    route, _, route_n = _routes(g1_floating, col, walls, start, goal, retry_scales=(0.6,))
    assert route_n[0] >= 3
    pts = route[0, :route_n[0]]
    # Every crossing of the wall line x = 1 lies in the door.
    for a, b in zip(pts[:-1], pts[1:]):
        if (a[0] - 1.0) * (b[0] - 1.0) < 0:
            assert abs(a[1] + (1.0 - a[0]) / (b[0] - a[0]) * (b[1] - a[1])) < 0.4
    res = plan_base_path(start, goal, walls, BasePlanCfg(num_samples=1, refine_rounds=0, max_step_m=0.03,
                                                         route_retry_scales=(0.6,)),
                         collision=col, posture=g1_floating.stand_qpos())
    assert res.success[0]
    assert _dense_base_clearance(col, g1_floating, res.waypoints[0], walls, n=2000) > 0.0


def test_obstacle_footprints_hold_every_corner():
    """A box in any orientation: its floor rectangle holds the projection of its 8 corners and
    its height range their heights, tightly for a box turned about z alone; an object sphere
    is its bounding square."""
    import warp as wp

    from hmg_warp.planning import _k

    rng = np.random.default_rng(5)
    q = rng.normal(size=(6, 4))
    q[0] = [np.cos(0.3), 0, 0, np.sin(0.3)]  # about z only
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pos, half = rng.uniform(-1, 1, (6, 3)), rng.uniform(0.05, 0.5, (6, 3))
    world = World.make(1, spheres=(np.array([[0.2, -0.3, 0.9]]), np.array([0.1])), boxes=(pos, q, half), device=CPU)
    fp = [wp.zeros((1, 7), dtype=wp.vec2, device=CPU) for _ in range(4)]
    wp.launch(_k.obstacle_footprints, dim=(1, 7), device=CPU,
              inputs=[world.box_pos, world.box_quat, world.box_half, world.sphere_centers, world.sphere_radii],
              outputs=fp)
    c, u, h, z = (a.numpy()[0] for a in fp)
    from scipy.spatial.transform import Rotation

    signs = np.array([[x, y, w] for x in (-1, 1) for y in (-1, 1) for w in (-1, 1)], float)
    for k in range(6):
        corners = pos[k] + Rotation.from_quat(q[k, [1, 2, 3, 0]]).apply(signs * half[k])
        d = corners[:, :2] - c[k]
        lu, lv = d @ u[k], d @ np.array([-u[k, 1], u[k, 0]])
        assert np.abs(lu).max() <= h[k, 0] + 1e-5 and np.abs(lv).max() <= h[k, 1] + 1e-5
        assert z[k, 0] <= corners[:, 2].min() + 1e-5 and z[k, 1] >= corners[:, 2].max() - 1e-5
        if k == 0:
            np.testing.assert_allclose([np.abs(lu).max(), np.abs(lv).max()], h[k], atol=1e-5)
            np.testing.assert_allclose(z[k], [corners[:, 2].min(), corners[:, 2].max()], atol=1e-5)
    np.testing.assert_allclose([c[6], h[6], z[6]], [[0.2, -0.3], [0.1, 0.1], [0.8, 1.0]], atol=1e-6)


def test_base_routes_match_a_numpy_visibility_graph(g1_floating, col):
    """Routes of the kernels against the numpy reference: boxes (one turned 30 degrees), an
    object sphere (its bounding square), a low box the floating G1 (no legs, spheres from 0.6 m)
    passes over; a goal in front of a wall nearer than its reach (may come no nearer)."""
    import warp as wp

    world, rects, start, goal = _route_scene(CPU)
    buf = col.buffers(6, grad=False)
    col.launch(wp.array(_base_configs(g1_floating, start).astype(np.float32), dtype=float, device=CPU), None,
               wp.zeros(6, dtype=int, device=CPU), buf, self_collision=False)
    centers, radii = buf.centers.numpy(), col.radii.numpy()[0]
    route, route_s, route_n = _routes(g1_floating, col, world, start, goal)
    turned = 0
    for b in range(6):
        ref = _ref_route(start[b], goal[b], centers[b], radii, rects, 0.1)
        assert ref is not None
        if len(ref) == 2:  # the straight line (route_n 0)
            assert route_n[b] == 0
            continue
        turned += 1
        assert route_n[b] == len(ref), b
        np.testing.assert_allclose(route[b, :route_n[b]], ref, atol=1e-4)
        seg = np.linalg.norm(np.diff(ref, axis=0), axis=1)
        np.testing.assert_allclose(route_s[b, :route_n[b]], np.r_[0, np.cumsum(seg)] / seg.sum(), atol=1e-5)
    assert turned >= 4 and route_n[0] > 2 and route_n[5] == 0


def test_straight_first_samples_only_where_the_line_collides(g1_floating, col):
    """Row 0 is clear (the straight line is taken as it is), row 1 is blocked by the wall (sampled);
    the same rows planned without straight_first agree on success."""
    wall = _boxes([[1.0, 0.0, 0.5]], [[0.1, 0.6, 0.5]])
    start = np.array([[0.0, 2.0, 0.0, 0.76], [0.0, 0.0, 0.0, 0.76]])
    goal = np.array([[2.0, 2.0, 0.0, 0.76], [2.0, 0.0, 0.0, 0.76]])
    post = g1_floating.stand_qpos()
    cfg = BasePlanCfg(num_samples=64, num_waypoints=32, refine_rounds=2, route=False)
    fast = plan_base_path(start, goal, wall, cfg, collision=col, posture=post)
    line = plan_base_path(start, goal, wall, replace(cfg, num_samples=1, refine_rounds=0), collision=col, posture=post)
    full = plan_base_path(start, goal, wall, replace(cfg, straight_first=False), collision=col, posture=post)
    assert fast.success.all() and full.success.all() and line.success.tolist() == [True, False]
    np.testing.assert_allclose(fast.waypoints[0], line.waypoints[0], atol=1e-6)
    np.testing.assert_allclose(fast.waypoints[0, :, 0], np.linspace(0, 2, 32), atol=1e-5)
    assert np.abs(fast.waypoints[1, :, 1]).max() > 0.6  # row 1 went around the wall
    assert _dense_base_clearance(col, g1_floating, fast.waypoints[1], wall) > 0.0
    assert fast.cost[0] == pytest.approx(line.cost[0])
    # Arm: the straight-first result of a blocked motion is a sampled, collision-free one whose
    # trajectory (padded to the batch's longest) ends at the goal.
    table, qs, qg = _arm_problem(g1_floating, col)
    res = plan_joint_motion(np.r_[qs, qs], np.r_[qg, qs], "left_arm", table, PlanCfg(num_samples=32, refine_rounds=1),
                            collision=col)
    assert res.success.all() and res.traj.shape[1] >= int(res.length.max())
    np.testing.assert_allclose(res.traj[0, -1], qg[0], atol=1e-4)
    np.testing.assert_allclose(res.traj[1], np.repeat(qs, res.traj.shape[1], 0), atol=1e-5)  # no motion: stays


def test_base_goal_inside_a_closed_box_fails(g1_floating, col):
    # Four walls around the goal: free inside, no way in.
    walls = _boxes([[3.0, 1.0, 0.5], [3.0, -1.0, 0.5], [2.0, 0.0, 0.5], [4.0, 0.0, 0.5]],
                   [[1.1, 0.1, 0.5], [1.1, 0.1, 0.5], [0.1, 1.1, 0.5], [0.1, 1.1, 0.5]])
    res = plan_base_path(np.array([[0.0, 0.0, 0.0, 0.76]]), np.array([[3.0, 0.0, 0.0, 0.76]]), walls,
                         BasePlanCfg(num_samples=64, num_waypoints=32, refine_rounds=1), collision=col,
                         posture=g1_floating.stand_qpos())
    assert not res.success[0] and res.reason[0] == 3
    # A goal inside an obstacle is reported as such.
    res = plan_base_path(np.array([[0.0, 0.0, 0.0, 0.76]]), np.array([[2.0, 0.0, 0.0, 0.76]]), walls,
                         BasePlanCfg(num_samples=4, refine_rounds=0), collision=col,
                         posture=g1_floating.stand_qpos())
    assert res.reason[0] == 2


def test_retry_samples_replan_only_the_rows_left_without_a_path(g1_floating, col):
    """Row 0 is clear (the straight line), rows 1-2 are blocked by a wall: 2 samples find no way
    round it; retry_samples = 64 samples those two rows again and goes round, row 0 unchanged."""
    wall = _boxes([[1.0, 0.0, 0.5]], [[0.1, 0.6, 0.5]])
    start = np.array([[0.0, 2.0, 0.0, 0.76], [0.0, 0.0, 0.0, 0.76], [0.0, 0.1, 0.0, 0.76]])
    goal = start + [2.0, 0.0, 0.0, 0.0]
    post = g1_floating.stand_qpos()
    cfg = BasePlanCfg(num_samples=2, refine_rounds=0, route=False)
    few = plan_base_path(start, goal, wall, cfg, collision=col, posture=post)
    assert few.reason.tolist() == [0, 3, 3]
    res = plan_base_path(start, goal, wall, replace(cfg, retry_samples=64), collision=col, posture=post)
    assert res.success.all()
    np.testing.assert_allclose(res.waypoints[0], few.waypoints[0], atol=1e-6)
    for b in (1, 2):
        assert _dense_base_clearance(col, g1_floating, res.waypoints[b], wall) > 0.0


def test_arm_retry_samples_replan_only_the_rows_left_without_a_path(g1_floating, col):
    """Three copies of the hard table problem: 16 samples leave some without a path; retry
    samples those rows again (other draws), the solved rows stay as they were."""
    table, qs, qg = _arm_problem(g1_floating, col)
    qs, qg = np.repeat(qs, 3, 0), np.repeat(qg, 3, 0)
    cfg = PlanCfg(num_samples=16, refine_rounds=1)
    few = plan_joint_motion(qs, qg, "left_arm", table, cfg, collision=col)
    res = plan_joint_motion(qs, qg, "left_arm", table, replace(cfg, retry_samples=128), collision=col)
    assert (few.reason == 3).any() and res.success.sum() > few.success.sum()
    np.testing.assert_array_equal(res.waypoints[few.success], few.waypoints[few.success])
    for b in np.nonzero(res.success)[0]:
        dense = col.query_trajectory(res.traj[b:b + 1, :int(res.length[b])].astype(np.float32), table, substeps=4)
        assert float(dense.traj_min_distance[0]) >= 0.0


def test_max_step_m_certifies_a_long_walk_along_a_wall(g1_floating, col):
    """A 4 m straight walk 5 cm from a wall, 8 waypoints: checked every 57 cm, the chord bound
    between checked points cannot certify it (reason 3); with max_step_m = 2 cm the planner
    checks every 2 cm (29 substeps), certifies it, and returns every checked point."""
    post = g1_floating.stand_qpos()

    def wall_at(y):
        return _boxes([[2.0, y, 0.5]], [[3.0, 0.05, 0.5]])

    start = np.array([[0.0, 0.0, 0.0, 0.76], [0.0, 0.0, 0.0, 0.76]])
    goal = np.array([[4.0, 0.0, 0.0, 0.76], [0.1, 0.0, 0.0, 0.76]])
    extent = 1.0 - 0.05 - col.query(_base_configs(g1_floating, start[:1]).astype(np.float32), wall_at(1.0)).min_world[0]
    wall = wall_at(extent + 0.05 + 0.05)  # 5 cm clear all along
    line = BasePlanCfg(num_samples=1, num_waypoints=8, refine_rounds=0)
    coarse = plan_base_path(start, goal, wall, line, collision=col, posture=post)
    assert coarse.reason.tolist() == [3, 0] and coarse.waypoints.shape == (2, 8, 4)
    assert coarse.min_distance[0] == pytest.approx(0.05, abs=0.01)
    fine = plan_base_path(start, goal, wall, BasePlanCfg(num_samples=1, num_waypoints=8, refine_rounds=0,
                                                         max_step_m=0.02), collision=col, posture=post)
    assert fine.success.all() and fine.waypoints.shape == (2, 7 * 29 + 1, 4)
    np.testing.assert_allclose(fine.waypoints[0, :, 0], np.linspace(0.0, 4.0, 7 * 29 + 1), atol=1e-4)
    assert _dense_base_clearance(col, g1_floating, fine.waypoints[0], wall) > 0.03
    with pytest.raises(ValueError, match="max_step_m"):
        plan_base_path(start, goal, wall, BasePlanCfg(max_step_m=0.0), collision=col, posture=post)


def test_segment_test_uses_both_ends_clearance(g1_floating, col):
    """One checked segment, 1 m straight away from a wall the start stands 4 cm from: the
    clearances add up (4 cm + the far end's ~1 m - the 1 m chord >= 2 x margin), so it is
    certified without substeps; the same segment along the wall at 4 cm all the way is not, and
    a thin wall in the middle of a 2 m segment whose ends are 1 m clear is not either."""
    post = g1_floating.stand_qpos()
    start = np.array([[0.0, 0.0, 0.0, 0.76]])
    reach = 1.0 - col.query(_base_configs(g1_floating, start).astype(np.float32),
                            _boxes([[-1.0, 0.0, 0.5]], [[0.05, 2.0, 0.5]])).min_world[0] - 0.05
    behind = _boxes([[-(reach + 0.04 + 0.05), 0.0, 0.5]], [[0.05, 2.0, 0.5]])  # 4 cm behind the robot
    one = BasePlanCfg(num_samples=1, num_waypoints=2, refine_rounds=0)
    away = plan_base_path(start, np.array([[1.0, 0.0, 0.0, 0.76]]), behind, one, collision=col, posture=post)
    assert away.success.all() and away.min_distance[0] == pytest.approx(0.04, abs=0.005)
    assert _dense_base_clearance(col, g1_floating, away.waypoints[0], behind) > 0.03
    along = plan_base_path(start, np.array([[0.0, 1.0, 0.0, 0.76]]), behind, one, collision=col, posture=post)
    assert along.reason.tolist() == [3]
    thin = _boxes([[1.0, 0.0, 0.5]], [[0.01, 1.0, 0.5]])
    through = plan_base_path(np.array([[0.0, 0.0, 0.0, 0.76]]), np.array([[2.0, 0.0, 0.0, 0.76]]), thin, one,
                             collision=col, posture=post)
    assert through.reason.tolist() == [3]


def test_rigid_sweep_equals_the_stored_centres(g1_floating, col):
    """launch(rigid=): a fixed posture moved with the root, centres placed where needed, gives
    the world distances, per-sphere minima and segment decisions of the stored-centre launch
    (full FK of every row), with held-object slots and with a mesh."""
    import warp as wp

    from hmg_warp.planning import _k

    import trimesh

    boxes = (np.array([[0.8, 0.0, 0.5], [0.0, 0.9, 0.5], [-0.6, -0.5, 0.3]]), np.tile([1.0, 0, 0, 0], (3, 1)),
             np.array([[0.1, 0.6, 0.5], [0.5, 0.1, 0.5], [0.2, 0.2, 0.3]]))
    shelf = [(trimesh.creation.box((0.3, 0.3, 1.0)), np.array([-0.7, 0.6, 0.5]), np.array([1.0, 0, 0, 0]))]
    P, T = 3, 12
    rng = np.random.default_rng(4)
    ends = np.c_[rng.uniform(-0.5, 0.5, (P, 2, 2)), rng.uniform(-np.pi, np.pi, (P, 2, 1)), np.full((P, 2, 1), 0.76)]
    s = np.linspace(0, 1, T)[None, :, None]
    poses = (ends[:, :1] * (1 - s) + ends[:, 1:] * s).reshape(P * T, 4)
    q = _base_configs(g1_floating, poses).astype(np.float32)
    qw = wp.array(q, dtype=float, device=CPU)
    env = wp.zeros(P * T, dtype=int, device=CPU)
    caps = wp.array(rng.uniform(0.05, 0.4, P * T).astype(np.float32), dtype=float, device=CPU)
    m = g1_floating.model
    qadr = wp.array(np.array([m.joint(n).qposadr[0] for n in ("base_x", "base_y", "base_yaw")], np.int32),
                    dtype=int, device=CPU)
    lever = wp.array(np.array([0.0, 0.0, 1.0], np.float32), dtype=float, device=CPU)
    lo = col.held_range["left"][0]
    # Nothing held, no mesh: sphere minima written lazily; held slots or a mesh: filled.
    for held, meshes in ((False, []), (True, []), (False, shelf)):
        room = World.make(1, boxes=boxes, planes=World.floor(), meshes=meshes, device=CPU)
        if held:
            col.attach("left", [0], np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.1]]), np.array([0.05, 0.04]), np.eye(4))
        try:
            sweep = col.rigid_sweep(wp.array(q[::T].copy(), dtype=float, device=CPU), wp.zeros(P, dtype=int, device=CPU))
            out = []
            for rigid in (None, replace(sweep, rows_per_problem=T)):
                buf, fk = col.buffers(P * T, grad=False), col.kin.buffers(P * T)
                buf.sphere_min.fill_(-7.0)  # stale values a lazy launch must not read
                if rigid is not None:
                    buf.centers.zero_()
                    root = wp.array(np.array([rigid.root], np.int32), dtype=int, device=CPU)
                    col.kin.launch_fk(qw, fk, bodies=root, start=wp.zeros(1, dtype=int, device=CPU), sites=False)
                col.launch(qw, room, env, buf, fk=fk, self_collision=False, rigid=rigid, world_cap_rows=caps)
                ok = wp.zeros(P * T, dtype=int, device=CPU)
                sweep_in = col.sweep_inputs(rigid, fk)
                wp.launch(_k.segment_clear, dim=P * T, device=CPU,
                          inputs=[buf.centers, col.radii, buf.sphere_min, env, qw, qadr, lever, T, 0.02, 0.03, caps,
                                  buf.group_min, col.group_start, *sweep_in, wp.empty(0, dtype=int, device=CPU)],
                          outputs=[ok])
                out.append((buf.min_world.numpy().copy(), col.sphere_world_minima(buf, caps), ok.numpy()))
        finally:
            if held:
                col.detach("left", [0])
        if held:  # the held slots took part
            assert (np.abs(out[0][1][:, lo:lo + 2]) < 5.0).all()
        np.testing.assert_allclose(out[1][0], out[0][0], atol=1e-5)
        np.testing.assert_allclose(out[1][1], out[0][1], atol=1e-5)
        np.testing.assert_array_equal(out[1][2], out[0][2])
        S0 = col.num_robot
        assert (out[1][1][:, :S0] > -5.0).all() and (out[0][1][:, :S0] > -5.0).all()  # no stale value read
    assert (out[0][0] < caps.numpy()).mean() > 0.2 and 0 < out[0][2].sum() < P * T


def test_world_caps_leave_every_segment_decision_as_exact_clearances_do(g1_floating, col):
    """segment_caps: with each checked point's world clearances capped where its two segments
    stop needing them, segment_clear decides every segment whose ends clear the margin as it
    does with exact clearances, also when it skips the groups at their caps (random arm paths
    by a table with boxes: some segments pass, some not, and the caps cut most per-sphere
    distances)."""
    import warp as wp

    from hmg_warp import planning as pl
    from hmg_warp.planning import _k

    table = _boxes([[0.6, 0.1, 0.35], [0.4, 0.3, 0.9], [0.3, 0.45, 1.1]],
                   [[0.3, 0.5, 0.35], [0.05, 0.05, 0.05], [0.04, 0.06, 0.05]])
    la = g1_floating.group_qpos["left_arm"]
    lo, hi = g1_floating.joint_limits()
    rng = np.random.default_rng(3)
    P, T, margin, eta = 8, 33, 0.0, col.cfg.activation_m
    ends = rng.uniform(lo[la], hi[la], (P, 2, la.size))
    q = np.tile(g1_floating.stand_qpos(), (P * T, 1))
    s = np.tile(np.linspace(0, 1, T), P)[:, None]
    q[:, la] = np.repeat(ends[:, 0], T, 0) * (1 - s) + np.repeat(ends[:, 1], T, 0) * s
    qw = wp.array(q.astype(np.float32), dtype=float, device=CPU)
    qadr = wp.array(la.astype(np.int32), dtype=int, device=CPU)
    lever = wp.array(pl._levers(col, la).astype(np.float32), dtype=float, device=CPU)
    env = wp.zeros(P * T, dtype=int, device=CPU)
    caps = wp.zeros(P * T, dtype=float, device=CPU)
    wp.launch(_k.segment_caps, dim=P * T, device=CPU, inputs=[qw, qadr, lever, T, margin, eta], outputs=[caps])
    out = {}
    exact = wp.full(P * T, 1.0e9, dtype=float, device=CPU)
    for name, row_caps, seg_caps in (("exact", exact, wp.empty(0, dtype=float, device=CPU)), ("capped", caps, caps)):
        buf = col.buffers(P * T, grad=False)
        col.launch(qw, table, env, buf, world_cap_rows=row_caps)
        ok = wp.zeros(P * T, dtype=int, device=CPU)
        wp.launch(_k.segment_clear, dim=P * T, device=CPU,
                  inputs=[buf.centers, col.radii, buf.sphere_min, env, qw, qadr, lever, T, margin, 0.01, seg_caps,
                          buf.group_min, col.group_start,
                          *col.sweep_inputs(None), wp.empty(0, dtype=int, device=CPU)], outputs=[ok])
        out[name] = (ok.numpy(), buf.min_all.numpy().copy(), col.sphere_world_minima(buf, row_caps)[:, :col.num_robot])
    ok_e, min_e, sph_e = out["exact"]
    ok_c, _, sph_c = out["capped"]
    clear = min_e >= margin
    seg = (np.arange(P * T) % T > 0) & clear & np.roll(clear, 1)
    assert seg.sum() > 50 and 0 < ok_e[seg].sum() < seg.sum()
    np.testing.assert_array_equal(ok_c[seg], ok_e[seg])
    assert (sph_c < sph_e - 1e-3).mean() > 0.5


def test_clear_base_goal_steps_back_the_least_that_clears(g1_floating, col):
    """Row 0 faces a table whose edge its goal overlaps (heading 0.5 rad), row 1 is clear, row 2
    is inside a box deeper than the search: each against the clearance of every backed-off pose
    (configurations built independently of the kernel)."""
    world = _boxes([[1.0, 0.0, 0.35], [6.0, 0.0, 0.5]], [[0.3, 0.5, 0.35], [1.0, 1.0, 0.5]])
    goal = np.array([[0.6, 0.0, 0.5, 0.76], [-1.0, 0.0, 0.0, 0.76], [6.0, 0.0, 0.0, 0.76]])
    post = g1_floating.stand_qpos()
    g, back, ok = clear_base_goal(goal, world, collision=col, posture=post, max_back_m=0.3, step_m=0.05)
    assert ok.tolist() == [True, True, False]
    steps = np.arange(7) * 0.05
    for b in range(2):
        poses = np.repeat(goal[b:b + 1], 7, 0)
        poses[:, 0] -= steps * np.cos(goal[b, 2])
        poses[:, 1] -= steps * np.sin(goal[b, 2])
        d = col.query(_base_configs(g1_floating, poses).astype(np.float32), world).min_world
        k = int(np.argmax(d >= BasePlanCfg.margin_m))
        assert back[b] == pytest.approx(steps[k]) and d[k] >= BasePlanCfg.margin_m
        np.testing.assert_allclose(g[b], poses[k], atol=1e-5)
    assert back[0] > 0 and back[1] == 0.0


def _arm_problem(robot, col):
    """Left hand from above a table to below the height of its front edge (configurations by IK)."""
    from hmg_warp.ik import IKCfg, WholeBodyIK

    table = _boxes([[0.6, 0.1, 0.35]], [[0.3, 0.5, 0.35]])  # top at 0.70 m, front edge at x = 0.30 m
    ik = WholeBodyIK(robot, IKCfg(), device=CPU, collision=col)
    poses = np.array([[0.42, 0.22, 0.85, 1, 0, 0, 0], [0.27, 0.3, 0.6, 1, 0, 0, 0]])
    sol = ik.solve(np.tile(robot.stand_qpos(), (2, 1)), {"left_hand": {"pose": poses, "rot_weight": 0.0}},
                   free=("arms",), world=table)
    assert sol.pos_err.max() < 0.03
    la = robot.group_qpos["left_arm"]
    qs, qg = np.tile(robot.stand_qpos(), (1, 1)), np.tile(robot.stand_qpos(), (1, 1))
    qs[:, la], qg[:, la] = sol.q[0, la], sol.q[1, la]
    return table, qs, qg


def test_arm_motion_avoids_the_table_and_respects_limits(g1_floating, col):
    table, qs, qg = _arm_problem(g1_floating, col)
    straight = plan_joint_motion(qs, qg, "left_arm", table, PlanCfg(num_samples=1, refine_rounds=0), collision=col)
    assert not straight.success[0] and straight.min_distance[0] < 0  # the straight line cuts the table
    cfg = PlanCfg(num_samples=64, refine_rounds=2, vel_limit=1.0, acc_limit=4.0)
    res = plan_joint_motion(qs, qg, "left_arm", table, cfg, collision=col)
    assert res.success[0] and res.reason[0] == 0
    n = int(res.length[0])
    traj = res.traj[0, :n]
    np.testing.assert_allclose(traj[0], qs[0], atol=1e-5)
    np.testing.assert_allclose(traj[-1], qg[0], atol=1e-4)
    # Independent dense check of the executed trajectory (every control tick, 4 substeps).
    dense = col.query_trajectory(traj[None].astype(np.float32), table, substeps=4)
    assert float(dense.traj_min_distance[0]) >= 0.0
    # Candidates see self clearances capped (far groups skipped): the same choice as exact
    # clearances, and min_distance re-measured exactly on the chosen path.
    exact = plan_joint_motion(qs, qg, "left_arm", table, replace(cfg, self_cap_m=None), collision=col)
    np.testing.assert_allclose(res.waypoints, exact.waypoints, atol=1e-6)
    assert res.min_distance[0] == pytest.approx(exact.min_distance[0], abs=1e-6)
    assert res.min_distance[0] <= col.query(res.waypoints[0].astype(np.float32), table).min_distance.min() + 1e-6
    # Only the left arm moves; limits on velocity and acceleration hold at the controller rate.
    other = np.setdiff1d(np.arange(g1_floating.nq), g1_floating.group_qpos["left_arm"])
    assert np.abs(traj[:, other] - qs[0, other]).max() < 1e-6
    vel = np.diff(traj, axis=0) / cfg.dt_s
    acc = np.diff(vel, axis=0) / cfg.dt_s
    assert np.abs(vel).max() <= cfg.vel_limit * 1.02
    assert np.abs(acc).max() <= cfg.acc_limit * 1.05
    lo, hi = g1_floating.joint_limits()
    la = g1_floating.group_qpos["left_arm"]
    assert (traj[:, la] >= lo[la] - 1e-6).all() and (traj[:, la] <= hi[la] + 1e-6).all()


def _time_scaling_reference(a, g, coeffs, cfg, num_s=513):
    """numpy: s at every control tick of the trapezoidal profile under cfg's limits, from the
    path's largest slopes over num_s points; (s (B, L), ticks, duration)."""
    s = np.linspace(0.0, 1.0, num_s)
    w = np.arange(1, coeffs.shape[1] + 1) * np.pi
    dq = (g - a)[:, None, :] + np.matmul(w * np.cos(np.outer(s, w)), coeffs)
    ddq = -np.matmul(w * w * np.sin(np.outer(s, w)), coeffs)
    d1, d2 = np.abs(dq).max(axis=(1, 2)), np.abs(ddq).max(axis=(1, 2))
    vs = np.minimum(cfg.vel_limit / d1, np.sqrt(cfg.acc_limit / (2 * np.maximum(d2, 1e-9))))
    acc = cfg.acc_limit / (2 * d1)
    tri = vs * vs / acc >= 1.0
    ta = np.where(tri, np.sqrt(1.0 / acc), vs / acc)
    vp = np.where(tri, np.sqrt(acc), vs)
    T = np.where(tri, 2 * ta, 1.0 / vs + vs / acc)
    ticks = np.ceil(T / cfg.dt_s).astype(int) + 1
    t = np.arange(ticks.max())[None] * cfg.dt_s
    ta, vp, acc, T = ta[:, None], vp[:, None], acc[:, None], T[:, None]
    st = np.where(t < ta, 0.5 * acc * t * t,
                  np.where(t <= T - ta, 0.5 * acc * ta * ta + vp * (t - ta), 1.0 - 0.5 * acc * np.maximum(T - t, 0) ** 2))
    return np.where(t >= T, 1.0, np.clip(st, 0.0, 1.0)), ticks, T[:, 0]


def test_time_scaling_matches_numpy(g1_floating):
    """The arm trajectory's time scaling on the device (slope bounds, trapezoid) against numpy."""
    import warp as wp

    from hmg_warp.planning import _s_grid, _time_profile

    rng = np.random.default_rng(3)
    B, M, nq = 6, 4, g1_floating.nq
    qadr = g1_floating.group_qpos["left_arm"]
    qs, qg = rng.uniform(-0.5, 0.5, (B, nq)), rng.uniform(-0.5, 0.5, (B, nq))
    coeffs = rng.normal(0.0, 0.2, (B, M, qadr.size))
    coeffs[0] *= 4.0  # a curly path: the acceleration bound decides
    qg[1, qadr] = qs[1, qadr] + 0.05  # short and straight: a triangular profile
    coeffs[1] = 0.0
    cfg = PlanCfg(vel_limit=1.0, acc_limit=4.0)
    f32 = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device=CPU)  # noqa: E731
    prof = _time_profile(f32(qs), f32(qg), f32(coeffs[:, None]), wp.array(qadr, dtype=int, device=CPU), cfg)
    ticks, dur = prof["ticks"], prof["duration"]
    s_w = _s_grid(prof["t_acc"], prof["v_peak"], prof["acc"], dur, ticks, cfg.dt_s, CPU)
    ref_s, ref_ticks, ref_dur = _time_scaling_reference(qs[:, qadr].astype(np.float32).astype(np.float64),
                                                        qg[:, qadr].astype(np.float32).astype(np.float64),
                                                        coeffs.astype(np.float32).astype(np.float64), cfg)
    np.testing.assert_allclose(dur, ref_dur, rtol=1e-5)
    np.testing.assert_array_equal(ticks, ref_ticks)
    assert ticks[1] == ticks.min() and len(set(ticks)) > 2  # the rows differ
    np.testing.assert_allclose(s_w.numpy(), ref_s, atol=2e-5)


def test_merge_writes_the_redo_rows_and_their_paths():
    """straight_first's write-back: the redo rows take the later result (values and paths), the
    other rows are untouched; the trajectory's time axis is the longest row's, each row held at
    its goal after its own length; a shorter waypoint axis is padded with its last row."""
    from hmg_warp.planning import JointPath, PlanResult, _merge

    def result(n, ticks, v, T=4):
        dur = (ticks - 1) * 0.02
        ta = dur / 2  # a triangular profile: s = 0.5 at half time
        acc = 1.0 / np.maximum(ta, 1e-6) ** 2
        path = JointPath(qs=np.zeros((n, 2), np.float32), qg=np.full((n, 2), v, np.float32),
                         coeffs=np.zeros((n, 2, 2), np.float32), t_acc=ta.astype(np.float32),
                         v_peak=(acc * ta).astype(np.float32), acc=acc.astype(np.float32),
                         duration=dur.astype(np.float32), ticks=ticks.astype(np.int32), qadr=np.arange(2),
                         lo=np.full(2, -10, np.float32), hi=np.full(2, 10, np.float32), dt_s=0.02, device=CPU)
        wpts = np.full((n, T, 2), v, np.float32)
        wpts[:, -1] = v + 0.5
        return PlanResult(path=path, success=np.zeros(n, bool), min_distance=np.zeros(n), cost=np.zeros(n),
                          reason=np.full(n, 3, np.int32), waypoints=wpts)

    first, redo = result(5, np.full(5, 3), 1.0), np.array([1, 3])
    assert first.traj.shape == (5, 3, 2)
    _merge(first, result(2, np.array([6, 5]), 2.0, T=6), redo)
    traj = first.traj
    assert traj.shape == (5, 6, 2)  # the longest row's ticks
    np.testing.assert_array_equal(first.length, [3, 6, 3, 5, 3])
    for r, (n, goal) in enumerate(zip([3, 6, 3, 5, 3], [1, 2, 1, 2, 1])):
        np.testing.assert_array_equal(traj[r, 0], [0, 0])
        np.testing.assert_allclose(traj[r, n - 1:], goal, atol=1e-6)  # the goal from its last tick on
        assert 0 < traj[r, 1, 0] < goal
    np.testing.assert_array_equal(first.waypoints[:, :, 0], [[1, 1, 1, 1.5, 1.5, 1.5], [2, 2, 2, 2, 2, 2.5],
                                                             [1, 1, 1, 1.5, 1.5, 1.5], [2, 2, 2, 2, 2, 2.5],
                                                             [1, 1, 1, 1.5, 1.5, 1.5]])
    np.testing.assert_allclose(first.traj_torch(np.array([3]), cols=[1]).cpu().numpy()[0, :, 0], traj[3, :5, 1],
                               atol=1e-7)


def test_every_chunk_after_the_first_recomputes_only_what_moves(g1_floating, col, monkeypatch):
    """Round 0 (48 samples) in three chunks of the refinement rounds' width 20, each refinement
    round in one: one row layout, and every launch after the first (each later chunk's coarse
    and fine pass) recomputes only the moving part and equals a fresh one in the rows it
    computes."""
    from hmg_warp.collision import _Buffers
    from hmg_warp.planning import _chunks

    assert _chunks(256, 79) == (4, 64) and _chunks(48, 24) == (2, 24) and _chunks(20, 24) == (1, 20)
    table, qs, qg = _arm_problem(g1_floating, col)
    ra = g1_floating.group_qpos["right_arm"]
    qs, qg = np.r_[qs, qs], np.r_[qg, qg]
    qs[1, ra[0]] = qg[1, ra[0]] = qs[0, ra[0]] + 0.3  # the problems differ in a fixed joint
    orig, checked, widths = col.launch, [], []

    def launch(qpos, world, row_env, buf, fk=None, moving_only=False, **kw):
        out = orig(qpos, world, row_env, buf, fk=fk, moving_only=moving_only, **kw)
        widths.append(qpos.shape[0])
        if moving_only:
            ref = _Buffers(qpos.shape[0], col.S, col.num_groups, col.model.nv, CPU, False)
            orig(qpos, world, row_env, ref, **{k: v for k, v in kw.items() if k != "row_on"})
            on = np.ones(qpos.shape[0], bool) if kw.get("row_on") is None else kw["row_on"].numpy() != 0
            assert on.any()
            for name in ("min_all", "centers"):
                np.testing.assert_allclose(getattr(buf, name).numpy()[on], getattr(ref, name).numpy()[on], atol=1e-6)
            caps = kw.get("world_cap_rows")
            np.testing.assert_allclose(col.sphere_world_minima(buf, caps)[on], col.sphere_world_minima(ref, caps)[on],
                                       atol=1e-6)
            checked.append(qpos.shape[0])
        return out

    monkeypatch.setattr(col, "launch", launch)
    cfg = PlanCfg(num_samples=48, refine_fraction=20 / 48, refine_rounds=2, straight_first=False)
    T = (cfg.num_waypoints - 1) * cfg.substeps + 1
    res = plan_joint_motion(qs, qg, "left_arm", table, replace(cfg, max_rows=2 * 24 * T), collision=col)
    sampled = [w for w in widths if w > 2 * T]  # the exact clearance checks launch 2 or 2 T rows
    assert sampled == [2 * 20 * T] * 9 and checked == sampled[1:]  # 3 chunks + 2 rounds, later ones in 2 passes
    assert res.success[0] and res.min_distance[0] >= 0.0  # a hard problem: few candidates clear it


def test_coarse_pass_and_dead_candidates_match_numpy():
    """coarse_survivors: a candidate lives where its coarse points clear the margin and no point
    leaves the limits, and the fine pass marks the other points of the living; score_paths
    makes a dead candidate infeasible with its minimum over the coarse points, and scores a
    living one as without the two passes."""
    import warp as wp

    from hmg_warp.planning import _k

    rng = np.random.default_rng(5)
    B, K, T, nq, margin = 3, 5, 9, 4, 0.01
    n = B * K * T
    dist = rng.uniform(-0.05, 0.4, n).astype(np.float32)
    dist[rng.random(n) < 0.5] = 0.3  # about half the candidates clear
    viol = np.where(rng.random(n) < 0.02, 0.1, 0.0).astype(np.float32)
    t = np.tile(np.arange(T), B * K)
    coarse = ((t % 3 == 0) | (t == T - 1)).astype(np.int32)
    w = lambda a, dt=float: wp.array(a, dtype=dt, device=CPU)  # noqa: E731
    alive, fine_on = wp.zeros(B * K, dtype=int, device=CPU), wp.zeros(n, dtype=int, device=CPU)
    wp.launch(_k.coarse_survivors, dim=B * K, device=CPU, inputs=[w(dist), w(viol), w(coarse, int), T, margin],
              outputs=[alive, fine_on])
    d, v, c = dist.reshape(-1, T), viol.reshape(-1, T), coarse.reshape(-1, T).astype(bool)
    ref = ~((v > 0) | (c & (d < margin))).any(axis=1)
    assert 0 < ref.sum() < B * K
    np.testing.assert_array_equal(alive.numpy(), ref.astype(np.int32))
    np.testing.assert_array_equal(fine_on.numpy(), (ref[:, None] & ~c).reshape(-1).astype(np.int32))

    cost = rng.uniform(0, 1, n).astype(np.float32)
    qpos = rng.normal(size=(n, nq)).astype(np.float32)
    seg = (rng.random(n) < 0.9).astype(np.int32)
    coeffs = rng.normal(size=(B, K, 2, 2)).astype(np.float32)
    common = [w(dist), w(cost), w(viol), wp.array(qpos, dtype=float, device=CPU), w(np.array([0, 2]), int),
              w(np.array([1.0, 0.5])), w(seg, int), wp.array(coeffs, dtype=float, device=CPU), T, margin, 0.05, 10.0]
    out = []
    for extra in ([wp.empty(0, dtype=int, device=CPU)] * 2, [alive, w(coarse, int)]):
        o = [wp.zeros((B, K), dtype=float, device=CPU), wp.zeros((B, K), dtype=float, device=CPU),
             wp.zeros((B, K), dtype=int, device=CPU)]
        wp.launch(_k.score_paths, dim=(B, K), device=CPU, inputs=common + extra, outputs=o)
        out.append([a.numpy().reshape(-1) for a in o])
    (m1, s1, ok1), (m2, s2, ok2) = out
    np.testing.assert_array_equal(ok2, np.where(ref, ok1, 0))
    np.testing.assert_array_equal(m2[ref], m1[ref])
    np.testing.assert_array_equal(s2[ref], s1[ref])
    np.testing.assert_allclose(m2[~ref], np.where(c, d, np.inf).min(axis=1)[~ref])
    assert (ok1[~ref] == 0).all()  # the one pass rejects them too


def test_two_pass_checks_choose_as_one_pass_does(g1_floating, col, monkeypatch):
    """Where the straight line is clear (candidate 0 feasible from the first chunk on), the
    two-pass planner makes the same choice as one pass over every point, though its fine pass
    skipped the candidates hit at a coarse point."""
    table, _, _ = _arm_problem(g1_floating, col)
    rng = np.random.default_rng(2)
    la = g1_floating.group_qpos["left_arm"]
    lo, hi = g1_floating.joint_limits()
    cand = np.tile(g1_floating.stand_qpos(), (256, 1))
    cand[:, la] = rng.uniform(lo[la], hi[la], (256, la.size))
    pool = cand[col.query(cand.astype(np.float32), table).min_distance >= 0.0]
    qs, qg = pool[:24], pool[24:48]
    line = plan_joint_motion(qs, qg, "left_arm", table, PlanCfg(num_samples=1, refine_rounds=0), collision=col)
    keep = np.nonzero(line.success)[0][:6]
    assert keep.size >= 3
    qs, qg = qs[keep], qg[keep]
    cfg = PlanCfg(num_samples=32, refine_fraction=0.5, refine_rounds=2, substeps=1, straight_first=False,
                  max_rows=keep.size * 16 * 32)
    orig, fine = col.launch, []

    def launch(*a, row_on=None, **kw):
        if row_on is not None:
            fine.append(int(row_on.numpy().sum()))
        return orig(*a, row_on=row_on, **kw)

    monkeypatch.setattr(col, "launch", launch)
    two = plan_joint_motion(qs, qg, "left_arm", table, cfg, collision=col)
    one = plan_joint_motion(qs, qg, "left_arm", table, replace(cfg, coarse_stride=0), collision=col)
    assert len(fine) == 2 * 3  # chunks 2 of round 0, the two rounds: coarse and fine pass each
    coarse_rows = keep.size * 16 * 9  # points 0, 4, .., 28 and 31
    assert fine[0::2] == [coarse_rows] * 3
    assert 0 < min(fine[1::2]) < keep.size * 16 * 32 - coarse_rows  # some died at a coarse point, some went on
    assert two.success.all()
    for name in ("waypoints", "cost", "min_distance", "traj"):
        np.testing.assert_array_equal(getattr(two, name), getattr(one, name))


def test_arm_start_in_collision_fails_with_that_reason(g1_floating, col):
    table, qs, qg = _arm_problem(g1_floating, col)
    inside = _boxes([[0.42, 0.22, 0.85]], [[0.05, 0.05, 0.05]])  # around the start hand
    res = plan_joint_motion(qs, qg, "left_arm", inside, PlanCfg(num_samples=4, refine_rounds=0), collision=col)
    assert res.reason[0] == 1 and not res.success[0]
    # A collision of a part that the motion does not move is none of its doing: the right hand
    # inside a box while the left arm plans (a legged G1's legs mid-step, 4 mm into each other,
    # failed every arm plan with "start in collision").
    from hmg_warp.kinematics import fk_sites

    right = fk_sites(g1_floating, qs, device=CPU)[0][0, g1_floating.site_id("right_hand")]
    both = _boxes([[0.6, 0.1, 0.35], right], [[0.3, 0.5, 0.35], [0.05, 0.05, 0.05]])
    assert col.query(qs, both).min_world[0] < 0
    res = plan_joint_motion(qs, qg, "left_arm", both, PlanCfg(num_samples=64, refine_rounds=2), collision=col)
    assert res.reason[0] == 0 and res.success[0]
    with pytest.raises(ValueError, match="outside free_joints"):
        q = qg.copy()
        q[0, g1_floating.group_qpos["right_arm"][0]] += 0.3
        plan_joint_motion(qs, q, "left_arm", table, collision=col)
    with pytest.raises(ValueError, match="unknown groups"):
        plan_joint_motion(qs, qg, "left_leg", table, collision=col)


def test_follower_reference():
    """The follower kernel against the same rules in numpy, on a straight path."""
    path = np.zeros((3, 11, 4), np.float32)
    path[:, :, 0] = np.linspace(0, 2, 11)
    path[:, :, 3] = 0.7
    f = BasePathFollower(path, FollowerCfg(lookahead_m=0.3), device=CPU)
    pose = np.array([[0.0, 0.0, 0.0, 0.76], [1.0, 0.2, np.pi / 2, 0.7], [2.0, 0.0, 0.0, 0.7]], np.float32)
    cmd, done = f.command(pose)
    assert done.tolist() == [False, False, True]
    # Env 0: forward at the capped speed, no turn.  Env 1: the path is to its right (heading +y).
    np.testing.assert_allclose(cmd[0], [1.0, 0.0, 0.0, 0.7], atol=1e-5)
    assert cmd[1, 1] < 0 and cmd[1, 2] < 0 and abs(cmd[1, 0]) <= 1.0 and abs(cmd[1, 1]) <= 0.4 + 1e-6
    np.testing.assert_allclose(cmd[2], [0, 0, 0, 0.7], atol=1e-6)
    # Near the end (6 cm short, yaw 0.15 off): kp alone commands 1.5 * 0.06 m/s and 2 * 0.15
    # rad/s; min_speed_mps / min_yaw_rate lift them outside the tolerances, inside them nothing.
    near = np.array([[1.94, 0.0, -0.15, 0.7], [1.97, 0.0, 0.0, 0.7]], np.float32)
    slow, _ = BasePathFollower(path[:2], FollowerCfg(), device=CPU).command(near)
    np.testing.assert_allclose(slow[0, :3], [1.5 * 0.06 * np.cos(0.15), 1.5 * 0.06 * np.sin(0.15), 0.3], atol=1e-4)
    cfg = FollowerCfg(min_speed_mps=0.2, min_yaw_rate=0.4)
    fast, done = BasePathFollower(path[:2], cfg, device=CPU).command(near)
    np.testing.assert_allclose(fast[0, :3], [0.2 * np.cos(0.15), 0.2 * np.sin(0.15), 0.4], atol=1e-4)
    assert done.tolist() == [False, True] and np.abs(fast[1, :3]).max() == 0.0


def test_follower_drives_the_floating_g1_around_an_obstacle(g1_floating, col):
    from hmg_warp.control import FloatingBaseController
    from hmg_warp.scene import g1_scene
    from hmg_warp.sim import Sim, SimCfg

    box = _boxes([[1.0, 0.0, 0.5]], [[0.2, 0.3, 0.5]])
    start = np.array([[0.0, 0.0, 0.0, 0.76]])
    goal = np.array([[2.0, 0.0, 0.0, 0.76]])
    path = plan_base_path(start, goal, box, BasePlanCfg(num_samples=64, num_waypoints=32, refine_rounds=2),
                          collision=col, posture=g1_floating.stand_qpos())
    assert path.success[0]
    sim = Sim(g1_scene(g1_floating), SimCfg(nworld=1, device=CPU, substeps=4))
    ctl = FloatingBaseController(g1_floating, sim)
    sim.reset()
    ctl.reset_from_state()
    follower = BasePathFollower(path, device=CPU)
    visited, done = [], np.zeros(1, bool)
    for _ in range(400):  # 8 s at 50 Hz
        x, y, z, yaw = ctl.base_pose()[0]
        pose = np.array([[x, y, yaw, z]], np.float32)
        visited.append(pose[0])
        cmd, done = follower.command(pose)
        if done[0]:
            break
        ctl.set_command(cmd)
        sim.step()
    assert done[0], f"not at the goal after 8 s: {visited[-1]}"
    assert np.hypot(*(visited[-1][:2] - goal[0, :2])) <= 0.05 + 1e-3
    clear = col.query(_base_configs(g1_floating, np.array(visited)).astype(np.float32), box).min_world
    assert float(np.min(clear)) > 0.0


@requires_cuda
def test_cuda_plans_match_cpu(g1_floating, col):
    """Both planners on CUDA (moving subset, self cap, moving-only chunks, rigid base sweep)
    solve what they solve on the CPU, with the same clearance to within float rounding."""
    from hmg_warp.spheres import robot_spheres

    col_g = SphereCollision(g1_floating, robot_spheres(g1_floating, device=CPU), device="cuda:0")

    def boxes(pos, half, dev):
        pos = np.asarray(pos, float)
        return World.make(1, boxes=(pos, np.tile([1.0, 0, 0, 0], (len(pos), 1)), np.asarray(half, float)),
                          device=dev)

    post = g1_floating.stand_qpos()
    start, goal = np.tile([0.0, 0.0, 0.0, 0.76], (2, 1)), np.tile([2.0, 0.0, 0.0, 0.76], (2, 1))
    cfg = BasePlanCfg(num_samples=32, num_waypoints=32, refine_rounds=1)
    base = [plan_base_path(start, goal, boxes([[1.0, 0.0, 0.5]], [[0.1, 0.6, 0.5]], dev), cfg, collision=c,
                           posture=post) for c, dev in ((col, CPU), (col_g, "cuda:0"))]
    assert base[0].success.all() and base[1].success.all()
    np.testing.assert_allclose(base[0].min_distance, base[1].min_distance, atol=2e-3)
    table, qs, qg = _arm_problem(g1_floating, col)
    arm = [plan_joint_motion(qs, qg, "left_arm", boxes([[0.6, 0.1, 0.35]], [[0.3, 0.5, 0.35]], dev),
                             PlanCfg(num_samples=32, refine_rounds=1), collision=c)
           for c, dev in ((col, CPU), (col_g, "cuda:0"))]
    assert arm[0].success.all() and arm[1].success.all()
    np.testing.assert_allclose(arm[0].min_distance, arm[1].min_distance, atol=2e-3)


@requires_cuda
def test_cuda_routes_match_cpu(g1_floating, col):
    from hmg_warp.spheres import robot_spheres

    col_g = SphereCollision(g1_floating, robot_spheres(g1_floating, device=CPU), device="cuda:0")
    world, _, start, goal = _route_scene(CPU)
    cpu = _routes(g1_floating, col, world, start, goal)
    gpu = _routes(g1_floating, col_g, _route_scene("cuda:0")[0], start, goal)
    np.testing.assert_array_equal(cpu[2], gpu[2])
    for b in np.nonzero(cpu[2])[0]:
        np.testing.assert_allclose(cpu[0][b, :cpu[2][b]], gpu[0][b, :gpu[2][b]], atol=1e-4)
        np.testing.assert_allclose(cpu[1][b, :cpu[2][b]], gpu[1][b, :gpu[2][b]], atol=1e-5)
