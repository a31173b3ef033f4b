"""Batched forward kinematics and site Jacobians on any Warp device.

``qpos`` is (B, nq) in MuJoCo's qpos layout, as numpy, Warp or torch; results come back as
the same kind (torch zero-copy on the tensor's device). Quaternions are wxyz.

    body_pos, body_quat = fk(robot, qpos)               # (B, nbody, 3), (B, nbody, 4)
    site_pos, site_quat = fk_sites(robot, qpos)          # (B, nsite, 3), (B, nsite, 4)
    jacp, jacr = site_jacobians(robot, qpos, ["left_hand"])  # (B, S, 3, nv) each

Body 0 is the world, as in MuJoCo. A NaN row gives NaN poses in that row only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import mujoco
import numpy as np
import warp as wp

from hmg_warp._arrays import as_warp_2d
from hmg_warp.kernels import fk as _fk

__all__ = ["Kinematics", "FKBuffers", "fk", "fk_sites", "site_jacobians"]

_JNT_TYPE = {mujoco.mjtJoint.mjJNT_FREE: 0, mujoco.mjtJoint.mjJNT_BALL: 1,
             mujoco.mjtJoint.mjJNT_SLIDE: 2, mujoco.mjtJoint.mjJNT_HINGE: 3}


def _wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(q, dtype=np.float32)[..., [1, 2, 3, 0]])


@dataclass
class FKBuffers:
    """Outputs of one FK launch over B rows (Warp arrays, reused across calls)."""

    body_pos: wp.array
    body_quat: wp.array
    site_pos: wp.array
    site_quat: wp.array
    dof_axis: wp.array
    dof_anchor: wp.array
    _quat_work: wp.array

    @property
    def batch(self) -> int:
        return self.body_pos.shape[0]


class Kinematics:
    """FK and Jacobians of one MuJoCo model on one Warp device.

    Built from a :class:`hmg_warp.robot.G1` or a ``mujoco.MjModel``; mocap bodies are not
    supported (robot models have none).
    """

    def __init__(self, robot, device=None):
        model = robot.model if hasattr(robot, "model") else robot
        if not isinstance(model, mujoco.MjModel):
            raise ValueError("robot: expected a hmg_warp.robot.G1 or a mujoco.MjModel, "
                             f"got {type(robot).__name__}")
        if (model.body_mocapid >= 0).any():
            raise ValueError("robot: mocap bodies are not supported by hmg_warp.kinematics")
        self.model = model
        self.device = wp.get_device(device)
        self.nq, self.nv, self.nbody, self.nsite = model.nq, model.nv, model.nbody, model.nsite
        self.site_names = tuple(model.site(i).name for i in range(model.nsite))
        d = self.device
        i32 = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=int, device=d)  # noqa: E731
        v3 = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.float32).reshape(-1, 3),  # noqa: E731
                                dtype=wp.vec3, device=d)
        qt = lambda a: wp.array(_wxyz_to_xyzw(np.asarray(a).reshape(-1, 4)), dtype=wp.quat, device=d)  # noqa: E731
        # Each body's chain of ancestors from the root (world excluded), ending with itself.
        chains = []
        for b in range(model.nbody):
            chain = []
            while b > 0:
                chain.append(b)
                b = model.body_parentid[b]
            chains.append(chain[::-1])
        depth = max(1, max(len(c) for c in chains))
        table = np.zeros((model.nbody, depth), dtype=np.int32)
        for b, c in enumerate(chains):
            table[b, :len(c)] = c
        self._body_chain = wp.array(table, dtype=int, device=d)
        self._chains = chains
        self._all_bodies = wp.array(np.arange(model.nbody, dtype=np.int32), dtype=int, device=d)
        self._all_start = wp.zeros(model.nbody, dtype=int, device=d)
        self.every_row = wp.zeros(0, dtype=int, device=d)  # a launch's row_on that computes every row
        self._body_depth = i32([len(c) for c in chains])
        self._body_jntadr = i32(np.maximum(model.body_jntadr, 0))
        self._body_jntnum = i32(model.body_jntnum)
        self._body_pos = v3(model.body_pos)
        self._body_quat = qt(model.body_quat)
        self._jnt_type = i32([_JNT_TYPE[int(t)] for t in model.jnt_type])
        self._jnt_qposadr = i32(model.jnt_qposadr)
        self._jnt_dofadr = i32(model.jnt_dofadr)
        self._jnt_pos = v3(model.jnt_pos if model.njnt else np.zeros((0, 3)))
        self._jnt_axis = v3(model.jnt_axis if model.njnt else np.zeros((0, 3)))
        self._qpos0 = wp.array(model.qpos0.astype(np.float32), dtype=float, device=d)
        self._site_bodyid = i32(model.site_bodyid)
        self._site_pos = v3(model.site_pos if model.nsite else np.zeros((0, 3)))
        self._site_quat = qt(model.site_quat if model.nsite else np.zeros((0, 4)))

        # Which dofs move which site: the dof's body is the site's body or an ancestor.
        rot = np.zeros(model.nv, dtype=np.int32)
        for j in range(model.njnt):
            t, a = int(model.jnt_type[j]), model.jnt_dofadr[j]
            if t == mujoco.mjtJoint.mjJNT_FREE:
                rot[a + 3:a + 6] = 1
            elif t in (int(mujoco.mjtJoint.mjJNT_BALL), int(mujoco.mjtJoint.mjJNT_HINGE)):
                rot[a:a + (3 if t == mujoco.mjtJoint.mjJNT_BALL else 1)] = 1
        mask = np.zeros((max(model.nsite, 1), model.nv), dtype=np.int32)
        for s in range(model.nsite):
            b = model.site_bodyid[s]
            chain = set()
            while b > 0:
                chain.add(b)
                b = model.body_parentid[b]
            mask[s] = [model.dof_bodyid[k] in chain for k in range(model.nv)]
        self._dof_rot = i32(rot)
        self._site_dof_mask = wp.array(mask, dtype=int, device=d)

    # -- raw Warp interface (preallocated, graph-capturable) --------------------------------
    def buffers(self, batch: int) -> FKBuffers:
        d, B = self.device, batch
        return FKBuffers(
            body_pos=wp.zeros((B, self.nbody), dtype=wp.vec3, device=d),
            body_quat=wp.zeros((B, self.nbody), dtype=wp.vec4, device=d),
            site_pos=wp.zeros((B, self.nsite), dtype=wp.vec3, device=d),
            site_quat=wp.zeros((B, self.nsite), dtype=wp.vec4, device=d),
            dof_axis=wp.zeros((B, self.nv), dtype=wp.vec3, device=d),
            dof_anchor=wp.zeros((B, self.nv), dtype=wp.vec3, device=d),
            _quat_work=wp.zeros((B, self.nbody), dtype=wp.quat, device=d),
        )

    def partial(self, moving: np.ndarray) -> tuple[wp.array, wp.array]:
        """For a set of bodies (nbody,) bool that holds every descendant of its members: their
        ids and, per id, the chain depth of its first moving ancestor, so that
        ``launch_fk(bodies=, start=)`` recomputes them from the static poses ``out`` holds."""
        ids = np.nonzero(moving)[0]
        start = [next((k for k, a in enumerate(self._chains[b]) if moving[a]), 0) for b in ids]
        d = self.device
        return (wp.array(ids.astype(np.int32), dtype=int, device=d),
                wp.array(np.array(start, np.int32), dtype=int, device=d))

    def site_chains(self, site_ids) -> tuple[wp.array, wp.array]:
        """The bodies whose poses these sites' poses and Jacobians need (the root, every
        ancestor of the sites' bodies), each from the root: ``launch_fk(bodies=, start=)``
        computes them alone (the IK without collisions needs no other body)."""
        ids = sorted({0}.union(*(self._chains[int(self.model.site_bodyid[s])] for s in site_ids)))
        d = self.device
        return (wp.array(np.array(ids, np.int32), dtype=int, device=d), wp.zeros(len(ids), dtype=int, device=d))

    def launch_fk(self, qpos: wp.array, out: FKBuffers, bodies: wp.array | None = None, sites: bool = True,
                  start: wp.array | None = None, row_on: wp.array | None = None):
        """FK of a (B, nq) float32 Warp array on this device into ``out`` (no checks).
        ``bodies``, ``start``: only these body ids (the others' entries in ``out`` are left as
        they are), each chain begun at the depth ``start`` gives (an ancestor whose pose ``out``
        already holds; 0 = from the root; see :meth:`partial`); ``sites=False`` skips the site
        poses; ``row_on`` (B,) int: only the rows marked non-zero (the others' entries are left
        as they are)."""
        row_on = self.every_row if row_on is None else row_on
        B = qpos.shape[0]
        if (bodies is None) != (start is None):
            raise ValueError("launch_fk: pass bodies and start together (Kinematics.partial), or neither")
        idx, k0 = (self._all_bodies, self._all_start) if bodies is None else (bodies, start)
        wp.launch(_fk.fk_bodies, dim=(B, idx.shape[0]), device=self.device,
                  inputs=[self._body_chain, self._body_depth, self._body_jntadr, self._body_jntnum,
                          self._body_pos, self._body_quat, self._jnt_type, self._jnt_qposadr,
                          self._jnt_dofadr, self._jnt_pos, self._jnt_axis, self._qpos0, qpos, idx, k0, row_on],
                  outputs=[out.body_pos, out.body_quat, out._quat_work, out.dof_axis, out.dof_anchor])
        if self.nsite and sites:
            wp.launch(_fk.fk_sites, dim=(B, self.nsite), device=self.device,
                      inputs=[self._site_bodyid, self._site_pos, self._site_quat, out.body_pos, out._quat_work, row_on],
                      outputs=[out.site_pos, out.site_quat])

    def launch_jacobians(self, fk_out: FKBuffers, site_ids: wp.array, jacp: wp.array, jacr: wp.array,
                         row_on: wp.array | None = None):
        """Jacobians of ``site_ids`` from a finished FK into (B, S, 3, nv) arrays (no checks);
        ``row_on`` as in :meth:`launch_fk`."""
        wp.launch(_fk.site_jacobian, dim=(fk_out.batch, site_ids.shape[0], self.nv), device=self.device,
                  inputs=[self._dof_rot, site_ids, self._site_dof_mask, fk_out.site_pos,
                          fk_out.dof_axis, fk_out.dof_anchor, self.every_row if row_on is None else row_on],
                  outputs=[jacp, jacr])

    def site_index(self, sites: Sequence[str | int] | None) -> np.ndarray:
        if sites is None:
            return np.arange(self.nsite, dtype=np.int32)
        if isinstance(sites, (str, int)):
            sites = [sites]
        ids = []
        for s in sites:
            if isinstance(s, str):
                if s not in self.site_names:
                    raise ValueError(f"sites: no site {s!r}; the model has {self.site_names}")
                ids.append(self.site_names.index(s))
            else:
                if not 0 <= int(s) < self.nsite:
                    raise ValueError(f"sites: index {s} out of range [0, {self.nsite})")
                ids.append(int(s))
        return np.asarray(ids, dtype=np.int32)

    # -- checked interface -----------------------------------------------------------------
    def _incoming(self, qpos):
        # Numpy goes to this model's device; Warp and torch arrays must already be there.
        return as_warp_2d(qpos, "qpos", self.nq, device=self.device)

    def forward(self, qpos):
        """FK of (B, nq) ``qpos`` -> FKBuffers of Warp arrays."""
        inc = self._incoming(qpos)
        out = self.buffers(inc.array.shape[0])
        self.launch_fk(inc.array, out)
        return inc, out

    def jacobians(self, qpos, sites=None):
        inc, out = self.forward(qpos)
        ids = self.site_index(sites)
        B = inc.array.shape[0]
        jacp = wp.zeros((B, len(ids), 3, self.nv), dtype=float, device=self.device)
        jacr = wp.zeros((B, len(ids), 3, self.nv), dtype=float, device=self.device)
        self.launch_jacobians(out, wp.array(ids, dtype=int, device=self.device), jacp, jacr)
        return inc, jacp, jacr


def _kinematics_for(robot, qpos, device) -> Kinematics:
    """A cached Kinematics on the device the call resolves to (see as_warp_2d)."""
    model = robot.model if hasattr(robot, "model") else robot
    if not isinstance(model, mujoco.MjModel):
        raise ValueError("robot: expected a hmg_warp.robot.G1 or a mujoco.MjModel, "
                         f"got {type(robot).__name__}")
    inc = as_warp_2d(qpos, "qpos", model.nq, device=device)
    cache = getattr(robot, "_hmg_kin_cache", None)
    if cache is None:
        cache = {}
        try:
            robot._hmg_kin_cache = cache
        except AttributeError:  # an MjModel takes no new attributes: keep a module cache
            cache = _MODEL_CACHE.setdefault(id(model), {})
    key = str(inc.device)
    if key not in cache:
        cache[key] = Kinematics(robot, inc.device)
    return cache[key], inc


_MODEL_CACHE: dict[int, dict[str, Kinematics]] = {}


def fk(robot, qpos, device=None):
    """World poses of every body: (body_pos (B, nbody, 3), body_quat (B, nbody, 4) wxyz)."""
    kin, inc = _kinematics_for(robot, qpos, device)
    out = kin.buffers(inc.array.shape[0])
    kin.launch_fk(inc.array, out)
    return inc.out(_flat(out.body_pos)), inc.out(_flat(out.body_quat))


def fk_sites(robot, qpos, device=None):
    """World poses of every site: (site_pos (B, nsite, 3), site_quat (B, nsite, 4) wxyz)."""
    kin, inc = _kinematics_for(robot, qpos, device)
    out = kin.buffers(inc.array.shape[0])
    kin.launch_fk(inc.array, out)
    return inc.out(_flat(out.site_pos)), inc.out(_flat(out.site_quat))


def site_jacobians(robot, qpos, sites=None, device=None):
    """(jacp, jacr), each (B, S, 3, nv): d(site position)/dqvel and d(site rotation)/dqvel.

    Same convention as ``mujoco.mj_jacSite`` (free-joint angular dofs in the body frame).
    ``sites``: names or ids (default: all sites).
    """
    kin, inc = _kinematics_for(robot, qpos, device)
    ids = kin.site_index(sites)
    B = inc.array.shape[0]
    out = kin.buffers(B)
    kin.launch_fk(inc.array, out)
    jacp = wp.zeros((B, len(ids), 3, kin.nv), dtype=float, device=kin.device)
    jacr = wp.zeros((B, len(ids), 3, kin.nv), dtype=float, device=kin.device)
    kin.launch_jacobians(out, wp.array(ids, dtype=int, device=kin.device), jacp, jacr)
    return inc.out(jacp), inc.out(jacr)


def _flat(a: wp.array) -> wp.array:
    """View a (B, N) array of vectors as (B, N, W) floats (no copy)."""
    return a.view(float)
