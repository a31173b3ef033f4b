"""Trajectory-sampling motion planning on the sphere collision model, batched over problems.

    plan = plan_joint_motion(q_start, q_goal, ("left_arm",), world, collision=col)
    plan.traj[b, :plan.length[b]]        # joint targets at the controller rate, within limits
    plan.traj_torch(rows, cols)          # the same for some rows (and qpos columns), on the device

    path = plan_base_path(base_start, base_goal, world, collision=col, posture=q_walk)
    follower = BasePathFollower(path)
    cmd, done = follower.command(base_pose)   # [vx, vy, yaw_rate, z] for the leg policy

Both planners sample K smooth candidates per problem (the straight line plus sine-mode
perturbations that vanish at the ends, so start and goal are exact), check all B*K*T
configurations in batched sphere-collision launches (robot self + world for arm motions;
the whole-body spheres in the walking posture against the world for base paths), keep the
best collision-free one and refine it by a few rounds of resampling around it with a
shrinking spread (CEM style, ``refine_fraction`` as many candidates per round; the best is
never lost). Nothing loops over problems in Python:
the loops are over sampling rounds and memory-bounded chunks of samples. With
``straight_first`` (the default) the straight line is checked for every problem first and only
the problems where it collides are sampled: a clear straight line is taken as it is, so most
easy motions cost one candidate instead of K x rounds; ``retry_samples`` then samples the rows
still without a path once more, so only the hardest rows pay for more candidates. With
``coarse_stride`` (4) a chunk checks every 4th point of its candidates first and the other
points only of those clear there.

Failure is reported, not hidden: ``reason`` is 0 (solved), 1 (start in collision),
2 (goal in collision) or 3 (no collision-free candidate found).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import mujoco
import numpy as np
import warp as wp

from hmg_warp._arrays import as_warp_2d
from hmg_warp.collision import root_body
from hmg_warp.kernels import planning as _k

__all__ = ["PlanCfg", "PlanResult", "BasePlanCfg", "BasePathResult", "FollowerCfg", "BasePathFollower",
           "plan_joint_motion", "plan_base_path", "clear_base_goal", "REASONS"]

REASONS = ("solved", "start in collision", "goal in collision", "no collision-free path found")
_BIG = 1.0e9


@dataclass
class PlanCfg:
    """Arm (joint-space) planning."""

    num_samples: int = 256  # K candidates per problem in the first round
    # Candidates per refinement round, as a fraction of num_samples: the first round finds the
    # path, the rounds around it only shorten it (CPU, 64 table problems x 256: 1.0 -> 0.25 is
    # 4.9 -> 2.8 s, success and clearance the same, path cost +0.4%).
    refine_fraction: float = 0.25
    num_waypoints: int = 32  # T waypoints per candidate
    substeps: int = 2  # checked points per waypoint interval: (T - 1) * substeps + 1
    num_modes: int = 4  # sine modes of the perturbation
    noise_rad: float = 0.6  # spread of the first round's mode coefficients (mode m: / (m + 1))
    refine_rounds: int = 3  # resampling rounds around the best, spread shrinking each round
    refine_shrink: float = 0.5
    margin_m: float = 0.0  # clearance the path must keep (sphere model, signed distance)
    resolution_m: float = 0.01  # spheres moving less than this between checked points need no sweep test
    # Sampled candidates resolve self-collision clearances only below this (far sphere groups
    # are skipped; None = exact); the chosen path's min_distance is re-measured exactly.
    self_cap_m: float | None = 0.05
    smooth_weight: float = 0.05
    collision_weight: float = 10.0
    # Sampled candidates are checked in two passes: every coarse_stride-th waypoint (and the
    # last) first, the others only where those are clear (0 or 1: one pass of every point).
    coarse_stride: int = 4
    max_rows: int = 1 << 20  # configurations per collision launch (bounds memory)
    dt_s: float = 0.02  # controller rate of the time-parametrised output
    vel_limit: float = 1.0  # rad/s, every free joint
    acc_limit: float = 4.0  # rad/s^2
    straight_first: bool = True  # sample only where the straight line collides
    # With straight_first: rows that num_samples left without a path are sampled once more with
    # this many, refinement rounds at the full count (0 = off), so only the hard rows pay.
    retry_samples: int = 0
    seed: int = 0


@dataclass
class JointPath:
    """B planned joint paths in closed form, a few host floats a row: start and goal, the path's
    sine-mode coefficients over the free joints and its trapezoidal time profile. The controller
    -rate trajectory is evaluated on the device when asked for (``PlanResult.traj``, or
    ``traj_torch`` for the rows a caller keeps), not copied back for every candidate."""

    qs: np.ndarray  # (B, nq) float32
    qg: np.ndarray  # (B, nq)
    coeffs: np.ndarray  # (B, M, nf) float32
    t_acc: np.ndarray  # (B,) float32: the time profile (kernels.planning.trapezoid_s)
    v_peak: np.ndarray
    acc: np.ndarray
    duration: np.ndarray  # (B,) [s]
    ticks: np.ndarray  # (B,) int32: controller steps to the goal, the goal included
    qadr: np.ndarray  # (nf,) qpos addresses of the free joints
    lo: np.ndarray  # (nf,) their limits
    hi: np.ndarray
    dt_s: float
    device: object
    version: int = 0  # bumped by assign (PlanResult.traj's cache key)

    def assign(self, rows: np.ndarray, other: "JointPath"):
        """Rows ``rows`` take ``other``'s paths (same free joints; a shorter coefficient axis is
        zero-padded: the missing modes are zero)."""
        if other.coeffs.shape[1] > self.coeffs.shape[1]:
            pad = np.zeros(self.coeffs.shape[:1] + (other.coeffs.shape[1] - self.coeffs.shape[1],) + self.coeffs.shape[2:],
                           np.float32)
            self.coeffs = np.concatenate([self.coeffs, pad], 1)
        for f in ("qs", "qg", "t_acc", "v_peak", "acc", "duration", "ticks"):
            getattr(self, f)[rows] = getattr(other, f)
        self.coeffs[rows] = 0.0
        self.coeffs[rows, :other.coeffs.shape[1]] = other.coeffs
        self.version += 1

    def evaluate(self, rows=None) -> wp.array:
        """(n, L, nq) device array of the paths ``rows`` (all by default) at the controller rate,
        L the longest of their ticks, each padded with its goal."""
        rows = np.arange(len(self.ticks)) if rows is None else np.asarray(rows).reshape(-1)
        d, n = self.device, rows.size
        s_w = _s_grid(self.t_acc[rows], self.v_peak[rows], self.acc[rows], self.duration[rows], self.ticks[rows],
                      self.dt_s, d)
        f32 = lambda a: wp.array(np.ascontiguousarray(a, np.float32), dtype=float, device=d)  # noqa: E731
        out = _joint_rows(f32(self.qs[rows]), f32(self.qg[rows]), f32(self.coeffs[rows][:, None]),
                          wp.array(self.qadr.astype(np.int32), dtype=int, device=d), f32(self.lo), f32(self.hi),
                          s_w, self.qs.shape[1], d)
        L = s_w.shape[1]
        return out.reshape((n, L, self.qs.shape[1]))


@dataclass
class PlanResult:
    """traj (B, L, nq) at cfg.dt_s, padded with the goal after length[b] steps (evaluated from
    ``path`` on first access; ``traj_torch`` gives rows of it on the device); length (B,) and
    duration_s (B,) are the path's; success, min_distance [m] along the dense check, cost (score
    of the chosen candidate), reason and the checked waypoints (B, T, nq)."""

    path: JointPath
    success: np.ndarray
    min_distance: np.ndarray
    cost: np.ndarray
    reason: np.ndarray
    waypoints: np.ndarray

    @property
    def length(self) -> np.ndarray:
        return self.path.ticks

    @property
    def duration_s(self) -> np.ndarray:
        return self.path.duration

    @property
    def traj(self) -> np.ndarray:
        """(B, L, nq) host trajectories (evaluated once, then cached)."""
        key = (id(self.path), self.path.version)
        cached = self.__dict__.get("_traj")
        if cached is None or cached[0] != key:
            self.__dict__["_traj"] = cached = (key, self.path.evaluate().numpy())
        return cached[1]

    def traj_torch(self, rows, cols=None):
        """Trajectories of ``rows`` (n,) as a torch tensor on the planner's device, (n, L, nq),
        or (n, L, len(cols)) with ``cols`` qpos addresses, L the longest of those rows."""
        import torch

        t = wp.to_torch(self.path.evaluate(rows))
        return t if cols is None else t[:, :, torch.as_tensor(np.asarray(cols), dtype=torch.long, device=t.device)]


@dataclass
class BasePlanCfg:
    """Base (SE(2) + height) path planning."""

    num_samples: int = 256
    # Candidates per refinement round / num_samples (as PlanCfg). 1 for the base: its rows still
    # without a path go on searching in those rounds (CPU, 64 room problems x 64 samples: 57/64
    # in 12.0 s at 1, 54/64 in 4.9 s at 0.25; with 256 retry samples, as the generator plans,
    # 63/64 in 18.4 s at 1, 62/64 in 16.9 s at 0.25).
    refine_fraction: float = 1.0
    num_waypoints: int = 48
    substeps: int = 1  # checked points per waypoint interval
    # If set, more substeps where needed: the batch's longest straight-line move (xy plus the
    # turn at the robot's reach) checked every max_step_m or closer. A long detour checked too
    # coarsely fails segment certification (the two ends' clearances must exceed the chord)
    # though it is clear.
    max_step_m: float | None = None
    # With straight_first: rows that num_samples left without a path are sampled once more with
    # this many, refinement rounds at the full count (0 = off), so only the hard rows pay.
    retry_samples: int = 0
    num_modes: int = 4
    noise_m: float = 1.0  # lateral spread of the first round (x and y modes)
    noise_yaw_rad: float = 0.5
    refine_rounds: int = 3
    refine_shrink: float = 0.5
    margin_m: float = 0.02
    resolution_m: float = 0.03
    yaw_weight_m_per_rad: float = 0.3  # turning 1 rad costs like walking this far
    smooth_weight: float = 0.05
    collision_weight: float = 10.0
    coarse_stride: int = 4  # two-pass checks of sampled candidates, as PlanCfg
    max_rows: int = 1 << 20
    straight_first: bool = True  # sample only where the first path (the route, or the straight line) collides
    # Paths follow each problem's shortest route around the obstacles' footprints (boxes and
    # object spheres seen from above, kept the robot's reach at their heights plus
    # route_margin_m away; meshes are not seen) instead of the straight line, the sine modes
    # added to it. False: the straight line (DexMimicGen+'s path, the baseline).
    route: bool = True
    # None: what the segment test needs at the checked points, per problem: margin_m, plus half
    # the chord between checked points of a route 1.3x the straight line (turn at the robot's
    # reach included), plus 1 cm, and at least 0.1 m (_ROUTE_MARGIN_MIN_M). CPU, 512 of
    # bench/planning.py's room problems, the route alone: 76.4% at 32 points (66.0% at a fixed
    # 0.1 m); checked every 5 cm 89.6% (the floor; 93.0% without it).
    route_margin_m: float | None = None
    # Where the reach finds no route (a door narrower than the robot's arm span), search again
    # with the base-axis distances of the robot's spheres scaled by each of these in turn: a
    # guide through the gap for the sampler, which finds the heading that fits. CPU, 256
    # room problems checked every 5 cm, 64 samples, a fixed 0.1 m route margin: 98.0% in 11.6 s
    # with (0.6,), 92.6% in 28.0 s without; the route alone 87.5% against 82.4%.
    route_retry_scales: tuple = (0.6,)
    seed: int = 0


@dataclass
class BasePathResult:
    """waypoints (B, T, 4) [x, y, yaw, z] of the chosen path, T = (num_waypoints - 1) * substeps + 1
    (the checked points; rows planned with fewer repeat their last); success, min_distance, cost,
    reason."""

    waypoints: np.ndarray
    success: np.ndarray
    min_distance: np.ndarray
    cost: np.ndarray
    reason: np.ndarray


def _group_qadr(robot, free) -> np.ndarray:
    if isinstance(free, str):
        free = (free,)
    free = tuple(free)
    if free and all(isinstance(f, str) for f in free):
        names = {"arms": ("left_arm", "right_arm")}
        groups = [g for f in free for g in names.get(f, (f,))]
        unknown = [g for g in groups if g not in robot.group_qpos or g == "base"]
        if unknown:
            raise ValueError(f"free_joints: unknown groups {unknown}; use "
                             f"{sorted(k for k in robot.group_qpos if k != 'base') + ['arms']} or qpos indices")
        return np.concatenate([robot.group_qpos[g] for g in groups]).astype(np.int32)
    qadr = np.asarray(free, dtype=np.int64).reshape(-1)
    if qadr.size == 0 or qadr.min() < 0 or qadr.max() >= robot.model.nq:
        raise ValueError(f"free_joints: expected group names or qpos indices in [0, {robot.model.nq})")
    return qadr.astype(np.int32)


def refine_samples(cfg) -> int:
    """Candidates per problem in each refinement round of ``cfg`` (PlanCfg or BasePlanCfg)."""
    return max(1, int(round(cfg.num_samples * cfg.refine_fraction)))


def _chunks(n: int, most: int) -> tuple[int, int]:
    """(chunks, width): n samples in the fewest chunks of at most ``most``, widths balanced
    (256 in chunks of at most 79 is 4 x 64, not 4 x 79)."""
    c = -(-n // max(1, most))
    return c, -(-n // c)


@dataclass
class _Layout:
    """Rows (b, k, t) of K candidates per problem (the sampler's buffers), with the
    per-candidate arrays of that width."""

    rows: int
    env_rows: wp.array
    buf: object
    fk: object
    seg_ok: wp.array
    world_caps: wp.array
    coeffs: wp.array
    traj_min: wp.array
    traj_score: wp.array
    traj_ok: wp.array


class _Sampler:
    """The sampling loop shared by both planners: rounds x chunks of (B, K) candidates. Round 0
    draws num_samples per problem, each refinement round refine_samples(cfg), every chunk of
    one width K (one row layout: after the first chunk, only what moves is recomputed)."""

    def __init__(self, collision, B, nf, cfg, world, env_np, self_cap_m=None):
        self.col, self.B, self.nf, self.cfg, self.world = collision, B, nf, cfg, world
        self.d = collision.device
        if cfg.num_waypoints < 2 or cfg.substeps < 1:
            raise ValueError(f"num_waypoints={cfg.num_waypoints} (must be >= 2), substeps={cfg.substeps} (>= 1)")
        self.T = (cfg.num_waypoints - 1) * cfg.substeps + 1
        if cfg.num_samples < 1 or not 0.0 < cfg.refine_fraction <= 1.0:
            raise ValueError(f"num_samples={cfg.num_samples} (must be >= 1), refine_fraction={cfg.refine_fraction} "
                             "(must lie in (0, 1])")
        most = cfg.max_rows // (B * self.T)
        # Chunks per round, all of one width: the refinement rounds' balanced width, round 0
        # drawn in chunks of it (its count rounded up to a multiple). One layout of 4 chunks of
        # 64 checked 24% faster than one chunk of 256 then chunks of 64, at the same success
        # (CPU, 256 table problems x 3 scenes x 2 seeds).
        n_refine, K = _chunks(refine_samples(cfg), most)
        if cfg.refine_rounds == 0:
            n_first, K = _chunks(cfg.num_samples, most)
        else:
            n_first = -(-cfg.num_samples // K)
        self.K = K
        self.plan = [n_first] + [n_refine] * int(cfg.refine_rounds)
        # A lone straight line is checked exactly; sampling resolves self clearances up to the cap
        # and world clearances up to what the segment test needs (segment_caps).
        self.sampling = cfg.num_samples > 1 or cfg.refine_rounds > 0
        self.cap_m = self_cap_m if self.sampling else None
        if self.cap_m is not None and not self.cap_m > max(cfg.margin_m, collision.cfg.activation_m):
            raise ValueError(f"self_cap_m={self.cap_m}: must exceed margin_m={cfg.margin_m} and the collision "
                             f"activation distance {collision.cfg.activation_m} (or None for exact clearances)")
        self.M = int(cfg.num_modes)
        d = self.d
        self.mean = wp.zeros((B, self.M, nf), dtype=float, device=d)
        self.center = wp.zeros((B, self.M, nf), dtype=float, device=d)  # the mean at a round's start
        self.best_score = wp.full(B, _BIG, dtype=float, device=d)
        self.best_ok = wp.zeros(B, dtype=int, device=d)
        self.best_min = wp.full(B, -_BIG, dtype=float, device=d)
        self.rows = n = B * K * self.T
        self.violation = wp.zeros(n, dtype=float, device=d)
        self._no_caps = wp.empty(0, dtype=float, device=d)
        self._no_alive = wp.empty(0, dtype=int, device=d)
        self.lay = _Layout(
            rows=n, env_rows=wp.array(np.repeat(env_np, K * self.T).astype(np.int32), dtype=int, device=d),
            buf=collision.buffers(n, grad=False), fk=collision.kin.buffers(n),
            seg_ok=wp.zeros(n, dtype=int, device=d), world_caps=wp.zeros(n, dtype=float, device=d),
            coeffs=wp.zeros((B, K, self.M, nf), dtype=float, device=d), traj_min=wp.zeros((B, K), dtype=float, device=d),
            traj_score=wp.zeros((B, K), dtype=float, device=d), traj_ok=wp.zeros((B, K), dtype=int, device=d))
        self.s_grid = wp.array(np.tile(np.linspace(0.0, 1.0, self.T, dtype=np.float32), (B, 1)), dtype=float,
                               device=d)
        # Two-pass checks: every coarse_stride-th point (and the last) of all candidates first,
        # the rest only for the candidates clear there.
        stride = int(cfg.coarse_stride)
        if stride < 0:
            raise ValueError(f"coarse_stride={stride}: must be >= 0 (0 or 1: one pass)")
        self.two_pass = self.sampling and 1 < stride < self.T - 1
        if self.two_pass:
            t = np.arange(self.T)
            marks = ((t % stride == 0) | (t == self.T - 1)).astype(np.int32)
            self.coarse_on = wp.array(np.tile(marks, B * K), dtype=int, device=d)
            self.fine_on = wp.zeros(n, dtype=int, device=d)
            self.alive = wp.zeros(B * K, dtype=int, device=d)

    def run(self, sigma: np.ndarray, make_rows, length_rows, length_qadr, length_weight, lever, self_collision,
            subset=None, place=None, moved_qadr=None, moved_lever=None):
        """make_rows(coeffs, s_of) fills qpos rows (and self.violation); returns the qpos array.
        ``subset``: only these spheres move (the rest was checked at the start); ``place(qpos,
        layout)``: computes the rows' root FK into the layout and returns their RigidSweep
        (a fixed posture moved rigidly: world distances only).
        ``moved_qadr``/``moved_lever``: every coordinate of length_rows() that changes along a
        path, with its lever (0: a translation), if more than length_qadr (the world caps'
        chord bound needs them all)."""
        cfg, d = self.cfg, self.d
        sig = wp.array(np.asarray(sigma, np.float32), dtype=float, device=d)
        lq = wp.array(np.asarray(length_qadr, np.int32), dtype=int, device=d)
        lw = wp.array(np.asarray(length_weight, np.float32), dtype=float, device=d)
        lev = wp.array(np.asarray(lever, np.float32), dtype=float, device=d)
        mq = lq if moved_qadr is None else wp.array(np.asarray(moved_qadr, np.int32), dtype=int, device=d)
        ml = lev if moved_lever is None else wp.array(np.asarray(moved_lever, np.float32), dtype=float, device=d)
        cap = self.cap_m
        # Every chunk fills the same rows with the same problems' fixed joints: after the first,
        # only the bodies and spheres of the subset are recomputed.
        lay, K, fresh = self.lay, self.K, False
        for r, n_chunks in enumerate(self.plan):
            scale = float(cfg.refine_shrink) ** r
            # Every chunk of a round samples around the best at the round's start (the first
            # chunk keeps it as candidate 0), so how many chunks a round takes does not change
            # what it draws from. (Centring later chunks on the best so far lost 1% of the arm
            # problems, CPU, 256 x 3 scenes x 2 seeds.)
            wp.copy(self.center, self.mean)
            for c in range(n_chunks):
                wp.launch(_k.sample_coeffs, dim=(self.B, K, self.M, self.nf), device=d,
                          inputs=[self.center, sig, scale, int(cfg.seed) * 100_003 + r * 1009 + c, int(c == 0)],
                          outputs=[lay.coeffs])
                qpos = make_rows(lay.coeffs, self.s_grid)
                rigid = place(qpos, lay) if place is not None else None
                caps = None
                if self.sampling:
                    caps = lay.world_caps
                    wp.launch(_k.segment_caps, dim=lay.rows, device=d,
                              inputs=[length_rows(), mq, ml, self.T, float(cfg.margin_m),
                                      float(self.col.cfg.activation_m)], outputs=[caps])
                query = dict(fk=lay.fk, self_collision=self_collision, subset=subset, self_cap_m=cap,
                             moving_only=subset is not None and fresh, rigid=rigid, world_cap_rows=caps)
                # The first chunk computes every row in one pass: later chunks' masked passes
                # reuse what it left in the rows (the fixed joints' bodies and spheres).
                two = self.two_pass and fresh
                if two:
                    self.col.launch(qpos, self.world, lay.env_rows, lay.buf, row_on=self.coarse_on, **query)
                    wp.launch(_k.coarse_survivors, dim=self.B * K, device=d,
                              inputs=[lay.buf.min_all, self.violation, self.coarse_on, self.T, float(cfg.margin_m)],
                              outputs=[self.alive, self.fine_on])
                    self.col.launch(qpos, self.world, lay.env_rows, lay.buf, row_on=self.fine_on, **query)
                else:
                    self.col.launch(qpos, self.world, lay.env_rows, lay.buf, **query)
                alive, coarse = (self.alive, self.coarse_on) if two else (self._no_alive, self._no_alive)
                fresh = True
                wp.launch(_k.segment_clear, dim=lay.rows, device=d,
                          inputs=[lay.buf.centers, self.col.radii, lay.buf.sphere_min, lay.env_rows,
                                  length_rows(), lq, lev, self.T, float(cfg.margin_m), float(cfg.resolution_m),
                                  self._no_caps if caps is None else caps, lay.buf.group_min, self.col.group_start,
                                  *self.col.sweep_inputs(rigid, lay.fk), alive],
                          outputs=[lay.seg_ok])
                wp.launch(_k.score_paths, dim=(self.B, K), device=d,
                          inputs=[lay.buf.min_all, lay.buf.cost, self.violation, length_rows(), lq, lw,
                                  lay.seg_ok, lay.coeffs, self.T, float(cfg.margin_m), float(cfg.smooth_weight),
                                  float(cfg.collision_weight), alive, coarse],
                          outputs=[lay.traj_min, lay.traj_score, lay.traj_ok])
                wp.launch(_k.select_best, dim=self.B, device=d,
                          inputs=[lay.traj_min, lay.traj_score, lay.traj_ok, lay.coeffs],
                          outputs=[self.best_score, self.best_ok, self.best_min, self.mean])
        return self.mean.numpy(), self.best_ok.numpy().astype(bool), self.best_min.numpy(), self.best_score.numpy()


def _levers(collision, qadr) -> np.ndarray | float:
    """Upper bounds on how far any robot sphere can be from each joint's axis (any
    configuration): sphere offset + the rigid body offsets along the chain + the joint's offset
    in its body. A joint moving by dq moves no sphere farther than lever * |dq|. A slide with
    no rotation above it in the chain (the floating G1's base x, y, z) gets 0: it moves every
    sphere along a straight line and bends no path (the segment test's sag); other slides 1.
    qadr None: the bound from the root body (the base planner's reach for turning)."""
    m = collision.model
    body, local, radii = collision.sphere_body_np, collision.sphere_local.numpy()[0], collision.radii.numpy()[0]
    live = radii > 0
    off = np.linalg.norm(m.body_pos, axis=1)

    def reach_from(root: int) -> float:
        best = 0.0
        for s in np.nonzero(live)[0]:
            b, dist = int(body[s]), float(np.linalg.norm(local[s]))
            while b != root and b > 0:
                dist += off[b]
                b = int(m.body_parentid[b])
            if b == root:
                best = max(best, dist)
        return best

    if qadr is None:
        root = root_body(m)
        return reach_from(root) + 0.05
    out = []
    slide = int(mujoco.mjtJoint.mjJNT_SLIDE)

    def rotation_above(j: int) -> bool:
        """A rotational dof on the chain above joint j (MuJoCo's dof_parentid)."""
        k = int(m.dof_parentid[m.jnt_dofadr[j]])
        while k >= 0 and int(m.jnt_type[m.dof_jntid[k]]) == slide:
            k = int(m.dof_parentid[k])
        return k >= 0

    for a in qadr:
        j = int(np.nonzero(m.jnt_qposadr == a)[0][0])
        if int(m.jnt_type[j]) == slide:
            out.append(1.0 if rotation_above(j) else 0.0)
        else:
            out.append(reach_from(int(m.jnt_bodyid[j])) + float(np.linalg.norm(m.jnt_pos[j])))
    return np.array(out)


def _clearance(collision, q, world, env, self_collision=None, T=1, subset=None) -> np.ndarray:
    """Exact clearance of (B * T, nq) rows ``q`` (T points of each problem's path), minimum
    per problem (B,)."""
    buf = collision.buffers(q.shape[0], grad=False)
    rows = wp.array(np.repeat(np.asarray(env, np.int32), T), dtype=int, device=collision.device)
    collision.launch(q, world, rows, buf, self_collision=self_collision, subset=subset)
    return buf.min_all.numpy().reshape(-1, T).min(axis=1)


def _straight_first(plan, cfg, env, B, collision):
    """``plan(cfg, rows, env)`` on the straight line (one candidate, one round) for all B
    problems, then with ``cfg`` (K samples) on the rows whose straight line collides (reason 3),
    then (``cfg.retry_samples``) once more on the rows still without a path, with that many
    samples, other random draws and refinement at the full count; results are written back into
    the first result. Arrays with a time axis of another length (the arm trajectory) are padded
    with their last row."""
    env_np = _env(env, B, collision)
    first = plan(replace(cfg, num_samples=1, refine_rounds=0, straight_first=False), np.arange(B), env_np)
    redo = np.nonzero(first.reason == 3)[0]
    if redo.size == 0 or cfg.num_samples <= 1 and cfg.refine_rounds == 0:
        return first
    _merge(first, plan(replace(cfg, straight_first=False), redo, env_np[redo]), redo)
    again = np.nonzero(first.reason == 3)[0]  # sampled, still without a path
    if cfg.retry_samples > 0 and again.size:
        retry = replace(cfg, num_samples=cfg.retry_samples, refine_fraction=1.0, straight_first=False,
                        seed=cfg.seed + 1)
        _merge(first, plan(retry, again, env_np[again]), again)
    return first


def _merge(first, rest, redo):
    """Write result ``rest`` into rows ``redo`` of ``first``, in place (a time axis shorter
    than the other's is padded with its last row; only a longer ``rest`` reallocates; a
    JointPath takes the rows' paths)."""
    for f in fields(first):
        a, b = getattr(first, f.name), getattr(rest, f.name)
        if isinstance(a, JointPath):
            a.assign(redo, b)
            continue
        if a.ndim >= 2 and a.shape[1] < b.shape[1]:
            grown = np.empty((a.shape[0], b.shape[1]) + a.shape[2:], a.dtype)
            grown[:, :a.shape[1]] = a
            grown[:, a.shape[1]:] = a[:, -1:]
            a = grown
        elif not a.flags.writeable:
            a = a.copy()
        if a.ndim >= 2 and b.shape[1] < a.shape[1]:
            a[redo, :b.shape[1]] = b
            a[redo, b.shape[1]:] = b[:, -1:]
        else:
            a[redo] = b
        setattr(first, f.name, a)


def _env(env, B, collision):
    e = np.zeros(B, np.int32) if env is None else np.asarray(env, np.int32).reshape(-1)
    if e.shape != (B,) or (B and (e.min() < 0 or e.max() >= collision.num_envs)):
        raise ValueError(f"env: expected ({B},) indices in [0, {collision.num_envs})")
    return e


def plan_joint_motion(q_start, q_goal, free_joints, world=None, cfg: PlanCfg | None = None, *,
                      collision, env=None) -> PlanResult:
    """Collision-free joint motions from ``q_start`` to ``q_goal`` (B, nq) moving only
    ``free_joints`` (group names such as ``"left_arm"``, ``"arms"``, ``"waist"``, or qpos
    indices; every other joint stays at q_start). ``collision``: the robot's
    :class:`~hmg_warp.collision.SphereCollision`; ``world``: its obstacles; ``env`` (B,)."""
    cfg = cfg or PlanCfg()
    robot = collision.robot
    d = collision.device
    qs = as_warp_2d(q_start, "q_start", robot.model.nq, device=d).array
    qg = as_warp_2d(q_goal, "q_goal", robot.model.nq, device=d).array
    B = qs.shape[0]
    if qg.shape[0] != B:
        raise ValueError(f"q_goal: {qg.shape[0]} rows for {B} start rows")
    for v in ("vel_limit", "acc_limit", "dt_s"):
        if not getattr(cfg, v) > 0:
            raise ValueError(f"PlanCfg.{v}={getattr(cfg, v)}: must be > 0")
    if cfg.straight_first:
        qs_np, qg_np = qs.numpy(), qg.numpy()
        return _straight_first(lambda c, i, e: plan_joint_motion(qs_np[i], qg_np[i], free_joints, world, c,
                                                                 collision=collision, env=e),
                               cfg, env, B, collision)
    env_np = _env(env, B, collision)
    qadr = _group_qadr(robot, free_joints)
    nf = qadr.size
    lo_all, hi_all = robot.joint_limits()
    lo, hi = lo_all[qadr], hi_all[qadr]
    qs_np, qg_np = qs.numpy().astype(np.float64), qg.numpy().astype(np.float64)
    fixed = np.setdiff1d(np.arange(robot.model.nq), qadr)
    moved_fixed = np.abs(qg_np[:, fixed] - qs_np[:, fixed]).max(axis=1) > 1e-4 if fixed.size else np.zeros(B, bool)
    if moved_fixed.any():
        raise ValueError(f"q_goal: rows {np.nonzero(moved_fixed)[0][:5].tolist()} differ from q_start outside "
                         "free_joints; plan the other joints separately or add them to free_joints")
    out_lim = ((qs_np[:, qadr] < lo - 1e-4) | (qs_np[:, qadr] > hi + 1e-4) |
               (qg_np[:, qadr] < lo - 1e-4) | (qg_np[:, qadr] > hi + 1e-4)).any(axis=1)
    if out_lim.any():
        raise ValueError(f"q_start/q_goal: rows {np.nonzero(out_lim)[0][:5].tolist()} are outside the joint limits")

    # Only the spheres below the free joints move: the rest, and its pairs, is as at the start,
    # so the candidates test the moving part alone, and so do the start and goal checks: a
    # collision elsewhere is none of this motion's doing (a legged G1 mid-step: the legs' spheres,
    # conservative, 4 mm into each other, failed every arm plan with "start in collision").
    moving = collision.moving(qadr)
    start_clear = _clearance(collision, qs, world, env_np, subset=moving)
    goal_clear = _clearance(collision, qg, world, env_np, subset=moving)

    smp = _Sampler(collision, B, nf, cfg, world, env_np, cfg.self_cap_m)
    qadr_w = wp.array(qadr, dtype=int, device=d)
    lo_w = wp.array(lo.astype(np.float32), dtype=float, device=d)
    hi_w = wp.array(hi.astype(np.float32), dtype=float, device=d)
    qrows = wp.zeros((smp.rows, robot.model.nq), dtype=float, device=d)

    def make_rows(coeffs, s_of):
        wp.launch(_k.joint_paths, dim=(B, coeffs.shape[1], s_of.shape[1]), device=d,
                  inputs=[qs, qg, coeffs, qadr_w, lo_w, hi_w, s_of], outputs=[qrows, smp.violation])
        return qrows

    mean, ok, dmin, score = smp.run(np.full(nf, cfg.noise_rad), make_rows, lambda: qrows, qadr,
                                    np.ones(nf), _levers(collision, qadr), None, moving)
    best = wp.array(mean[:, None].astype(np.float32), dtype=float, device=d)
    if smp.cap_m is not None:  # the chosen path's clearance, exact (sampling saw it capped)
        q_best = _joint_rows(qs, qg, best, qadr_w, lo_w, hi_w, smp.s_grid, robot.model.nq, d)
        dmin = _clearance(collision, q_best, world, env_np, T=smp.T, subset=moving)
    reason = np.where(start_clear < cfg.margin_m, 1, np.where(goal_clear < cfg.margin_m, 2, np.where(ok, 0, 3)))
    success = reason == 0

    # Waypoints of the chosen path and its time parametrisation under the velocity and
    # acceleration limits: s(t) trapezoidal with |q'| s' <= v and |q'| s'' + |q''| s'^2 <= a.
    waypoints = _eval_joint(qs, qg, best, qadr_w, lo_w, hi_w, np.linspace(0, 1, cfg.num_waypoints), B, robot, d)
    path = JointPath(qs=qs_np.astype(np.float32), qg=qg_np.astype(np.float32), coeffs=mean.astype(np.float32),
                     qadr=qadr, lo=lo.astype(np.float32), hi=hi.astype(np.float32), dt_s=float(cfg.dt_s), device=d,
                     **_time_profile(qs, qg, best, qadr_w, cfg))
    return PlanResult(path=path, success=success,
                      min_distance=np.minimum(dmin, np.minimum(start_clear, goal_clear)),
                      cost=np.where(ok, score, np.inf), reason=reason.astype(np.int32), waypoints=waypoints)


def _joint_rows(qs, qg, coeffs, qadr_w, lo_w, hi_w, s_w, nq, d) -> wp.array:
    """(B * L, nq) configurations of path ``coeffs`` (B, 1, M, nf) at s_w (B, L), clamped into
    the limits."""
    B, L = s_w.shape
    out = wp.zeros((B * L, nq), dtype=float, device=d)
    wp.launch(_k.joint_paths, dim=(B, 1, L), device=d, inputs=[qs, qg, coeffs, qadr_w, lo_w, hi_w, s_w],
              outputs=[out, wp.zeros(B * L, dtype=float, device=d)])
    return out


def _eval_joint(qs, qg, coeffs, qadr_w, lo_w, hi_w, s, B, robot, d):
    """(B, L, nq) host configurations of path ``coeffs`` at s: (L,) or (B, L) on the host, or a
    (B, L) device array."""
    if not isinstance(s, wp.array):
        s = wp.array(np.broadcast_to(np.asarray(s, np.float32), (B, np.shape(s)[-1])).copy(), dtype=float, device=d)
    out = _joint_rows(qs, qg, coeffs, qadr_w, lo_w, hi_w, s, robot.model.nq, d)
    return out.numpy().reshape(B, s.shape[1], -1)


def _time_profile(qs, qg, coeffs, qadr_w, cfg: PlanCfg, num_s: int = 513) -> dict:
    """Per problem (path 0 of ``coeffs`` (B, 1, M, nf) on the device) the trapezoidal time
    profile's parameters (host (B,) arrays t_acc, v_peak, acc, duration [s], ticks).

    s(t) is trapezoidal with |q'| s' <= v and |q'| s'' + |q''| s'^2 <= a, |q'| and |q''| the
    path's largest slopes over num_s points (path_slope_bounds); only those (B,) bounds and
    the profile's parameters pass through the host."""
    d, B = qs.device, qs.shape[0]
    d1_w, d2_w = wp.zeros(B, dtype=float, device=d), wp.zeros(B, dtype=float, device=d)
    wp.launch(_k.path_slope_bounds, dim=B, device=d, inputs=[qs, qg, coeffs, qadr_w, int(num_s)],
              outputs=[d1_w, d2_w])
    d1, d2 = d1_w.numpy().astype(np.float64), d2_w.numpy().astype(np.float64)
    tiny = 1e-9
    vs = np.minimum(cfg.vel_limit / np.maximum(d1, tiny), np.sqrt(cfg.acc_limit / (2 * np.maximum(d2, tiny))))
    acc = cfg.acc_limit / (2 * np.maximum(d1, tiny))
    tri = vs * vs / acc >= 1.0  # never reaches the cruise speed
    t_acc = np.where(tri, np.sqrt(1.0 / acc), vs / acc)
    vpk = np.where(tri, np.sqrt(acc), vs)
    duration = np.where(tri, 2 * t_acc, 1.0 / vs + vs / acc)
    duration = np.where(d1 < 1e-6, 0.0, duration)
    ticks = np.ceil(duration / cfg.dt_s).astype(np.int64) + 1
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return {"t_acc": f32(t_acc), "v_peak": f32(vpk), "acc": f32(acc), "duration": duration,
            "ticks": ticks.astype(np.int32)}


def _s_grid(t_acc, v_peak, acc, duration, ticks, dt_s: float, d) -> wp.array:
    """(n, L) device array: s at every control tick of each time profile (1 after its end), L
    the longest ``ticks``."""
    n = len(ticks)
    L = int(np.max(ticks)) if n else 1
    f32 = lambda a: wp.array(np.ascontiguousarray(a, np.float32), dtype=float, device=d)  # noqa: E731
    s_w = wp.zeros((n, L), dtype=float, device=d)
    wp.launch(_k.trapezoid_s, dim=(n, L), device=d,
              inputs=[f32(t_acc), f32(v_peak), f32(acc), f32(duration), float(dt_s)], outputs=[s_w])
    return s_w


def _base_adr(robot) -> np.ndarray:
    """The base kernel's qpos addresses (x, y, z, yaw): the floating G1's slide/hinge joints;
    unused on the legged G1 (its free joint)."""
    if robot.embodiment == "legged":
        return np.zeros(4, np.int32)
    m = robot.model
    return np.array([m.joint(n).qposadr[0] for n in ("base_x", "base_y", "base_z", "base_yaw")], np.int32)


# The least default route margin. drill_lift_obstacle's first base plans (CPU, 16 envs, the route
# alone, checked every 3 cm as the generator plans): 9/16 certified at 0.1 m, 4/16 at the chord's
# need alone (4.5 cm), which lets routes squeeze past the blocking shelf's end.
_ROUTE_MARGIN_MIN_M = 0.1


def _no_route(device) -> tuple:
    """base_paths' route inputs for straight lines."""
    return (wp.empty((0, 0), dtype=wp.vec2, device=device), wp.empty((0, 0), dtype=float, device=device),
            wp.empty(0, dtype=int, device=device))


def base_routes(collision, start: wp.array, goal: wp.array, q_start: wp.array, world, env_np,
                margin_m=_ROUTE_MARGIN_MIN_M, retry_scales=()) -> tuple:
    """Each problem's shortest route from ``start`` to ``goal`` (B, 4) [x, y, yaw, z] around
    the footprints of ``world``'s boxes and object spheres, kept the reach of the robot in
    ``q_start`` (B, nq; the posture at the start pose) at each obstacle's height plus
    ``margin_m`` (one, or (B,) per problem) away (``kernels.planning.base_routes``). Returns
    (route (B, V) vec2, its arc-length fractions (B, V), its vertex count (B,); 0 where the
    straight line is the route, -1 where none exists), the base path kernel's route inputs.
    ``retry_scales``: the rows without a route are searched again with the spheres' base-axis
    distances scaled by each in turn (:attr:`BasePlanCfg.route_retry_scales`)."""
    d, B = collision.device, start.shape[0]
    E, K = world.box_pos.shape
    n_obs = K + world.sphere_centers.shape[1]
    fp = [wp.zeros((E, n_obs), dtype=wp.vec2, device=d) for _ in range(4)]  # centre, axis, half, z range
    wp.launch(_k.obstacle_footprints, dim=(E, n_obs), device=d,
              inputs=[world.box_pos, world.box_quat, world.box_half, world.sphere_centers, world.sphere_radii],
              outputs=fp)
    rows = wp.array(np.asarray(env_np, np.int32), dtype=int, device=d)
    buf = collision.buffers(B, grad=False)
    collision.launch(q_start, None, rows, buf, self_collision=False)  # FK and sphere centres
    reach = wp.zeros((B, n_obs), dtype=float, device=d)
    margin = wp.array(np.broadcast_to(np.asarray(margin_m, np.float32), (B,)).copy(), dtype=float, device=d)
    NN = 2 + 4 * n_obs
    pos = wp.zeros((B, NN), dtype=wp.vec2, device=d)
    cost = wp.zeros((B, NN), dtype=float, device=d)
    prev, state = wp.zeros((B, NN), dtype=int, device=d), wp.zeros((B, NN), dtype=int, device=d)
    route, route_s = wp.zeros((B, NN), dtype=wp.vec2, device=d), wp.zeros((B, NN), dtype=float, device=d)
    route_n = wp.zeros(B, dtype=int, device=d)
    for i, scale in enumerate((1.0,) + tuple(retry_scales)):
        wp.launch(_k.obstacle_reach, dim=(B, n_obs), device=d,
                  inputs=[buf.centers, collision.radii, rows, start, goal, fp[2], fp[3], margin, float(scale)],
                  outputs=[reach])
        wp.launch(_k.base_routes, dim=B, device=d, inputs=[start, goal, rows, fp[0], fp[1], fp[2], reach],
                  outputs=[pos, cost, prev, state, route, route_s, route_n, int(i > 0)])
    return route, route_s, route_n


def _rigid_placer(collision, q_start, env_np):
    """The base planner's sphere placement: the posture moves rigidly with the root body, so
    each problem's sphere centres in the root frame are computed once (from its start rows
    ``q_start`` (B, nq)) and every candidate row needs the root's FK alone."""
    d, B = collision.device, q_start.shape[0]
    sweep = collision.rigid_sweep(q_start, wp.array(np.asarray(env_np, np.int32), dtype=int, device=d))
    roots = wp.array(np.array([sweep.root], np.int32), dtype=int, device=d)
    from_root = wp.zeros(1, dtype=int, device=d)

    def place(qpos, lay):
        collision.kin.launch_fk(qpos, lay.fk, bodies=roots, start=from_root, sites=False)
        return replace(sweep, rows_per_problem=lay.rows // B)

    return place


def clear_base_goal(base_goal, world, *, collision, posture, env=None, margin_m: float = BasePlanCfg.margin_m,
                    max_back_m: float = 0.25, step_m: float = 0.025):
    """Move base goals (B, 4) [x, y, yaw, z] whose whole-body spheres in ``posture`` touch the
    world (closer than ``margin_m``) back along their heading, by the least multiple of
    ``step_m`` up to ``max_back_m`` that clears it: a stand pose carried over from the source
    demo by a rotated object can end inside the table's edge, and a step back keeps the object
    within reach. Returns (goals (B, 4), back_m (B,), ok (B,)); rows that clear at no offset stay
    as they are; ``ok`` is False where none clears."""
    robot, d = collision.robot, collision.device
    g = np.asarray(base_goal, np.float64).reshape(-1, 4)
    B = g.shape[0]
    post = np.broadcast_to(np.asarray(posture, np.float32), (B, robot.model.nq))
    env_np = _env(env, B, collision)
    back = np.arange(int(round(max_back_m / step_m)) + 1) * step_m  # (K,)
    K = len(back)
    cand = np.repeat(g[:, None], K, 1)
    cand[..., 0] -= back[None] * np.cos(g[:, 2:3])
    cand[..., 1] -= back[None] * np.sin(g[:, 2:3])
    cand = cand.reshape(B * K, 4).astype(np.float32)
    m = robot.model
    legged = robot.embodiment == "legged"
    adr = _base_adr(robot)
    cw = wp.array(cand, dtype=float, device=d)
    q = wp.zeros((B * K, m.nq), dtype=float, device=d)
    p = wp.zeros((B * K, 4), dtype=float, device=d)
    wp.launch(_k.base_paths, dim=(B * K, 1, 1), device=d,
              inputs=[cw, cw, wp.zeros((B * K, 1, BasePlanCfg.num_modes, 3), dtype=float, device=d),
                      wp.array(np.ascontiguousarray(np.repeat(post, K, 0)), dtype=float, device=d), int(legged),
                      wp.array(adr, dtype=int, device=d), wp.ones((B * K, 1), dtype=float, device=d), *_no_route(d)],
              outputs=[q, p])
    clear = (_clearance(collision, q, world, np.repeat(env_np, K), self_collision=False)
             >= margin_m).reshape(B, K)
    ok = clear.any(1)
    k = np.where(ok, np.argmax(clear, 1), 0)
    return cand.reshape(B, K, 4)[np.arange(B), k].astype(np.float64), back[k], ok


def plan_base_path(base_start, base_goal, world, cfg: BasePlanCfg | None = None, *, collision, posture,
                   env=None) -> BasePathResult:
    """Collision-free base paths from ``base_start`` to ``base_goal`` (B, 4) [x, y, yaw, z]:
    the whole-body spheres in ``posture`` (B, nq) or (nq,) (the walking configuration; its base
    coordinates are replaced along the path) swept against ``world``. The height z is
    interpolated linearly; x, y and yaw follow the sampled curve."""
    cfg = cfg or BasePlanCfg()
    robot = collision.robot
    d = collision.device
    st = as_warp_2d(base_start, "base_start", 4, device=d).array
    gl = as_warp_2d(base_goal, "base_goal", 4, device=d).array
    B = st.shape[0]
    if gl.shape[0] != B:
        raise ValueError(f"base_goal: {gl.shape[0]} rows for {B} start rows")
    post = np.asarray(posture, np.float32)
    post = np.broadcast_to(post, (B, robot.model.nq)) if post.ndim == 1 else post
    if post.shape != (B, robot.model.nq):
        raise ValueError(f"posture: expected ({B}, {robot.model.nq}) or ({robot.model.nq},), got {post.shape}")
    if cfg.straight_first:
        st_np, gl_np = st.numpy(), gl.numpy()
        plan = lambda c, i, e: plan_base_path(st_np[i], gl_np[i], world, c, collision=collision,  # noqa: E731
                                              posture=post[i], env=e)
        return _straight_first(plan, cfg, env, B, collision)
    env_np = _env(env, B, collision)
    legged = robot.embodiment == "legged"
    m = robot.model
    adr = _base_adr(robot)
    # Unwrap the goal heading so the straight line turns the short way.
    s_np, g_np = st.numpy().astype(np.float64), gl.numpy().astype(np.float64)
    g_np[:, 2] = s_np[:, 2] + np.arctan2(np.sin(g_np[:, 2] - s_np[:, 2]), np.cos(g_np[:, 2] - s_np[:, 2]))
    gl = wp.array(g_np.astype(np.float32), dtype=float, device=d)
    post_w = wp.array(np.ascontiguousarray(post), dtype=float, device=d)
    adr_w = wp.array(adr, dtype=int, device=d)
    reach = _levers(collision, None)
    if cfg.max_step_m is not None:
        if not cfg.max_step_m > 0:
            raise ValueError(f"max_step_m={cfg.max_step_m}: must be > 0 (or None for fixed substeps)")
        move = (np.linalg.norm(g_np[:, :2] - s_np[:, :2], axis=1) + reach * np.abs(g_np[:, 2] - s_np[:, 2])).max()
        need = int(np.ceil(move / ((cfg.num_waypoints - 1) * cfg.max_step_m)))
        cfg = replace(cfg, substeps=max(cfg.substeps, need))

    smp = _Sampler(collision, B, 3, cfg, world, env_np)
    qrows = wp.zeros((smp.rows, m.nq), dtype=float, device=d)
    poses = wp.zeros((smp.rows, 4), dtype=float, device=d)
    route = _no_route(d)

    def make_rows(coeffs, s_of, q_out=qrows, p_out=poses):
        wp.launch(_k.base_paths, dim=(B, coeffs.shape[1], s_of.shape[1]), device=d,
                  inputs=[st, gl, coeffs, post_w, int(legged), adr_w, s_of, *route], outputs=[q_out, p_out])
        return q_out

    def endpoint_rows(pose):
        q = wp.zeros((B, m.nq), dtype=float, device=d)
        p = wp.zeros((B, 4), dtype=float, device=d)
        zero = wp.zeros((B, 1, cfg.num_modes, 3), dtype=float, device=d)
        s0 = wp.array(np.full((B, 1), pose, np.float32), dtype=float, device=d)
        wp.launch(_k.base_paths, dim=(B, 1, 1), device=d,
                  inputs=[st, gl, zero, post_w, int(legged), adr_w, s0, *_no_route(d)], outputs=[q, p])
        return q

    def endpoint(pose):
        return _clearance(collision, endpoint_rows(pose), world, env_np, self_collision=False)

    start_clear, goal_clear = endpoint(0.0), endpoint(1.0)
    q_start = endpoint_rows(0.0)
    place = _rigid_placer(collision, q_start, env_np)
    if cfg.route:
        margin = cfg.route_margin_m
        if margin is None:
            chord = (1.3 * np.linalg.norm(g_np[:, :2] - s_np[:, :2], axis=1) + reach * np.abs(g_np[:, 2] - s_np[:, 2]))
            margin = np.maximum(cfg.margin_m + 0.5 * chord / (smp.T - 1) + 0.01, _ROUTE_MARGIN_MIN_M)
        route = base_routes(collision, st, gl, q_start, world, env_np, margin, cfg.route_retry_scales)
    sigma = np.array([cfg.noise_m, cfg.noise_m, cfg.noise_yaw_rad])
    yw = cfg.yaw_weight_m_per_rad ** 2
    mean, ok, dmin, score = smp.run(sigma, make_rows, lambda: poses, np.arange(3), np.array([1.0, 1.0, yw]),
                                    np.array([0.0, 0.0, reach]), False, place=place, moved_qadr=np.arange(4),
                                    moved_lever=np.array([0.0, 0.0, reach, 0.0]))
    reason = np.where(start_clear < cfg.margin_m, 1, np.where(goal_clear < cfg.margin_m, 2, np.where(ok, 0, 3)))
    T = smp.T  # every checked point: the follower walks the path that was certified
    best = wp.array(mean[:, None].astype(np.float32), dtype=float, device=d)
    q1 = wp.zeros((B * T, m.nq), dtype=float, device=d)
    p1 = wp.zeros((B * T, 4), dtype=float, device=d)
    grid = wp.array(np.tile(np.linspace(0.0, 1.0, T, dtype=np.float32), (B, 1)), dtype=float, device=d)
    make_rows(best, grid, q1, p1)
    if smp.sampling:  # the chosen path's clearance, exact (sampling saw it capped)
        dmin = _clearance(collision, q1, world, env_np, self_collision=False, T=T)
    return BasePathResult(waypoints=p1.numpy().reshape(B, T, 4), success=reason == 0,
                          min_distance=np.minimum(dmin, np.minimum(start_clear, goal_clear)),
                          cost=np.where(ok, score, np.inf), reason=reason.astype(np.int32))


@dataclass
class FollowerCfg:
    """Pure pursuit of base paths within the leg policy's trained command box."""

    lookahead_m: float = 0.3
    vx: tuple[float, float] = (-0.6, 1.0)
    vy_max: float = 0.4
    yaw_rate_max: float = 1.0
    kp_pos: float = 1.5  # 1/s: speed = kp * distance to the end, capped
    kp_yaw: float = 2.0
    tol_pos_m: float = 0.05
    tol_yaw_rad: float = 0.1
    # Outside the tolerances, at least this speed / turn rate toward the end (0: kp alone, which
    # slows to a crawl near the goal that a leg policy may not step for).
    min_speed_mps: float = 0.0
    min_yaw_rate: float = 0.0


class BasePathFollower:
    """Turns base paths (B, W, 4) [x, y, yaw, z] into [vx, vy, yaw_rate, z] commands each control
    step, closed loop on the measured base pose, with a per-env forward-only progress index."""

    def __init__(self, paths, cfg: FollowerCfg | None = None, device=None, num_waypoints=None):
        self.cfg = cfg or FollowerCfg()
        p = paths.waypoints if isinstance(paths, BasePathResult) else paths
        p = np.asarray(p, np.float32)
        if p.ndim != 3 or p.shape[2] != 4:
            raise ValueError(f"paths: expected (B, W, 4) [x, y, yaw, z], got {p.shape}")
        self.device = wp.get_device(device)
        B, W, _ = p.shape
        n = np.full(B, W, np.int32) if num_waypoints is None else np.asarray(num_waypoints, np.int32)
        if n.shape != (B,) or (n > W).any():
            raise ValueError(f"num_waypoints: expected ({B},) counts <= {W}")
        self.num_envs = B
        self.path = wp.array(p, dtype=float, device=self.device)
        self.n_wp = wp.array(n, dtype=int, device=self.device)
        self.progress = wp.zeros(B, dtype=int, device=self.device)
        self._cmd = wp.zeros((B, 4), dtype=float, device=self.device)
        self._done = wp.zeros(B, dtype=int, device=self.device)

    def set_paths(self, rows, paths):
        """New paths (n, W', 4) for the envs ``rows`` (n,), followed from their start; the other
        envs keep theirs (the path buffer grows to the longest)."""
        import torch

        rows = np.asarray(rows, np.int64)
        p = np.asarray(paths, np.float32)
        if p.ndim != 3 or p.shape[2] != 4 or p.shape[0] != len(rows):
            raise ValueError(f"paths: expected ({len(rows)}, W, 4) [x, y, yaw, z], got {p.shape}")
        if len(rows) == 0:
            return
        W = self.path.shape[1]
        if p.shape[1] > W:
            old = self.path.numpy()
            grown = np.concatenate([old, np.repeat(old[:, -1:], p.shape[1] - W, 1)], 1)
            self.path = wp.array(grown, dtype=float, device=self.device)
            W = p.shape[1]
        n = p.shape[1]
        if n < W:
            p = np.concatenate([p, np.repeat(p[:, -1:], W - n, 1)], 1)
        dev = wp.device_to_torch(self.device)
        r = torch.as_tensor(rows, device=dev)
        wp.to_torch(self.path)[r] = torch.as_tensor(p, device=dev)
        wp.to_torch(self.n_wp)[r] = n
        wp.to_torch(self.progress)[r] = 0

    def command(self, pose):
        """pose (B, 4) [x, y, yaw, z] measured -> (command (B, 4), done (B,)), the input's kind."""
        inc = as_warp_2d(pose, "pose", 4, device=self.device)
        if inc.array.shape[0] != self.num_envs:
            raise ValueError(f"pose: expected {self.num_envs} rows, got {inc.array.shape[0]}")
        c = self.cfg
        wp.launch(_k.follow_paths, dim=self.num_envs, device=self.device,
                  inputs=[self.path, self.n_wp, inc.array, float(c.lookahead_m), float(c.vx[0]), float(c.vx[1]),
                          float(c.vy_max), float(c.yaw_rate_max), float(c.kp_pos), float(c.kp_yaw),
                          float(c.tol_pos_m), float(c.tol_yaw_rad), float(c.min_speed_mps), float(c.min_yaw_rate)],
                  outputs=[self.progress, self._cmd, self._done])
        done = inc.out(self._done)
        done = done.astype(bool) if isinstance(done, np.ndarray) else done
        return inc.out(self._cmd), done
