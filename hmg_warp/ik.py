"""Batched whole-body IK with the HumanoidMimicGen joint-group preference.

    ik = WholeBodyIK(robot, IKCfg())
    res = ik.solve(q0, {"left_hand": poses_l, "right_hand": (poses_r, mask_r)})
    q = res.q[res.success]

Variables: waist, both arms and the locomotion group (base x, y, yaw and pelvis height z;
roll and pitch held at q0's). For the legged G1 the leg joints follow a precomputed
height -> leg-joint table (feet flat on the floor), so the configuration that is checked is
the one the leg policy will stand in. Problems run the stages [arms], [arms + waist],
[arms + locomotion], [all] in turn and stop at the first stage where a seed succeeds; seeds are
q0 and random perturbations of the stage's free variables. Each iteration is a
Levenberg-Marquardt step (analytic site Jacobians, per-row damping, accept/reject, variables
held at a limit they are pushed against) in Warp kernels, up to ``IKCfg.iterations``: a row
stops when it has converged or stalled. There is no Python loop over problems or seeds.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import mujoco
import numpy as np
import warp as wp

from hmg_warp._arrays import _is_torch, as_warp_2d
from hmg_warp.kernels import ik as _k
from hmg_warp.kinematics import Kinematics
from hmg_warp.robot import G1, STAND_HEIGHT_M

__all__ = ["IKCfg", "IKResult", "WholeBodyIK", "leg_height_table", "STAGES"]

STAGES = (("arms",), ("arms", "waist"), ("arms", "locomotion"), ("arms", "waist", "locomotion"))
_LEG_TABLE_JOINTS = ("hip_pitch", "knee", "ankle_pitch")


@dataclass
class IKCfg:
    num_seeds: int = 8
    iterations: int = 30  # LM iterations per stage (at most: rows stop on their own)
    pos_tol_m: float = 2e-3
    rot_tol_rad: float = 0.02
    # A row stops iterating once an accepted point is within stop_fraction of both tolerances
    # (and collision-free with a world), or once its LM step is shorter than stop_step (a
    # stationary point, or the damping at its cap); the other rows go on.
    stop_fraction: float = 0.1
    stop_step: float = 1e-5
    rot_weight: float = 0.1  # cost weight of 1 rad^2 relative to 1 m^2
    lambda0: float = 1e-3
    max_step: float = 1.0  # per-iteration step norm in variable space
    seed_noise_rad: float = 0.6
    seed_noise_base_m: float = 0.3
    collision_weight: float = 1.0  # weight of the sphere-collision cost (with a world)
    # Activation distance of that cost: small, so that a collision-free target near an
    # obstacle (or near the body itself) is not pushed away from. bench/ik.py's collision set
    # on the CPU (256 problems, 44 with a collision-free goal): 5 mm solved 27/44 (17 ended
    # collision-free short of the target), 1 mm 43/44.
    collision_activation_m: float = 0.001
    seed: int = 0
    # On CUDA devices, capture each stage's LM iterations in a CUDA graph, cached per problem
    # shape (batch, seeds, targets, world) and replayed on later solves of that shape.
    graph: bool = True


@dataclass
class IKResult:
    """q (B, nq) best per problem; q_all (B, K, nq) every seed, best first (the paper's Q);
    success, pos_err [m], rot_err [rad], stage (index into the stage list, -1 = failed),
    collision_free (B,) (None without a collision model)."""

    q: np.ndarray
    q_all: np.ndarray
    success: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    stage: np.ndarray
    collision_free: np.ndarray | None = None


def leg_height_table(robot: G1, z_lo: float = 0.40, z_hi: float = 0.79, n: int = 40):
    """Hip pitch, knee and ankle pitch of both legs per pelvis height, feet flat on the floor.

    Solved by least squares on plain MuJoCo FK, continued from the stand pose: sole height and
    foot pitch exact, the foot kept under the hip as long as the ankle allows (below ~0.6 m the
    ankle reaches its limit and the feet end up ahead of the pelvis). Returns (z (n,),
    joint names, values (n, 6)) and the residuals (n, 3): sole height [m], pitch [rad], x [m].
    """
    from scipy.optimize import least_squares

    m = robot.model
    if robot.embodiment != "legged":
        raise ValueError("robot: the leg height table is for the legged G1")
    d = mujoco.MjData(m)
    q0 = robot.stand_qpos()
    d.qpos[:] = q0
    mujoco.mj_kinematics(m, d)
    sole_z = d.site("left_foot").xpos[2]
    foot_x = d.site("left_foot").xpos[0]
    names = [f"{s}_{j}_joint" for s in ("left", "right") for j in _LEG_TABLE_JOINTS]
    adr = [m.joint(n_).qposadr[0] for n_ in names[:3]]
    lo = [m.jnt_range[m.joint(n_).id][0] for n_ in names[:3]]
    hi = [m.jnt_range[m.joint(n_).id][1] for n_ in names[:3]]

    def residual(x, z):
        q = q0.copy()
        q[2] = z
        q[adr] = x
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        p = d.site("left_foot").xpos
        R = d.site("left_foot").xmat.reshape(3, 3)
        return np.array([30.0 * (p[2] - sole_z), 10.0 * np.arctan2(R[2, 0], R[0, 0]), 3.0 * (p[0] - foot_x)])

    zs = np.linspace(z_lo, z_hi, n)
    vals = np.zeros((n, 3))
    res = np.zeros((n, 3))
    start = int(np.argmin(np.abs(zs - STAND_HEIGHT_M)))
    for order in (range(start, n), range(start, -1, -1)):  # continue from the stand pose both ways
        x = q0[adr]
        for i in order:
            sol = least_squares(residual, x, args=(zs[i],), bounds=(lo, hi))
            x = sol.x
            vals[i] = x
            res[i] = residual(x, zs[i]) / [30.0, 10.0, 3.0]
    # The legs are mirror images in the sagittal plane: the right leg takes the same angles.
    return zs, tuple(names), np.concatenate([vals, vals], axis=1), res


class WholeBodyIK:
    """Batched whole-body IK for the G1 (legged or floating) on one Warp device."""

    def __init__(self, robot: G1, cfg: IKCfg | None = None, device=None, collision=None):
        """collision: a :class:`hmg_warp.collision.SphereCollision` of the same robot and device,
        used when ``solve`` gets a ``world``."""
        self.robot = robot
        self.collision = collision
        self.cfg = cfg or IKCfg()
        self.device = wp.get_device(device)
        m = robot.model
        self.model = m
        self.kin = Kinematics(m, self.device)
        d = self.device
        kinds, qadr, dof, lo, hi, noise, group = [], [], [], [], [], [], []
        for g in ("waist", "left_arm", "right_arm"):
            for j in robot.groups[g]:
                kinds.append(0)
                qadr.append(int(m.jnt_qposadr[j]))
                dof.append(int(m.jnt_dofadr[j]))
                lo.append(float(m.jnt_range[j][0]))
                hi.append(float(m.jnt_range[j][1]))
                noise.append(self.cfg.seed_noise_rad)
                group.append("waist" if g == "waist" else "arms")
        self.free_base = robot.embodiment == "legged"
        if self.free_base:
            zs, names, vals, _ = leg_height_table(robot)
            self.table_z = zs
            leg_adr = [m.joint(n).qposadr[0] for n in names]
            leg_table = vals
            z_lo, z_hi = float(zs[0]), float(zs[-1])
            base_adr = [0, 1, 2, 0]
            base_dof = [0, 1, 2, 5]
        else:
            leg_adr, leg_table = [], np.zeros((2, 1))
            zs = np.array([0.0, 1.0])
            z_lo, z_hi = 0.30, 1.00
            base_adr = [int(m.joint(n).qposadr[0]) for n in ("base_x", "base_y", "base_z", "base_yaw")]
            base_dof = [int(m.joint(n).dofadr[0]) for n in ("base_x", "base_y", "base_z", "base_yaw")]
        for k, (kind, a, dd) in enumerate(zip((1, 2, 3, 4), base_adr, base_dof)):
            kinds.append(kind)
            qadr.append(a)
            dof.append(dd)
            lo.append(z_lo if kind == 3 else -1e6)
            hi.append(z_hi if kind == 3 else 1e6)
            noise.append(0.6 if kind == 4 else (0.1 if kind == 3 else self.cfg.seed_noise_base_m))
            group.append("locomotion")
        self.nx = len(kinds)
        if self.nx > _k.NX_MAX:
            raise ValueError(f"G1 ({robot.embodiment}): {self.nx} IK variables (waist, arms, locomotion); the kernels "
                             f"factorise at most kernels.ik.NX_MAX={_k.NX_MAX}: raise it")
        self.var_group = np.array(group)
        # Groups counted by the seed ranking ("how many joint groups does this solution move"):
        # waist, left arm, right arm (the variables in that order first), locomotion.
        sizes = [len(robot.groups[g]) for g in ("waist", "left_arm", "right_arm")]
        rank_group = np.full(self.nx, -1, np.int32)
        rank_group[:sum(sizes)] = np.repeat(np.arange(3), sizes)
        rank_group[self.var_group == "locomotion"] = 3
        self.num_rank_groups = 4
        self.var_rank_group = wp.array(rank_group, dtype=int, device=d)
        self.var_lo_np = np.array(lo)
        self.var_hi_np = np.array(hi)
        self._var_kind_np, self._var_qadr_np = np.array(kinds), np.array(qadr)
        self.var_kind = wp.array(np.array(kinds, np.int32), dtype=int, device=d)
        self.var_qadr = wp.array(np.array(qadr, np.int32), dtype=int, device=d)
        self.var_dof = wp.array(np.array(dof, np.int32), dtype=int, device=d)
        self.var_lo = wp.array(self.var_lo_np.astype(np.float32), dtype=float, device=d)
        self.var_hi = wp.array(self.var_hi_np.astype(np.float32), dtype=float, device=d)
        self.var_noise = wp.array(np.array(noise, np.float32), dtype=float, device=d)
        self.leg_qadr = wp.array(np.array(leg_adr, np.int32), dtype=int, device=d)
        self.leg_table = wp.array(np.asarray(leg_table, np.float32), dtype=float, device=d)
        self.table_z0 = float(zs[0])
        self.table_dz = float(zs[1] - zs[0])

    def stage_mask(self, groups) -> np.ndarray:
        """(nx,) int32: 1 on the variables of the joint groups ``groups`` (cached per groups)."""
        key = tuple(groups)
        masks = self.__dict__.setdefault("_stage_masks", {})
        m = masks.get(key)
        if m is None:
            unknown = set(key) - {"arms", "waist", "locomotion"}
            if unknown:
                raise ValueError(f"free: unknown joint groups {sorted(unknown)}; use 'arms', 'waist', 'locomotion'")
            m = masks[key] = np.isin(self.var_group, list(key)).astype(np.int32)
            m.flags.writeable = False
        return m

    def variables_of(self, q) -> np.ndarray:
        """(B, nx) IK variables of configurations q (B, nq) (host; for tests and tools)."""
        inc = as_warp_2d(q, "q", self.model.nq, device=self.device)
        bufs = self._vars_buffers(inc.array.shape[0])
        self._launch_vars(inc.array, bufs)
        return bufs["x0"].numpy()

    def _vars_buffers(self, B: int) -> dict:
        """Buffers of _launch_vars for B configurations (x0 the result, the rest ik_seed's)."""
        d = self.device
        z = lambda shape, dt=float: wp.zeros(shape, dtype=dt, device=d)  # noqa: E731
        return {"problem": wp.array(np.arange(B, dtype=np.int32), dtype=int, device=d),
                "ones": wp.array(np.ones(B, np.int32), dtype=int, device=d), "no_free": z(self.nx, int),
                "x0": z((B, self.nx)), "x0_scratch": z((B, self.nx)), "scratch": z(B), "scratch2": z(B),
                "no_seed": z((B, 4))}

    def _launch_vars(self, q: wp.array, bufs: dict):
        """bufs["x0"] = the IK variables of q (B, nq) on the device (ik_seed, no perturbation)."""
        wp.launch(_k.ik_seed, dim=q.shape[0], device=self.device,
                  inputs=[self.var_kind, self.var_qadr, int(self.free_base), self.var_lo, self.var_hi,
                          self.var_noise, bufs["no_free"], 1, 0, 0.0, q, bufs["problem"], bufs["ones"],
                          bufs["no_seed"], 0],
                  outputs=[bufs["x0"], bufs["x0_scratch"], bufs["scratch"], bufs["scratch2"]])

    def to_qpos(self, x, q0, locomotion: bool = True) -> np.ndarray:
        """qpos (B, nq) of IK variables x (B, nx) on top of q0 (B, nq): what the solver checks,
        legs from the height table when ``locomotion`` (host; for tests and tools)."""
        x = np.asarray(x, np.float32)
        q0 = np.asarray(q0, np.float32)
        B = len(x)
        if x.shape != (B, self.nx) or q0.shape != (B, self.model.nq):
            raise ValueError(f"x, q0: expected ({B}, {self.nx}) and ({B}, {self.model.nq}), got {x.shape}, {q0.shape}")
        d = self.device
        out = wp.zeros((B, self.model.nq), dtype=float, device=d)
        wp.launch(_k.ik_vars_to_qpos, dim=B, device=d,
                  inputs=[self.var_kind, self.var_qadr, int(self.free_base), int(locomotion), self.leg_qadr,
                          self.leg_table, self.table_z0, self.table_dz, wp.array(x, dtype=float, device=d),
                          wp.array(q0, dtype=float, device=d), wp.array(np.arange(B, dtype=np.int32), dtype=int, device=d),
                          self.kin.every_row],
                  outputs=[out])
        return out.numpy()

    def _reach(self, site: int, mask: np.ndarray) -> tuple[int, float] | None:
        """How far a target site can get in a stage whose base is fixed: (the dof of the first
        joint on the site's chain that the stage frees, the longest distance from that joint's
        anchor the site can be at), or None when the stage moves the base. The anchors of
        successive hinges on a chain and the site are rigidly apart, so the sum of those gaps
        bounds the reach from above. (-1, 0) when no joint of the chain is free."""
        key = (int(site), tuple(int(v) for v in mask))
        cache = self.__dict__.setdefault("_reach_cache", {})
        if key in cache:
            return cache[key]
        m = self.model
        if mask[self.var_group == "locomotion"].any():
            cache[key] = None
            return None
        free_q = {int(a) for a, k, f in zip(self._var_qadr_np, self._var_kind_np, mask) if f and k == 0}
        chain, b = [], int(m.site_bodyid[site])
        while b > 0:
            chain[:0] = range(int(m.body_jntadr[b]), int(m.body_jntadr[b]) + int(m.body_jntnum[b]))
            b = int(m.body_parentid[b])
        first = next((j for j in chain if int(m.jnt_qposadr[j]) in free_q), None)
        if first is None:
            cache[key] = (-1, 0.0)
            return cache[key]
        d = mujoco.MjData(m)
        d.qpos[:] = self.robot.stand_qpos()
        mujoco.mj_kinematics(m, d)
        pts = [d.xanchor[j] for j in chain[chain.index(first):]] + [d.site_xpos[site]]
        cache[key] = (int(m.jnt_dofadr[first]), float(sum(np.linalg.norm(b_ - a_) for a_, b_ in zip(pts, pts[1:]))))
        return cache[key]

    def _unreachable(self, mask, sites, tpos, wpos, site_pos0, dof_anchor0) -> np.ndarray:
        """(B,) problems that no configuration of this stage solves: an active target farther
        than its site's reach (plus the position tolerance) from the anchor of the first free
        joint on its chain, which the stage does not move (vectorised over problems)."""
        out = np.zeros(len(tpos), bool)
        for t, s in enumerate(sites):
            r = self._reach(int(s), mask)
            if r is None:
                continue
            dof, reach = r
            origin = site_pos0[:, t] if dof < 0 else dof_anchor0[:, dof]
            dist = np.linalg.norm(tpos[:, t] - origin, axis=1)
            out |= (wpos[:, t] > 0) & (dist > reach + self.cfg.pos_tol_m)
        return out

    def _base_guess(self, x0, cur, cq, tpos, tquat, wpos) -> np.ndarray:
        """(B, 4) base x, y, z, yaw that carries the hands' current positions ``cur`` (B, T, 3)
        (orientations ``cq``, wxyz) onto their targets by one planar rigid motion plus a height
        change (vectorised over problems); x0 = variables_of(q0)."""
        loco = np.nonzero(self.var_group == "locomotion")[0]
        base = x0[:, loco].astype(np.float64)  # x, y, z, yaw
        w = (wpos > 0) & np.isfinite(tpos).all(-1)
        wsum = np.maximum(w.sum(1), 1)
        tp = np.where(w[..., None], tpos, 0.0)
        cc = (cur * w[..., None]).sum(1) / wsum[:, None]
        ct = (tp * w[..., None]).sum(1) / wsum[:, None]
        a, b = cur[..., :2] - cc[:, None, :2], tp[..., :2] - ct[:, None, :2]
        cross = (w * (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])).sum(1)
        dot = (w * (a * b).sum(-1)).sum(1)
        theta = np.arctan2(cross, dot)
        one = w.sum(1) == 1  # a single target: turn by its heading change instead

        def heading(q):
            wq, xq, yq, zq = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
            return np.arctan2(2 * (wq * zq + xq * yq), 1 - 2 * (yq * yq + zq * zq))

        tq = np.where(np.isfinite(tquat), tquat, 0.0)
        dh = ((heading(tq) - heading(cq)) * w).sum(1)
        theta = np.where(one, np.arctan2(np.sin(dh), np.cos(dh)), theta)
        c, s = np.cos(theta), np.sin(theta)
        rel = base[:, :2] - cc[:, :2]
        xy = np.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]], 1) + ct[:, :2]
        z = np.clip(base[:, 2] + (ct[:, 2] - cc[:, 2]), self.var_lo_np[loco[2]], self.var_hi_np[loco[2]])
        guess = np.c_[xy, z, base[:, 3] + theta]
        return np.where(w.any(1)[:, None], guess, base)

    # -- input handling --------------------------------------------------------------------
    def _target_specs(self, targets):
        """[(site id, name, pose, mask, pos weight, rot weight)] of a targets dict."""
        m = self.model
        if not isinstance(targets, dict) or not targets:
            raise ValueError("targets: expected a non-empty dict site name -> (B, 7) poses")
        out = []
        for name, spec in targets.items():
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
            if sid < 0:
                names = [m.site(i).name for i in range(m.nsite)]
                raise ValueError(f"targets: unknown end-effector {name!r}; sites are {names}")
            mask, pw, rw = None, 1.0, self.cfg.rot_weight
            if isinstance(spec, dict):
                pose = spec["pose"]
                mask = spec.get("mask")
                pw = spec.get("pos_weight", pw)
                rw = spec.get("rot_weight", rw)
            elif isinstance(spec, (tuple, list)):
                pose, mask = spec
            else:
                pose = spec
            out.append((sid, name, pose, mask, pw, rw))
        return out

    def _write_targets_torch(self, ws: dict, specs, B: int) -> np.ndarray:
        """Torch targets written straight into the workspace's target buffers on the IK's device
        (the tracking fast path, every control step): quaternions are normalised there, without
        the host-side checks of :meth:`_targets`. Returns the site ids."""
        import torch

        v = self._torch_views(ws)
        dev = v["tp"].device
        sites = np.empty(len(specs), np.int32)
        for i, (sid, name, pose, mask, pw, rw) in enumerate(specs):
            if tuple(pose.shape) != (B, 7):
                raise ValueError(f"targets[{name!r}]: expected shape ({B}, 7) = pos + quat wxyz, got "
                                 f"{tuple(pose.shape)}")
            pose = pose.to(device=dev, dtype=torch.float32)
            sites[i] = sid
            v["tp"][:, i] = pose[:, :3]
            v["tq"][:, i] = pose[:, 3:] / pose[:, 3:].norm(dim=1, keepdim=True).clamp(min=1e-12)
            on = None if mask is None else (torch.as_tensor(mask, dtype=torch.float32, device=dev).reshape(-1) > 0).float()
            for dst, w in ((v["wpw"], pw), (v["wrw"], rw)):
                if not isinstance(w, (int, float)):  # a plain number stays one (a host tensor would sync)
                    w = torch.as_tensor(w, dtype=torch.float32, device=dev).expand(B)
                dst[:, i] = w if on is None else on * w
        return sites

    @staticmethod
    def _torch_views(ws: dict) -> dict:
        """Torch views of a workspace's target and result buffers (made once per workspace)."""
        v = ws.get("torch_views")
        if v is None:
            st = ws["st"]
            v = ws["torch_views"] = {**{k: wp.to_torch(ws[k]) for k in ("tp", "tq", "wpw", "wrw")},
                                     **{k: wp.to_torch(st[k]) for k in ("qpos", "perr", "rerr")}}
        return v

    def _targets(self, targets, B, specs=None):
        sites, pos, quat, wpos, wrot = [], [], [], [], []
        for sid, name, pose, mask, pw, rw in specs or self._target_specs(targets):
            pose = np.asarray(pose, np.float64)
            if pose.shape != (B, 7):
                raise ValueError(f"targets[{name!r}]: expected shape ({B}, 7) = pos + quat wxyz, got {pose.shape}")
            q = pose[:, 3:]
            n = np.linalg.norm(q, axis=1)
            finite = np.isfinite(n)
            bad = finite & (np.abs(n - 1.0) > 1e-2)
            if bad.any():
                raise ValueError(f"targets[{name!r}]: quaternions of rows {np.nonzero(bad)[0][:5].tolist()} are "
                                 f"not unit (norm {n[bad][:3]}); pass wxyz unit quaternions")
            near = finite & (np.abs(n - 1.0) > 1e-6)
            if near.any():
                warnings.warn(f"targets[{name!r}]: normalising {int(near.sum())} nearly-unit quaternions",
                              stacklevel=3)
            q = np.where(finite[:, None], q / np.where(finite, n, 1.0)[:, None], q)
            act = np.ones(B) if mask is None else np.asarray(mask, np.float64).reshape(-1)
            if act.shape != (B,):
                raise ValueError(f"targets[{name!r}] mask: expected shape ({B},), got {act.shape}")
            pwv = np.broadcast_to(np.asarray(pw, np.float64), (B,)) * (act > 0)
            rwv = np.broadcast_to(np.asarray(rw, np.float64), (B,)) * (act > 0)
            sites.append(sid)
            pos.append(pose[:, :3])
            quat.append(q)
            wpos.append(pwv)
            wrot.append(rwv)
        st = lambda a: np.stack(a, axis=1).astype(np.float32)  # noqa: E731
        return np.array(sites, np.int32), st(pos), st(quat), st(wpos), st(wrot)

    # -- solve ------------------------------------------------------------------------------
    def solve(self, q0, targets: dict, free=None, world=None, env=None, touch_bodies=None,
              num_seeds: int | None = None) -> IKResult:
        """Solve B problems. ``free``: None (the staged order) or a list of groups
        ('arms', 'waist', 'locomotion') for a single stage. ``world``: obstacles (a
        :class:`hmg_warp.collision.World`) for the collision term, ``env`` (B,) the environment of
        each problem (default 0); with a world, success also requires the sphere model to be
        collision-free. ``touch_bodies``: bodies allowed to touch (the hand and what it grasps):
        their spheres that penetrate at q0 are shrunk for this solve (and restored after)."""
        if world is not None and self.collision is None:
            raise ValueError("world: this WholeBodyIK has no collision model; pass collision=SphereCollision(...)")
        if world is None:
            return self._solve(q0, targets, free, None, None, num_seeds)
        col = self.collision
        q0_w = as_warp_2d(q0, "q0", self.model.nq, device=self.device).array
        B = q0_w.shape[0]
        env_np = np.zeros(B, np.int32) if env is None else np.asarray(env, np.int32)
        if env_np.shape != (B,) or (env_np.size and (env_np.min() < 0 or env_np.max() >= col.num_envs)):
            raise ValueError(f"env: expected ({B},) indices in [0, {col.num_envs})")
        if not touch_bodies:
            return self._solve(q0, targets, free, world, env_np, num_seeds)
        q0_np = q0_w.numpy().astype(np.float64)
        first = np.full(col.num_envs, -1)
        first[env_np[::-1]] = np.arange(B)[::-1]
        q_env = np.tile(self.robot.stand_qpos(), (col.num_envs, 1))
        q_env[first >= 0] = q0_np[first[first >= 0]]
        with col.shrink_in_collision(q_env, world, touch_bodies):
            return self._solve(q0, targets, free, world, env_np, num_seeds)

    def reset_tracking(self, rows=None):
        """Forget the damping that :meth:`track` carries from call to call (a new skill): of
        every row, or of ``rows`` (indices into the batch) only."""
        for ws in self.__dict__.get("_workspaces", {}).values():
            lam = ws.get("track_lam")
            if lam is None:
                continue
            if rows is None:
                lam.fill_(float(self.cfg.lambda0))  # in place: a captured graph holds this buffer
            else:
                import torch

                t = wp.to_torch(lam)
                t[torch.as_tensor(rows, device=t.device)] = float(self.cfg.lambda0)

    def track(self, q, targets: dict, iterations: int = 3, free=("arms", "waist")):
        """The per-step skill-adaptation fast path: from the previous solution ``q`` (B, nq),
        ``iterations`` LM steps on torso and arms towards ``targets`` for every env at once (one
        seed, no stages, no host sync until the result). Each row's LM damping carries over to
        the next call of the same shape (:meth:`reset_tracking` starts afresh). On CUDA the
        launches of a call replay as one graph per shape. Returns (q (B, nq), pos_err, rot_err)
        in the input's array kind."""
        inc = as_warp_2d(q, "q", self.model.nq, device=self.device)
        B = inc.array.shape[0]
        specs = self._target_specs(targets)
        mask = self.stage_mask(free)
        d = self.device
        # The solve's workspace of this shape (one seed): buffers live across calls (the
        # generator calls this every control step).
        ws = self._workspace(B, 1, len(specs), None)
        st, tp, tq, wpw, wrw = ws["st"], ws["tp"], ws["tq"], ws["wpw"], ws["wrw"]
        if all(_is_torch(sp[2]) for sp in specs):  # device to device, no host round trip
            sites = self._write_targets_torch(ws, specs, B)
        else:
            sites, tpos, tquat, wpos, wrot = self._targets(targets, B, specs)
            for dst, src in ((tp, tpos), (tq, tquat), (wpw, wpos), (wrw, wrot)):
                dst.assign(src)
        key, (free_w, free_idx) = self._free(ws, mask)
        self._set_sites(ws, sites)
        q0w = ws["q0w"]
        wp.copy(q0w, inc.array)
        # Each row's damping carries over from its previous call: a few iterations from a fresh
        # lambda0 can reject every trial step of a strongly nonlinear target (both palms turned
        # and moved at once), and the next call would repeat them exactly and never move.
        lam = ws.get("track_lam")
        if lam is None:
            lam = ws["track_lam"] = wp.full(B, float(self.cfg.lambda0), dtype=float, device=d)
        loco = int(mask[self.var_group == "locomotion"].any())
        args = (q0w, loco, free_idx, self._chain(sites), ws["target_site"], tp, tq, wpw, wrw)

        def run():
            st["active"].fill_(1)
            st["stage_on"].fill_(1)
            wp.launch(_k.ik_seed, dim=B, device=d,
                      inputs=[self.var_kind, self.var_qadr, int(self.free_base), self.var_lo, self.var_hi,
                              self.var_noise, free_w, 1, 0, float(self.cfg.lambda0), q0w, st["row_problem"],
                              st["active"], ws["loco_seed"], 0],
                      outputs=[st["x"], st["best_x"], st["best_cost"], st["lam"]])
            wp.copy(st["lam"], lam)
            for _ in range(int(iterations)):
                self._evaluate(st, st["x"], *args)
                self._step(st, free_idx)
            wp.copy(lam, st["lam"])
            self._evaluate(st, st["best_x"], *args, final=True)

        self._replay(ws, ("track", key, tuple(int(v) for v in sites), int(iterations)), run)
        # Copies: the buffers are reused by the next call (which may get this result as its q).
        if inc.kind == "torch":
            v = self._torch_views(ws)
            return v["qpos"].clone(), v["perr"].clone(), v["rerr"].clone()
        return inc.out(wp.clone(st["qpos"])), inc.out(wp.clone(st["perr"])), inc.out(wp.clone(st["rerr"]))

    @staticmethod
    def _set_sites(ws: dict, sites):
        """The workspace's target sites, copied to the device only when they change: a copy from
        host memory waits for the device's queued work, which would serialise every tracking
        call with the one before."""
        key = tuple(int(v) for v in sites)
        if ws.get("sites") != key:
            ws["target_site"].assign(np.asarray(key, np.int32))
            ws["sites"] = key

    def _replay(self, ws: dict, key, run):
        """run() as is, or on CUDA (cfg.graph) as a graph captured on its first call per key."""
        if not (self.device.is_cuda and self.cfg.graph):
            run()
            return
        graph = ws["graphs"].get(key)
        if graph is None:
            with wp.ScopedCapture(device=self.device) as cap:
                run()
            graph = ws["graphs"][key] = cap.graph
        wp.capture_launch(graph)

    def _state(self, P, K, T):
        d, R, nx = self.device, P * K, self.nx
        st = {"row_problem": wp.array(np.repeat(np.arange(P, dtype=np.int32), K), dtype=int, device=d),
              "active": wp.array(np.ones(R, np.int32), dtype=int, device=d),
              "stage_on": wp.array(np.ones(R, np.int32), dtype=int, device=d),
              "no_world": wp.zeros(0, dtype=float, device=d),
              "x": wp.zeros((R, nx), dtype=float, device=d)}
        # The normal equations keep the row index last: their (variable, row) threads read and
        # write neighbouring words (coalesced); the LM step factorises in thread-local memory.
        st["best_x"] = wp.zeros((R, nx), dtype=float, device=d)
        for k in ("g", "gb"):
            st[k] = wp.zeros((nx, R), dtype=float, device=d)
        for k in ("best_cost", "lam", "cost", "perr", "rerr"):
            st[k] = wp.zeros(R, dtype=float, device=d)
        for k in ("H", "Hb"):
            st[k] = wp.zeros((nx, nx, R), dtype=float, device=d)
        st["qpos"] = wp.zeros((R, self.model.nq), dtype=float, device=d)
        st["fk"] = self.kin.buffers(R)
        st["jx"] = wp.zeros((T, 6, nx, R), dtype=float, device=d)
        return st

    def _chain(self, sites) -> tuple[wp.array, wp.array]:
        """FK bodies and start depths for these target sites alone (see Kinematics.site_chains),
        cached per site set (CUDA graphs keep the arrays they were captured with)."""
        key = tuple(sorted({int(v) for v in sites}))
        cache = self.__dict__.setdefault("_site_chains", {})
        if key not in cache:
            cache[key] = self.kin.site_chains(key)
        return cache[key]

    def _evaluate(self, st, xx, q0w, loco, free_idx, chain, target_site, tp, tq, wpw, wrw, final=False):
        """Cost, errors and normal equations (over the free variables ``free_idx``) at ``xx``,
        in the rows still active (the others keep their last evaluation), or with ``final`` in
        every row of the stage. ``chain``: FK of the target sites' chains alone (no world); the
        collision term needs every body."""
        d, R, on = self.device, st["x"].shape[0], st["stage_on" if final else "active"]
        fk = st["fk"]
        bodies, start = (None, None) if "world" in st else chain
        wp.launch(_k.ik_vars_to_qpos, dim=R, device=d,
                  inputs=[self.var_kind, self.var_qadr, int(self.free_base), int(loco), self.leg_qadr,
                          self.leg_table, self.table_z0, self.table_dz, xx, q0w, st["row_problem"], on],
                  outputs=[st["qpos"]])
        self.kin.launch_fk(st["qpos"], fk, bodies=bodies, start=start, row_on=on)
        kin = self.kin
        wp.launch(_k.ik_var_jacobian, dim=(target_site.shape[0], free_idx.shape[0], R), device=d,
                  inputs=[self.var_kind, self.var_dof, int(self.free_base), kin._dof_rot, kin._site_dof_mask,
                          target_site, fk.site_pos, fk.dof_axis, fk.dof_anchor, free_idx, on],
                  outputs=[st["jx"]])
        wp.launch(_k.ik_normal_equations, dim=(max(free_idx.shape[0], 1), R), device=d,
                  inputs=[st["row_problem"], fk.site_pos, fk.site_quat, target_site, st["jx"], tp, tq, wpw, wrw,
                          free_idx, on],
                  outputs=[st["H"], st["g"], st["cost"], st["perr"], st["rerr"]])
        if "world" in st:
            cbuf = st["cbuf"]
            # The IK needs the cost, its gradient and whether a row collides (min >= 0):
            # distances past the activation are never read, so far sphere groups and boxes
            # are skipped.
            eta = self.cfg.collision_activation_m
            self.collision.launch(st["qpos"], st["world"], st["row_env"], cbuf, fk=fk, fk_done=True,
                                  activation_m=eta, self_cap_m=max(eta, 0.0), world_cap_m=max(eta, 0.0), row_on=on)
            wp.launch(_k.ik_add_collision, dim=R, device=d,
                      inputs=[self.var_kind, self.var_dof, int(self.free_base), float(self.cfg.collision_weight),
                              fk.body_quat, cbuf.cost, cbuf.grad_q, free_idx, on],
                      outputs=[st["H"], st["g"], st["cost"]])

    def _workspace(self, B: int, K: int, T: int, world) -> dict:
        """Buffers (and CUDA graphs) of one problem shape, reused by later solves of that shape."""
        cache = self.__dict__.setdefault("_workspaces", {})
        key = (B, K, T, id(world) if world is not None else None)
        ws = cache.get(key)
        if ws is not None and ws["world"] is world:
            return ws
        d, R = self.device, B * K
        st = self._state(B, K, T)
        if world is not None:
            st["world"] = world
            st["cbuf"] = self.collision.buffers(R, grad=True)
            st["row_env"] = wp.zeros(R, dtype=int, device=d)
        ws = {"st": st, "world": world, "free": {}, "graphs": {},
              "q0w": wp.zeros((B, self.model.nq), dtype=float, device=d),
              "target_site": wp.zeros(T, dtype=int, device=d),
              "tp": wp.zeros((B, T), dtype=wp.vec3, device=d), "tq": wp.zeros((B, T), dtype=wp.vec4, device=d),
              "wpw": wp.zeros((B, T), dtype=float, device=d), "wrw": wp.zeros((B, T), dtype=float, device=d),
              "loco_seed": wp.zeros((B, 4), dtype=float, device=d), "book": self._book(B, K)}
        if len(cache) >= 8:  # a few shapes at a time; buffers of the oldest go
            cache.pop(next(iter(cache)))
        cache[key] = ws
        return ws

    def _book(self, B: int, K: int) -> dict:
        """Device buffers of a solve's bookkeeping: every seed's recorded result (R = B K rows),
        the problems' solved flags and stages, the ranked output."""
        d, R, nq = self.device, B * K, self.model.nq
        z = lambda shape, dt=float: wp.zeros(shape, dtype=dt, device=d)  # noqa: E731
        return {**self._vars_buffers(B), "solved": z(B, int), "stage_of": z(B, int), "reach": z(B, int),
                "q": z((R, nq)), "cost": z(R), "ok": z(R, int), "perr": z(R), "rerr": z(R), "free": z(R, int),
                "moved": z(R, int), "change": z(R), "order": z((B, K), int), "q_all": z((B, K, nq)),
                "success": z(B, int), "best_perr": z(B), "best_rerr": z(B), "best_free": z(B, int)}

    def _free(self, ws: dict, mask: np.ndarray):
        """(key, (mask (nx,), free variable indices (nf,))) of a stage mask, as Warp arrays
        cached in the workspace."""
        key = tuple(int(v) for v in mask)
        free_w = ws["free"].get(key)
        if free_w is None:
            free_w = ws["free"][key] = (wp.array(mask.astype(np.int32), dtype=int, device=self.device),
                                        wp.array(np.flatnonzero(mask).astype(np.int32), dtype=int, device=self.device))
        return key, free_w

    def _iterate(self, ws: dict, key, free_idx, loco: int, sites):
        """One stage's LM iterations and the final evaluation of the best variables."""
        st = ws["st"]
        args = (ws["q0w"], loco, free_idx, self._chain(sites), ws["target_site"], ws["tp"], ws["tq"], ws["wpw"],
                ws["wrw"])
        key = (key, tuple(int(v) for v in sites))

        def run():
            for _ in range(self.cfg.iterations):
                self._evaluate(st, st["x"], *args)
                self._step(st, free_idx)
            self._evaluate(st, st["best_x"], *args, final=True)

        self._replay(ws, key, run)

    def _step(self, st, free_idx):
        cfg = self.cfg
        col_min = st["cbuf"].min_all if "world" in st else st["no_world"]
        R = st["x"].shape[0]
        wp.launch(_k.ik_lm_accept, dim=(free_idx.shape[0], R), device=self.device,
                  inputs=[free_idx, st["H"], st["g"], st["cost"], st["best_cost"], st["active"]],
                  outputs=[st["Hb"], st["gb"]])
        wp.launch(_k.ik_lm_step, dim=R, device=self.device,
                  inputs=[self.var_lo, self.var_hi, float(cfg.max_step), free_idx, st["Hb"], st["gb"], st["cost"],
                          st["perr"], st["rerr"], col_min, float(cfg.stop_fraction * cfg.pos_tol_m),
                          float(cfg.stop_fraction * cfg.rot_tol_rad), float(cfg.stop_step)],
                  outputs=[st["active"], st["x"], st["best_x"], st["best_cost"], st["lam"]])

    def _solve(self, q0, targets, free, world, env_np, num_seeds) -> IKResult:
        cfg = self.cfg
        K = int(num_seeds or cfg.num_seeds)
        if K < 1:
            raise ValueError(f"num_seeds={K}: must be >= 1")
        inc = as_warp_2d(q0, "q0", self.model.nq, device=self.device)
        B = inc.array.shape[0]
        q0_np = inc.array.numpy().astype(np.float64)
        sites, tpos, tquat, wpos, wrot = self._targets(targets, B)
        stages = [tuple(free)] if free is not None else list(STAGES)
        masks = [self.stage_mask(s) for s in stages]

        d, R = self.device, B * K
        ws = self._workspace(B, K, len(sites), world)
        st = ws["st"]
        ws["q0w"].assign(q0_np.astype(np.float32))
        self._set_sites(ws, sites)
        ws["tp"].assign(np.asarray(tpos, np.float32))
        ws["tq"].assign(np.asarray(tquat, np.float32))
        ws["wpw"].assign(np.asarray(wpos, np.float32))
        ws["wrw"].assign(np.asarray(wrot, np.float32))
        if world is not None:
            st["row_env"].assign(np.repeat(env_np, K).astype(np.int32))
        q0w = ws["q0w"]
        bk = ws["book"]
        self._launch_vars(q0w, bk)
        x0_np = bk["x0"].numpy()
        fk0 = self.kin.buffers(B)
        self.kin.launch_fk(inc.array, fk0)
        site_pos0 = fk0.site_pos.numpy()[:, sites].astype(np.float64)  # (B, T, 3)
        site_quat0 = fk0.site_quat.numpy()[:, sites].astype(np.float64)
        dof_anchor0 = fk0.dof_anchor.numpy().astype(np.float64)  # (B, nv, 3)
        ws["loco_seed"].assign(self._base_guess(x0_np, site_pos0, site_quat0, tpos, tquat, wpos).astype(np.float32))

        # The stages' outcomes stay on the device: each stage records the seeds of the problems
        # it ran on (ik_record_stage) and marks the solved ones; one ranking at the end.
        bk["solved"].zero_()
        bk["stage_of"].fill_(-1)
        col_min = st["cbuf"].min_all if world is not None else st["no_world"]
        for si, mask in enumerate(masks):
            # Problems out of this stage's reach skip it (they fail it in any case), except in
            # the last stage, where every problem left gets its evaluated best.
            reach = (~self._unreachable(mask, sites, tpos, wpos, site_pos0, dof_anchor0) if si < len(masks) - 1
                     else np.ones(B, bool))
            bk["reach"].assign(reach.astype(np.int32))
            wp.launch(_k.ik_stage_rows, dim=R, device=d, inputs=[st["row_problem"], bk["solved"], bk["reach"]],
                      outputs=[st["active"], st["stage_on"]])
            key, (free_w, free_idx) = self._free(ws, mask)
            loco = int(mask[self.var_group == "locomotion"].any())
            wp.launch(_k.ik_seed, dim=R, device=d,
                      inputs=[self.var_kind, self.var_qadr, int(self.free_base), self.var_lo, self.var_hi,
                              self.var_noise, free_w, K, int(cfg.seed) * 7919 + si, float(cfg.lambda0), q0w,
                              st["row_problem"], st["active"], ws["loco_seed"], loco],
                      outputs=[st["x"], st["best_x"], st["best_cost"], st["lam"]])
            self._iterate(ws, key, free_idx, loco, sites)
            wp.launch(_k.ik_record_stage, dim=R, device=d,
                      inputs=[self.var_rank_group, self.num_rank_groups, float(cfg.pos_tol_m), float(cfg.rot_tol_rad),
                              1e-3, st["row_problem"], bk["solved"], bk["reach"], st["cost"], st["perr"], st["rerr"],
                              col_min, st["qpos"], st["best_x"], bk["x0"]],
                      outputs=[bk["q"], bk["cost"], bk["ok"], bk["perr"], bk["rerr"], bk["free"], bk["moved"],
                               bk["change"]])
            wp.launch(_k.ik_mark_solved, dim=B, device=d, inputs=[K, si, bk["ok"]],
                      outputs=[bk["solved"], bk["stage_of"]])
            if si < len(masks) - 1 and bk["solved"].numpy().all():
                break

        # Seeds best first: successful ones by how many joint groups they move, then by how
        # far (the paper's preference for moving few groups), then the failed ones by cost.
        wp.launch(_k.ik_rank_seeds, dim=B, device=d,
                  inputs=[K, bk["q"], bk["cost"], bk["ok"], bk["perr"], bk["rerr"], bk["free"], bk["moved"],
                          bk["change"]],
                  outputs=[bk["order"], bk["q_all"], bk["success"], bk["best_perr"], bk["best_rerr"],
                           bk["best_free"]])
        q_all = bk["q_all"].numpy().astype(np.float64)
        cf = bk["best_free"].numpy().astype(bool) if world is not None else None
        return IKResult(q=q_all[:, 0].copy(), q_all=q_all, success=bk["success"].numpy().astype(bool),
                        pos_err=bk["best_perr"].numpy().astype(np.float64),
                        rot_err=bk["best_rerr"].numpy().astype(np.float64),
                        stage=bk["stage_of"].numpy().copy(), collision_free=cf)
