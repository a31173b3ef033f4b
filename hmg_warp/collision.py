"""Batched sphere collision queries for the robot: self, object spheres, boxes, planes, meshes.

    col = SphereCollision(robot, robot_spheres(robot), num_envs=E)
    world = World.make(num_envs=E, boxes=..., spheres=..., planes=World.floor(E))
    res = col.query(qpos, world, row_env=env_of_each_row, grad=True)
    res.min_distance, res.in_collision, res.cost, res.grad       # (B,), (B,), (B,), (B, nv)

Rows (configurations) map to environments through ``row_env`` (default: all env 0); each
environment has its own obstacles, its own sphere radii (shrink-in-collision edits them) and
its own held objects. Gradients are w.r.t. the dofs (qvel space, MuJoCo's convention, as
:func:`hmg_warp.kinematics.site_jacobians`). No Python loop over rows, spheres or obstacles.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import mujoco
import numpy as np
import trimesh
import warp as wp

from hmg_warp._arrays import as_warp_2d
from hmg_warp.kernels import collision as _k
from hmg_warp.kernels import collision_tiled as _kt
from hmg_warp.kinematics import Kinematics
from hmg_warp.spheres import RobotSpheres

__all__ = ["CollisionCfg", "World", "CollisionResult", "SphereSubset", "TrajectoryResult", "SphereCollision"]

_BIG = 1.0e9


@dataclass
class CollisionCfg:
    activation_m: float = 0.02  # cost is zero beyond this distance
    group_size: int = 8  # most spheres of one bounding group (the self-collision pruning)
    self_collision: bool = True
    mesh_max_dist_m: float = 1.0  # mesh queries farther than this report nothing
    held_slots: int = 32  # sphere slots per hand for held objects
    # Self-collision kernel: "groups" prunes sphere groups by their bounds (made for a small
    # self cap), "dense" walks each warp's 32 spheres through their partners together (one
    # broadcast load per partner; made for queries that want every distance), "pairs" tests a
    # flat pair list, "auto" takes "dense" without a cap on a GPU and "groups" otherwise (H200,
    # bench/collision.py at fe8f3f8, query with FK: dense 1.274 ms vs groups 1.420 uncapped,
    # groups 0.848 under a 5 cm cap; on the CPU groups is faster: 4.9 vs 7.4 ms at 32 rows).
    self_kernel: str = "auto"
    pairs_per_thread: int = 32  # the "pairs" kernel's pairs per thread


_SELF_KERNELS = ("auto", "groups", "dense", "pairs")


def _f32(a, shape_tail, name, E):
    a = np.asarray(a, dtype=np.float32)
    if a.ndim == len(shape_tail) + 1:
        a = np.broadcast_to(a, (E,) + a.shape)
    if a.ndim != len(shape_tail) + 2 or a.shape[0] != E or tuple(a.shape[2:]) != shape_tail:
        tail = ", ".join(str(s) for s in shape_tail)
        raise ValueError(f"{name}: expected shape (num_envs={E}, N{', ' + tail if tail else ''}) "
                         f"or (N{', ' + tail if tail else ''}), got {a.shape}")
    return np.ascontiguousarray(a)


@dataclass
class World:
    """Obstacles of every environment, as Warp arrays (build with :meth:`World.make`)."""

    num_envs: int
    sphere_centers: wp.array
    sphere_radii: wp.array
    box_pos: wp.array
    box_quat: wp.array
    box_half: wp.array
    plane_normal: wp.array
    plane_offset: wp.array
    meshes: list = field(default_factory=list)  # (wp.Mesh, pos (E,) vec3, quat (E,) vec4)

    @staticmethod
    def floor(height_m: float = 0.0):
        """A horizontal floor plane: (normal, offset) for :meth:`make`'s ``planes``."""
        return (np.array([[0.0, 0.0, 1.0]]), np.array([height_m]))

    @classmethod
    def make(cls, num_envs: int = 1, spheres=None, boxes=None, planes=None, meshes=None, device=None):
        """Obstacles from numpy arrays; per-env arrays lead with num_envs, shared ones do not.

        spheres: (centers (.., N, 3), radii (.., N)) in the world frame.
        boxes: (pos (.., K, 3), quat wxyz (.., K, 4), half_extents (.., K, 3)).
        planes: (normal (.., P, 3), offset (.., P)): free space is normal . x > offset.
        meshes: list of (trimesh.Trimesh, pos (.., 3), quat (.., 4)); watertight meshes.
        """
        E = int(num_envs)
        if E < 1:
            raise ValueError(f"num_envs={num_envs}: must be >= 1")
        d = wp.get_device(device)
        if spheres is None:
            spheres = (np.zeros((1, 3)), np.zeros(1))
        if boxes is None:
            boxes = (np.zeros((1, 3)), np.tile([1.0, 0, 0, 0], (1, 1)), np.zeros((1, 3)))
        if planes is None:
            planes = (np.zeros((1, 3)), np.zeros(1))
        sc = _f32(spheres[0], (3,), "spheres[0] (centers)", E)
        sr = _f32(spheres[1], (), "spheres[1] (radii)", E)
        bp = _f32(boxes[0], (3,), "boxes[0] (pos)", E)
        bq = _f32(boxes[1], (4,), "boxes[1] (quat wxyz)", E)
        bh = _f32(boxes[2], (3,), "boxes[2] (half extents)", E)
        pn = _f32(planes[0], (3,), "planes[0] (normal)", E)
        po = _f32(planes[1], (), "planes[1] (offset)", E)
        if sc.shape[1] != sr.shape[1] or not (bp.shape[1] == bq.shape[1] == bh.shape[1]) \
                or pn.shape[1] != po.shape[1]:
            raise ValueError("spheres/boxes/planes: their arrays disagree on the number of obstacles")
        nrm = np.linalg.norm(pn, axis=-1, keepdims=True)
        pn = np.where(nrm > 0, pn / np.maximum(nrm, 1e-12), 0.0).astype(np.float32)
        ms = []
        for i, (mesh, pos, quat) in enumerate(meshes or []):
            if not isinstance(mesh, trimesh.Trimesh) or not mesh.is_watertight:
                raise ValueError(f"meshes[{i}]: expected a watertight trimesh.Trimesh (signed distance)")
            wm = wp.Mesh(points=wp.array(np.asarray(mesh.vertices, np.float32), dtype=wp.vec3, device=d),
                         indices=wp.array(np.asarray(mesh.faces, np.int32).reshape(-1), dtype=int, device=d))
            p = np.broadcast_to(np.asarray(pos, np.float32), (E, 3))
            q = np.broadcast_to(np.asarray(quat, np.float32), (E, 4))
            ms.append((wm, wp.array(np.ascontiguousarray(p), dtype=wp.vec3, device=d),
                       wp.array(np.ascontiguousarray(q), dtype=wp.vec4, device=d), mesh))
        return cls(E, wp.array(sc, dtype=wp.vec3, device=d), wp.array(sr, dtype=float, device=d),
                   wp.array(bp, dtype=wp.vec3, device=d), wp.array(bq, dtype=wp.vec4, device=d),
                   wp.array(bh, dtype=wp.vec3, device=d), wp.array(pn, dtype=wp.vec3, device=d),
                   wp.array(po, dtype=float, device=d), ms)


@dataclass
class CollisionResult:
    """Per configuration: min signed distance [m] (self and world), mask, cost, dof gradient."""

    min_distance: object
    in_collision: object
    cost: object
    min_self: object
    min_world: object
    grad: object = None


@dataclass
class SphereSubset:
    """The spheres a restricted query tests (:meth:`SphereCollision.moving`): self pairs as
    bitsets (per sphere: its partners and their groups), world-test indices without and with
    the held slots."""

    pair_bits: wp.array
    group_bits: wp.array
    robot_idx: wp.array
    all_idx: wp.array
    held_idx: wp.array  # the held-object slots among all_idx
    body_idx: wp.array  # the bodies that move (``launch(moving_only=True)`` recomputes these)
    body_start: wp.array  # per body, where its FK chain starts moving (Kinematics.partial)
    group_idx: wp.array  # the sphere groups on them
    thread_idx: wp.array  # the spheres whose pair_bits rows are not empty (a moving end of each pair)
    thread_groups: wp.array  # their groups
    pairs: wp.array  # (P, 2) the same pairs as a flat list (moving end first), for _k.self_pairs
    word_lo: wp.array  # per 32 of thread_idx: the first pair_bits word their rows set (_kt.self_dense)
    word_hi: wp.array  # one past the last
    num_pairs: int
    num_spheres: int


def root_body(model) -> int:
    """The robot's root body (the first below the world)."""
    return int(model.body_rootid[1]) if model.nbody > 1 else 0


@dataclass
class RigidSweep:
    """A posture moving rigidly with the root body (the base planner's candidates): a row's
    sphere centres are its root pose (the root's FK alone, in the launch's ``fk``) applied to
    its problem's centres in the root frame, never stored (:meth:`SphereCollision.rigid_sweep`)."""

    local: wp.array  # (P, S) vec3: centres in the root frame per problem
    groups: wp.array  # (P, G) vec4: group bounding spheres there (centre, radius; 0: none live)
    root: int
    rows_per_problem: int = 1


@dataclass
class TrajectoryResult:
    """Per waypoint (B, T') after interpolation, and per trajectory (B,)."""

    min_distance: object  # (B, T')
    cost: object  # (B, T')
    traj_min_distance: object  # (B,)
    in_collision: object  # (B,)


_CACHED_SHAPES = 4  # buffer sets SphereCollision.buffers keeps


class _Buffers:
    def __init__(self, B, S, G, nv, device, grad):
        d = device
        self.centers = wp.zeros((B, S), dtype=wp.vec3, device=d)
        self.group_centers = wp.zeros((B, G), dtype=wp.vec3, device=d)
        self.group_min = wp.zeros((B, G), dtype=float, device=d)  # world, with row caps only
        self.group_near = wp.zeros((B, G, -(-G // 32)), dtype=wp.uint32, device=d)
        self.min_self = wp.zeros(B, dtype=float, device=d)
        self.min_world = wp.zeros(B, dtype=float, device=d)
        self.min_all = wp.zeros(B, dtype=float, device=d)
        self.hit = wp.zeros(B, dtype=wp.int8, device=d)
        self.cost = wp.zeros(B, dtype=float, device=d)
        self.grad_c = wp.zeros((B, S), dtype=wp.vec3, device=d)
        self.sphere_min = wp.zeros((B, S), dtype=float, device=d)
        self.grad_q = wp.zeros((B, nv), dtype=float, device=d) if grad else None


def _words(bits: np.ndarray) -> np.ndarray:
    """(n, 32 w) bool -> (n, w) uint32: bit k of word w is column 32 w + k."""
    n = bits.shape[0]
    return (bits.reshape(n, -1, 32) * (np.uint64(1) << np.arange(32, dtype=np.uint64))).sum(-1).astype(np.uint32)


def _grouped(spheres: RobotSpheres, size: int) -> tuple[RobotSpheres, np.ndarray]:
    """The spheres reordered into groups: by body, each body's spheres halved along their
    widest axis until a run holds at most ``size``; returns the reordered set and the first
    index of every group."""
    if size < 1:
        raise ValueError(f"CollisionCfg.group_size={size}: must be >= 1")
    body, c = np.asarray(spheres.body), np.asarray(spheres.centers, np.float64)
    order, starts = [], []

    def split(idx):
        if len(idx) <= size:
            starts.append(len(order))
            order.extend(idx.tolist())
            return
        p = c[idx]
        axis = int(np.argmax(p.max(0) - p.min(0)))
        idx = idx[np.argsort(p[:, axis], kind="stable")]
        split(idx[:len(idx) // 2])
        split(idx[len(idx) // 2:])

    for b in np.unique(body):
        split(np.nonzero(body == b)[0])
    perm = np.array(order, np.int64)
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    pairs = np.sort(inv[np.asarray(spheres.pairs, np.int64)], axis=1) if len(spheres.pairs) else spheres.pairs
    out = replace(spheres, body=body[perm], centers=np.asarray(spheres.centers)[perm],
                  radii=np.asarray(spheres.radii)[perm], pairs=pairs)
    return out, np.array(starts, np.int64)


class SphereCollision:
    """Sphere collision model of one robot on one Warp device, with per-env state."""

    def __init__(self, robot, spheres: RobotSpheres, cfg: CollisionCfg | None = None, device=None,
                 num_envs: int = 1):
        self.cfg = cfg or CollisionCfg()
        if self.cfg.self_kernel not in _SELF_KERNELS or int(self.cfg.pairs_per_thread) < 1:
            raise ValueError(f"CollisionCfg: self_kernel={self.cfg.self_kernel!r} must be one of {_SELF_KERNELS} "
                             f"and pairs_per_thread={self.cfg.pairs_per_thread} at least 1")
        self.robot = robot
        self.model = robot.model if hasattr(robot, "model") else robot
        self.device = wp.get_device(device)
        self.kin = Kinematics(self.model, self.device)
        self.num_envs = int(num_envs)
        m, d, E = self.model, self.device, self.num_envs
        # Sphere groups (the self-collision kernels skip a group whose bound is too far to
        # matter): each body's spheres split into spatially compact runs of at most
        # cfg.group_size, so the spheres are reordered (by body, then by run; self.spheres is
        # the reordered set and every index here refers to it).
        spheres, starts = _grouped(spheres, int(self.cfg.group_size))
        self.spheres = spheres
        S0 = len(spheres)
        K = int(self.cfg.held_slots)
        hands = [self._hand_body(s) for s in ("left", "right")]
        self.held_range = {"left": (S0, S0 + K), "right": (S0 + K, S0 + 2 * K)}
        self.hand_body = dict(zip(("left", "right"), hands))
        body = np.concatenate([spheres.body, np.full(K, hands[0]), np.full(K, hands[1])]).astype(np.int32)
        self.S = len(body)
        self.sphere_body_np = body
        local = np.zeros((E, self.S, 3), np.float32)
        local[:, :S0] = spheres.centers
        radii = np.zeros((E, self.S), np.float32)
        radii[:, :S0] = spheres.radii
        self.sphere_body = wp.array(body, dtype=int, device=d)
        self.sphere_local = wp.array(local, dtype=wp.vec3, device=d)
        self.radii = wp.array(radii, dtype=float, device=d)
        self._radii_saved = None

        # Self-collision: the fitted pair list as one bitset row per sphere (bit j of row i,
        # i < j), and for held-object slots a per-hand exclusion of the holding hand's chain.
        self._pairs = (spheres.pairs[:, 0], spheres.pairs[:, 1])  # i < j (_grouped sorts them)
        self.num_robot = S0
        b0 = np.asarray(spheres.body)
        self.group_start_np = np.r_[starts, S0].astype(np.int32)
        self.group_of = np.repeat(np.arange(len(starts)), np.diff(self.group_start_np))
        g_local, g_radius = [], []
        for a, z in zip(self.group_start_np[:-1], self.group_start_np[1:]):
            c, r = np.asarray(spheres.centers[a:z], np.float64), np.asarray(spheres.radii[a:z], np.float64)
            mid = 0.5 * (c.min(0) + c.max(0))
            g_local.append(mid)
            g_radius.append((np.linalg.norm(c - mid, axis=1) + r).max() * (1 + 1e-5) + 1e-6)
        self.num_groups = len(starts)
        self._group_body_np = b0[starts].astype(np.int32)
        self.group_body = wp.array(self._group_body_np, dtype=int, device=d)
        self.group_local = wp.array(np.array(g_local, np.float32), dtype=wp.vec3, device=d)
        self.group_radius = wp.array(np.array(g_radius, np.float32), dtype=float, device=d)
        self.group_start = wp.array(self.group_start_np, dtype=int, device=d)
        self.group_of_w = wp.array(self.group_of.astype(np.int32), dtype=int, device=d)
        self._all = self._subset(np.ones(self.S, bool), np.ones(self.model.nbody, bool))
        self._no_caps = wp.empty(0, dtype=float, device=d)
        self._no_groups_of = wp.empty(0, dtype=int, device=d)
        self._no_local = wp.empty((0, 0), dtype=wp.vec3, device=d)
        self._no_groups = wp.empty((0, 0), dtype=wp.vec4, device=d)
        self._moving: dict = {}
        slot_side = np.full(self.S, -1, np.int32)
        slot_side[S0:S0 + K] = 0
        slot_side[S0 + K:] = 1
        excl = np.zeros((2, self.S), np.int32)
        for k, side in enumerate(("left", "right")):
            chain = self._hand_chain(self.hand_body[side])
            excl[k, :S0] = np.isin(spheres.body, list(chain))
        self.slot_side = wp.array(slot_side, dtype=int, device=d)
        self.side_exclude = wp.array(excl, dtype=int, device=d)
        self.both_hands = wp.zeros((E, 2), dtype=int, device=d)
        self.held_active = False  # held_self_collision runs only while something is held

        mask = np.zeros((m.nbody, m.nv), dtype=np.int32)
        for b in range(m.nbody):
            chain, x = set(), b
            while x > 0:
                chain.add(x)
                x = m.body_parentid[x]
            mask[b] = [m.dof_bodyid[k] in chain for k in range(m.nv)]
        self._body_dof_mask = mask.astype(bool)  # (nbody, nv): the dof moves the body
        self.body_dof_mask = wp.array(mask, dtype=int, device=d)
        free, ball = int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)
        qadr = [int(m.jnt_qposadr[j]) + (3 if int(m.jnt_type[j]) == free else 0)
                for j in range(m.njnt) if int(m.jnt_type[j]) in (free, ball)]
        self.quat_adr = wp.array(np.array(qadr or [0], np.int32), dtype=int, device=d)
        self._nquat = len(qadr)
        self._bufs: dict = {}

    # -- helpers --------------------------------------------------------------------------
    def _subset(self, moves: np.ndarray, bodies: np.ndarray) -> "SphereSubset":
        """moves (S,) spheres, bodies (nbody,) bodies that move."""
        S0, d = self.num_robot, self.device
        lo_i, hi_i = self._pairs
        keep = moves[lo_i] | moves[hi_i]
        # Each kept pair lives in the row of a moving end (the lower index where both move), so
        # only moving spheres run threads.
        a = np.where(moves[lo_i], lo_i, hi_i)[keep]
        z = np.where(moves[lo_i], hi_i, lo_i)[keep]
        check = np.zeros((S0, max(1, -(-S0 // 32)) * 32), dtype=bool)
        check[a, z] = True
        groups = np.zeros((S0, -(-self.num_groups // 32) * 32), dtype=bool)
        groups[a, self.group_of[z]] = True
        threads = np.unique(a).astype(np.int32)
        words = check[threads].reshape(len(threads), -1, 32).any(-1)  # (n, W): the row sets a bit there
        chunks = np.pad(words, ((0, -len(threads) % 32), (0, 0))).reshape(-1, 32, words.shape[1]).any(1)
        lo = np.where(chunks.any(1), chunks.argmax(1), 0).astype(np.int32)
        hi = np.where(chunks.any(1), words.shape[1] - chunks[:, ::-1].argmax(1), 0).astype(np.int32)
        flat = np.stack([a, z], axis=1).astype(np.int32)
        flat = flat[np.lexsort((flat[:, 1], flat[:, 0]))] if len(flat) else np.zeros((1, 2), np.int32)
        body_idx, body_start = self.kin.partial(bodies)
        idx = np.nonzero(moves)[0].astype(np.int32)
        return SphereSubset(pair_bits=wp.array(_words(check), dtype=wp.uint32, device=d),
                            group_bits=wp.array(_words(groups), dtype=wp.uint32, device=d),
                            robot_idx=wp.array(idx[idx < S0], dtype=int, device=d),
                            all_idx=wp.array(idx, dtype=int, device=d),
                            held_idx=wp.array(idx[idx >= S0], dtype=int, device=d),
                            body_idx=body_idx, body_start=body_start,
                            group_idx=wp.array(np.nonzero(bodies[self._group_body_np])[0].astype(np.int32),
                                               dtype=int, device=d),
                            thread_idx=wp.array(threads, dtype=int, device=d),
                            thread_groups=wp.array(np.unique(self.group_of[threads]).astype(np.int32), dtype=int,
                                                   device=d), pairs=wp.array(flat, dtype=int, device=d),
                            word_lo=wp.array(lo, dtype=int, device=d), word_hi=wp.array(hi, dtype=int, device=d),
                            num_pairs=int(keep.sum()),
                            num_spheres=int(moves[:S0].sum()))

    def rigid_sweep(self, qpos: wp.array, row_env: wp.array) -> RigidSweep:
        """The sphere centres and group bounds of the (P, nq) configurations ``qpos`` in their
        root body's frame, for launches that move each of these postures rigidly
        (``launch(rigid=replace(sweep, rows_per_problem=n))``, row r is problem r // n)."""
        d, P = self.device, qpos.shape[0]
        root = root_body(self.model)
        fk, buf = self.kin.buffers(P), self.buffers(P, grad=False)
        self.launch(qpos, None, row_env, buf, fk=fk, self_collision=False)  # FK + sphere centres
        local = wp.zeros((P, self.S), dtype=wp.vec3, device=d)
        wp.launch(_k.to_root_frame, dim=(P, self.S), device=d, inputs=[fk.body_pos, fk.body_quat, root, buf.centers],
                  outputs=[local])
        groups = wp.zeros((P, self.num_groups), dtype=wp.vec4, device=d)
        wp.launch(_k.local_group_bounds, dim=(P, self.num_groups), device=d,
                  inputs=[local, self.radii, row_env, self.group_start], outputs=[groups])
        return RigidSweep(local=local, groups=groups, root=root)

    def sweep_inputs(self, rigid: RigidSweep | None, fk=None) -> list:
        """A rigid sweep's kernel inputs (local, body_pos, body_quat, root, rows per problem)
        with ``fk`` holding the rows' root FK; empty arrays (centres read from the buffer)
        without one."""
        if rigid is None:
            return [self._no_local, self._no_local, self._no_groups, 0, 1]
        return [rigid.local, fk.body_pos, fk.body_quat, rigid.root, rigid.rows_per_problem]

    def moving(self, qadr) -> "SphereSubset":
        """The spheres that move when only the joints at qpos addresses ``qadr`` move (those on
        bodies below them, held slots of a hand below them), with the self pairs that have a
        moving end. A query restricted to it (``launch(..., subset=)``) reports the moving
        part's distances only: the rest is where it was, so check it once at the start."""
        key = tuple(sorted(int(a) for a in np.atleast_1d(qadr)))
        if key not in self._moving:
            m = self.model
            dofs = [int(m.jnt_dofadr[np.nonzero(m.jnt_qposadr <= a)[0][-1]]) for a in key]
            below = self._body_dof_mask[:, dofs].any(axis=1)  # (nbody,) moved by one of them
            self._moving[key] = self._subset(below[self.sphere_body_np], below)
        return self._moving[key]

    def _hand_body(self, side: str) -> int:
        m = self.model
        return int(m.site_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{side}_hand")])

    def _hand_chain(self, hand: int) -> set:
        """The hand body, the two wrist links above it (up to the forearm, which a box squeezed
        between the palms lies against) and its descendants (fingers)."""
        m = self.model
        wrist = int(m.body_parentid[hand])
        chain = {hand, wrist, int(m.body_parentid[wrist])}
        for b in range(m.nbody):
            x = b
            while x > 0:
                if x == hand:
                    chain.add(b)
                    break
                x = m.body_parentid[x]
        return chain

    def _row_env(self, row_env, B):
        if row_env is None:
            return wp.zeros(B, dtype=int, device=self.device)
        if isinstance(row_env, wp.array):
            a = row_env
        else:
            a = np.asarray(row_env)
            if a.shape != (B,) or not np.issubdtype(a.dtype, np.integer):
                raise ValueError(f"row_env: expected ({B},) integer env indices, got {a.shape} {a.dtype}")
            if a.size and (a.min() < 0 or a.max() >= self.num_envs):
                raise ValueError(f"row_env: indices must lie in [0, num_envs={self.num_envs})")
            a = wp.array(a.astype(np.int32), dtype=int, device=self.device)
        return a

    def _check_world(self, world):
        if world is not None and world.num_envs != self.num_envs:
            raise ValueError(f"world: built for num_envs={world.num_envs}, this checker has {self.num_envs}")

    def buffers(self, B: int, grad: bool) -> _Buffers:
        # The last few shapes stay cached, the least recently used goes: callers that keep a
        # buffer (the IK's workspaces, a planner's layout) hold their own reference. Unbounded,
        # the planners' varying row counts (up to 8 KB a row, a million rows) kept every size
        # they ever used: drill_lift_obstacle at 4096 envs ran an H200 out of its 139 GiB.
        key = (B, grad)
        buf = self._bufs.pop(key, None)
        if buf is None:
            buf = _Buffers(B, self.S, self.num_groups, self.model.nv, self.device, grad)
        self._bufs[key] = buf  # (re)inserted last: the dict's order is the recency
        while len(self._bufs) > _CACHED_SHAPES:
            self._bufs.pop(next(iter(self._bufs)))
        return buf

    # -- the hot path (Warp arrays in, Warp arrays out; graph-capturable) ---------------------
    def launch(self, qpos: wp.array, world: World | None, row_env: wp.array, buf: _Buffers, fk=None,
               fk_done: bool = False, activation_m: float | None = None, self_collision: bool | None = None,
               subset: SphereSubset | None = None, self_cap_m: float | None = None, moving_only: bool = False,
               rigid: RigidSweep | None = None, world_cap_m: float | None = None, row_on: wp.array | None = None,
               world_cap_rows: wp.array | None = None):
        """All queries for (B, nq) float32 ``qpos`` into ``buf`` (no host sync, no checks).
        ``fk_done``: ``fk`` already holds this qpos's FK (the IK computed it);
        ``activation_m`` overrides the cost's activation distance for this call, and
        ``self_collision`` the config's choice (a base path in a fixed posture needs none);
        ``subset`` (:meth:`moving`) tests only the spheres that move and their pairs;
        ``self_cap_m``: self-collision distances are resolved only below this (min_self reads
        min(true, self_cap_m)), so far sphere groups are skipped; at least ``activation_m``, so
        the cost is exact. ``world_cap_m`` does the same for world distances (``min_world``
        and the per-sphere minima; the IK, which needs nothing farther than its activation).
        ``moving_only``: ``fk`` and ``buf`` hold an earlier launch of these rows whose
        configurations differed only in the joints that move ``subset``, so only its bodies,
        spheres and groups are recomputed (the planners' later candidate chunks).
        ``rigid`` (:meth:`rigid_sweep`): the rows are one posture moved rigidly, ``fk`` holds
        their root's FK, and centres are placed where needed, not stored in ``buf.centers``
        (but where held-object slots or meshes need them; the base planner's candidates): no
        self-collision (a fixed posture's is checked once), world distances only.
        ``row_on`` (B,) int: only the rows marked non-zero are computed, the others keep every
        result of their last launch (the IK's rows of solved problems).
        ``world_cap_rows`` (B,) float: a world cap per row (each at least ``activation_m``)
        under which every sphere's world minimum is resolved, as the planners' segment test
        needs. Without caps every sphere's minimum is exact; under ``world_cap_m`` it is exact
        only below the activation distance (``min_world`` and the cost always are), which lets a
        sphere group skip every obstacle farther than the group's nearest. With
        ``world_cap_rows``, ``buf.group_min`` holds each robot group's world minimum (at most
        the cap) and a sphere's is min(``buf.sphere_min``, cap) where its group's is below the
        cap, the cap elsewhere (:meth:`sphere_world_minima`): a group that
        never comes within the cap writes no sphere minimum (nothing is filled unless held slots
        or meshes take part)."""
        d, B, S = self.device, qpos.shape[0], self.S
        masked = row_on is not None
        on = self.kin.every_row if row_on is None else row_on
        sub = subset or self._all
        eta = float(self.cfg.activation_m if activation_m is None else activation_m)
        cap = _BIG if self_cap_m is None else float(self_cap_m)
        wcap = _BIG if world_cap_m is None else float(world_cap_m)
        for name, v, c in (("self_cap_m", self_cap_m, cap), ("world_cap_m", world_cap_m, wcap)):
            if c < eta:
                raise ValueError(f"{name}={v}: must be >= the activation distance {eta} (the cost needs it)")
        g = int(buf.grad_q is not None)
        if world_cap_rows is not None and (world_cap_rows.shape != (B,) or world_cap_m is not None):
            raise ValueError(f"world_cap_rows: expected ({B},) caps and no world_cap_m, got {world_cap_rows.shape}")
        if moving_only and (subset is None or fk is None):
            raise ValueError("moving_only: needs the subset and the fk buffers of the earlier launch")
        part = sub if moving_only else self._all
        run_self = self.cfg.self_collision if self_collision is None else self_collision
        if rigid is not None and (run_self or g or fk is None):
            raise ValueError("rigid: only for world distances (self_collision=False, no gradient), with the root's "
                             "FK in fk")
        if rigid is None:
            fk = fk or self.kin.buffers(B)
            if not fk_done:
                self.kin.launch_fk(qpos, fk, bodies=part.body_idx, start=part.body_start, sites=False,
                                   row_on=row_on)
            wp.launch(_k.spheres_to_world, dim=(B, part.all_idx.shape[0]), device=d,
                      inputs=[self.sphere_body, self.sphere_local, row_env, fk.body_pos, fk.body_quat,
                              part.all_idx, on], outputs=[buf.centers])
        caps = self._no_caps if world_cap_rows is None else world_cap_rows
        # Per-sphere minima are read only without per-row caps or where held slots or meshes
        # write them (sphere_world_minima); with caps, the groups' minima say which to read.
        per_sphere = bool(world_cap_rows is None or self.held_active or (world is not None and world.meshes))
        if masked:
            wp.launch(_k.reset_rows, dim=(B, max(S, self.model.nv) if per_sphere or g else 1), device=d,
                      inputs=[cap, wcap, caps, g, int(per_sphere), on],
                      outputs=[buf.min_self, buf.min_world, buf.cost, buf.grad_c, buf.sphere_min,
                               buf.grad_q if g else buf.sphere_min])
        else:
            buf.min_self.fill_(cap)
            buf.min_world.fill_(wcap)
            buf.cost.zero_()
            if g:
                buf.grad_c.zero_()
            if per_sphere:
                buf.sphere_min.fill_(wcap)
        if run_self:
            wp.launch(_k.group_bounds, dim=(B, part.group_idx.shape[0]), device=d,
                      inputs=[self.group_body, self.group_local, fk.body_pos, fk.body_quat, part.group_idx, on],
                      outputs=[buf.group_centers])
            near = int(cap < _BIG)  # group pairs farther than the cap (and eta) are skipped whole
            kind = self.cfg.self_kernel
            if kind == "dense" or (kind == "auto" and not near and self.device.is_cuda):
                if sub.num_pairs:
                    n = sub.thread_idx.shape[0]
                    _kt.launch_rows(_kt.self_dense, B, n, device=d,
                                    inputs=[sub.pair_bits, sub.thread_idx, sub.word_lo, sub.word_hi, eta, cap, g,
                                            buf.centers, self.radii, row_env, on],
                                    outputs=[buf.min_self, buf.cost, buf.grad_c])
            elif kind == "pairs":
                if sub.num_pairs:
                    n = self.cfg.pairs_per_thread
                    wp.launch(_k.self_pairs, dim=(B, -(-sub.num_pairs // n)), device=d,
                              inputs=[sub.pairs, n, eta, g, buf.centers, self.radii, row_env, on],
                              outputs=[buf.min_self, buf.cost, buf.grad_c])
            else:
                if near:
                    wp.launch(_k.group_near, dim=(B, sub.thread_groups.shape[0]), device=d,
                              inputs=[sub.thread_groups, self.group_radius, max(cap, eta), buf.group_centers, on],
                              outputs=[buf.group_near])
                wp.launch(_k.self_collision, dim=(B, sub.thread_idx.shape[0]), device=d,
                          inputs=[sub.pair_bits, sub.group_bits, self.group_start, self.group_radius,
                                  self.group_of_w, sub.thread_idx, near, eta, cap, g, buf.centers, buf.group_centers,
                                  buf.group_near, self.radii, row_env, on],
                          outputs=[buf.min_self, buf.cost, buf.grad_c])
            if self.held_active:
                wp.launch(_k.held_self_collision, dim=(B, S - self.num_robot), device=d,
                          inputs=[self.slot_side, self.side_exclude, self.both_hands, self.group_start,
                                  self.group_radius, self.num_robot, eta, cap, g, buf.centers, buf.group_centers,
                                  self.radii, row_env, on], outputs=[buf.min_self, buf.cost, buf.grad_c])
        if world is not None:
            outs = [buf.min_world, buf.cost, buf.grad_c, buf.sphere_min]
            scene = [world.sphere_centers, world.sphere_radii, world.box_pos, world.box_quat, world.box_half,
                     world.plane_normal, world.plane_offset, eta, wcap]
            idx = sub.all_idx if self.held_active else sub.robot_idx
            # Every distance wanted (no cap to prune against): one thread per sphere, held slots
            # included, fills the GPU, where one per group left it 8x fewer threads, each walking
            # its group (H100, bench/collision.py's world part with FK: 0.47 ms per sphere before
            # cb08b4f, 0.91 ms by group at 037ebc3).
            per_sphere_world = rigid is None and world_cap_rows is None and wcap >= _BIG
            held = not per_sphere_world and self.held_active and sub.held_idx.shape[0] > 0
            if per_sphere_world:
                _kt.launch_rows(_kt.spheres_vs_world, B, idx.shape[0], device=d,
                                inputs=[buf.centers, self.radii, row_env, *scene, g, idx, on], outputs=outs)
            else:
                local, *pose = self.sweep_inputs(rigid, fk)
                groups = self._no_groups if rigid is None else rigid.groups
                wp.launch(_k.groups_vs_world, dim=(B, sub.group_idx.shape[0]), device=d,
                          inputs=[self.group_start, sub.group_idx, buf.centers, self.radii, row_env, *scene, caps,
                                  int(world_cap_rows is not None), g, on, local, groups, *pose],
                          outputs=outs + [buf.group_min])
            # Held-object slots (no groups) only take part while something is held; they and
            # the meshes read stored centres (a rigid sweep stores theirs first).
            if rigid is not None and (held or world.meshes):
                need = idx if world.meshes else sub.held_idx
                wp.launch(_k.place_rigid, dim=(B, need.shape[0]), device=d,
                          inputs=[*self.sweep_inputs(rigid, fk), need], outputs=[buf.centers])
            if held:
                _kt.launch_rows(_kt.spheres_vs_world, B, sub.held_idx.shape[0], device=d,
                                inputs=[buf.centers, self.radii, row_env, *scene, g, sub.held_idx, on], outputs=outs)
            group_of = self.group_of_w if world_cap_rows is not None else self._no_groups_of
            for wm, pos, quat, _ in world.meshes:
                wp.launch(_k.spheres_vs_mesh, dim=(B, idx.shape[0]), device=d,
                          inputs=[wm.id, buf.centers, self.radii, row_env, pos, quat,
                                  min(float(self.cfg.mesh_max_dist_m), wcap), eta, g, idx, on],
                          outputs=outs + [group_of, buf.group_min])
        wp.launch(_k.combine_min, dim=B, device=d, inputs=[buf.min_self, buf.min_world, on],
                  outputs=[buf.min_all, buf.hit])
        if buf.grad_q is not None:
            if not masked:
                buf.grad_q.zero_()
            wp.launch(_k.sphere_grad_to_dofs, dim=(B, S), device=d,
                      inputs=[self.sphere_body, self.body_dof_mask, self.kin._dof_rot, buf.centers, buf.grad_c,
                              fk.dof_axis, fk.dof_anchor, on], outputs=[buf.grad_q])
        return fk

    def sphere_world_minima(self, buf: _Buffers, world_cap_rows: wp.array | None = None) -> np.ndarray:
        """(B, S) every sphere's world minimum as a launch left it in ``buf`` (host copy):
        ``buf.sphere_min``, or, for a launch with ``world_cap_rows``, the robot spheres' values
        where their group came within the cap and the cap elsewhere."""
        sm = buf.sphere_min.numpy()
        if world_cap_rows is None:
            return sm
        c = world_cap_rows.numpy()[:, None]
        out = np.minimum(sm, c)
        S0 = self.num_robot
        near = buf.group_min.numpy()[:, self.group_of] < c
        out[:, :S0] = np.where(near, out[:, :S0], c)
        return out

    # -- checked interface --------------------------------------------------------------------
    def query(self, qpos, world: World | None = None, row_env=None, grad: bool = False,
              subset: SphereSubset | None = None, self_cap_m: float | None = None,
              world_cap_m: float | None = None) -> CollisionResult:
        """Collision of (B, nq) configurations; results come back as the input's kind.
        ``subset`` (:meth:`moving`): only those spheres and their pairs; ``self_cap_m``,
        ``world_cap_m``: distances resolved only below them (larger ones read as the cap; see
        :meth:`launch`)."""
        self._check_world(world)
        inc = as_warp_2d(qpos, "qpos", self.model.nq, device=self.device)
        B = inc.array.shape[0]
        buf = _Buffers(B, self.S, self.num_groups, self.model.nv, self.device, grad)
        self.launch(inc.array, world, self._row_env(row_env, B), buf, subset=subset, self_cap_m=self_cap_m,
                    world_cap_m=world_cap_m)
        o = inc.out
        hit = o(buf.hit)
        hit = hit.astype(bool) if isinstance(hit, np.ndarray) else (hit.bool() if hasattr(hit, "bool") else hit)
        return CollisionResult(o(buf.min_all), hit, o(buf.cost), o(buf.min_self), o(buf.min_world),
                               o(buf.grad_q) if grad else None)

    def query_trajectory(self, traj, world: World | None = None, row_env=None, substeps: int = 1) -> TrajectoryResult:
        """Collision along (B, T, nq) trajectories, with ``substeps`` interpolated points per
        segment so thin obstacles between waypoints are not skipped."""
        self._check_world(world)
        if substeps < 1:
            raise ValueError(f"substeps={substeps}: must be >= 1")
        kind = "numpy"
        if isinstance(traj, wp.array):
            kind, t = "warp", traj
        elif type(traj).__module__.startswith("torch"):
            kind, t = "torch", wp.from_torch(traj.detach().float().contiguous())
        else:
            a = np.asarray(traj, np.float32)
            if a.ndim != 3 or a.shape[2] != self.model.nq:
                raise ValueError(f"traj: expected shape (B, T, {self.model.nq}), got {a.shape}")
            t = wp.array(a, dtype=float, device=self.device)
        if t.ndim != 3 or t.shape[2] != self.model.nq:
            raise ValueError(f"traj: expected shape (B, T, {self.model.nq}), got {tuple(t.shape)}")
        B, T, nq = t.shape
        Tn = (T - 1) * substeps + 1
        dense = wp.zeros((B, Tn, nq), dtype=float, device=self.device)
        wp.launch(_k.interpolate_waypoints, dim=(B, Tn, nq), device=self.device, inputs=[t, substeps],
                  outputs=[dense])
        if self._nquat:
            wp.launch(_k.renormalise_quats, dim=(B, Tn, self._nquat), device=self.device,
                      inputs=[self.quat_adr], outputs=[dense])
        flat = dense.reshape((B * Tn, nq))
        env = self._row_env(row_env, B)
        env_np = env.numpy()
        env_rows = wp.array(np.repeat(env_np, Tn).astype(np.int32), dtype=int, device=self.device)
        buf = _Buffers(B * Tn, self.S, self.num_groups, self.model.nv, self.device, False)
        self.launch(flat, world, env_rows, buf)
        dmin = buf.min_all.reshape((B, Tn))
        cost = buf.cost.reshape((B, Tn))
        dm = dmin.numpy()
        traj_min = dm.min(axis=1)
        out = {"numpy": lambda a: a.numpy() if isinstance(a, wp.array) else a,
               "warp": lambda a: a if isinstance(a, wp.array) else wp.array(a, device=self.device),
               "torch": lambda a: wp.to_torch(a) if isinstance(a, wp.array) else
               wp.to_torch(wp.array(a, device=self.device))}[kind]
        return TrajectoryResult(out(dmin), out(cost), out(traj_min.astype(np.float32)),
                                out((traj_min < 0).astype(np.int8)) if kind != "numpy" else traj_min < 0)

    # -- shrink in collision, held objects -------------------------------------------------------
    def sphere_bodies(self, body_names) -> np.ndarray:
        """(S,) int mask of the spheres on the named bodies (held slots of a hand included)."""
        m = self.model
        ids = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in body_names}
        if -1 in ids:
            raise ValueError(f"body_names: unknown body in {list(body_names)}")
        return np.isin(self.sphere_body_np, list(ids)).astype(np.int32)

    def shrink_in_collision(self, qpos_env, world: World, allowed_bodies, margin_m: float = 1e-3):
        """Shrink, per environment, the spheres of ``allowed_bodies`` that penetrate the world at
        that environment's current state ``qpos_env`` (num_envs, nq), until they clear it.

        Call :meth:`restore_radii` afterwards (or use the returned context manager).
        """
        self._check_world(world)
        inc = as_warp_2d(qpos_env, "qpos_env", self.model.nq, device=self.device)
        if inc.array.shape[0] != self.num_envs:
            raise ValueError(f"qpos_env: expected one row per environment ({self.num_envs}), "
                             f"got {inc.array.shape[0]}")
        if self._radii_saved is None:
            self._radii_saved = wp.clone(self.radii)
        allowed = wp.array(self.sphere_bodies(allowed_bodies), dtype=int, device=self.device)
        env = wp.array(np.arange(self.num_envs, dtype=np.int32), dtype=int, device=self.device)
        buf = _Buffers(self.num_envs, self.S, self.num_groups, self.model.nv, self.device, False)
        self.launch(inc.array, world, env, buf)
        wp.launch(_k.shrink_radii, dim=(self.num_envs, self.S), device=self.device,
                  inputs=[allowed, float(margin_m), buf.sphere_min], outputs=[self.radii])
        return _Restore(self)

    def restore_radii(self):
        if self._radii_saved is not None:
            wp.copy(self.radii, self._radii_saved)
            self._radii_saved = None

    def attach(self, side: str, envs, centers_obj, radii_obj, T_hand_obj, both_hands=False):
        """Attach a held object's spheres to a hand in ``envs``.

        centers_obj (N, 3) / radii_obj (N,): the object's sphere model in its own frame (fit once,
        cached: :func:`hmg_warp.spheres.fit_cached`); T_hand_obj (len(envs), 4, 4) or (4, 4): the
        object's pose in the hand body frame at grasp time. ``both_hands`` (bool, or one per env of
        ``envs``): the object is carried in both hands (a box squeezed between the palms); attach
        it to one of them, and the other hand's chain does not collide with it either.
        """
        if side not in self.held_range:
            raise ValueError(f"side={side!r}: expected 'left' or 'right'")
        lo, hi = self.held_range[side]
        c = np.asarray(centers_obj, np.float32).reshape(-1, 3)
        r = np.asarray(radii_obj, np.float32).reshape(-1)
        if len(c) != len(r) or len(c) > hi - lo:
            raise ValueError(f"centers_obj/radii_obj: {len(c)} spheres for {hi - lo} held slots "
                             "(raise CollisionCfg.held_slots or fit fewer)")
        envs = np.atleast_1d(np.asarray(envs, np.int64))
        T = np.broadcast_to(np.asarray(T_hand_obj, np.float64), (len(envs), 4, 4))
        local = self.sphere_local.numpy()
        radii = self.radii.numpy()
        local[envs, lo:hi] = 0.0
        radii[envs, lo:hi] = 0.0
        local[envs, lo:lo + len(c)] = (np.einsum("eij,nj->eni", T[:, :3, :3], c) + T[:, None, :3, 3])
        radii[envs, lo:lo + len(c)] = r
        self.sphere_local.assign(local)
        self.radii.assign(radii)
        both = self.both_hands.numpy()
        both[envs, 0 if side == "left" else 1] = np.broadcast_to(np.asarray(both_hands, np.int32), len(envs))
        self.both_hands.assign(both)
        self.held_active = True  # a captured graph of launch() must be recaptured now
        if self._radii_saved is not None:  # keep a restore point consistent with the new object
            saved = self._radii_saved.numpy()
            saved[envs, lo:hi] = radii[envs, lo:hi]
            self._radii_saved.assign(saved)

    def detach(self, side: str, envs):
        lo, hi = self.held_range[side]
        envs = np.atleast_1d(np.asarray(envs, np.int64))
        radii = self.radii.numpy()
        radii[envs, lo:hi] = 0.0
        self.radii.assign(radii)
        both = self.both_hands.numpy()
        both[envs, 0 if side == "left" else 1] = 0
        self.both_hands.assign(both)
        self.held_active = bool((radii[:, self.num_robot:] > 0).any())


class _Restore:
    def __init__(self, col):
        self.col = col

    def __enter__(self):
        return self.col

    def __exit__(self, *exc):
        self.col.restore_radii()
