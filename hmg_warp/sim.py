"""Batched physics: a mujoco-warp model and data over ``nworld`` worlds on one Warp device.

On CUDA devices the physics steps of one :meth:`Sim.step` call (and the pre-step hooks,
e.g. a controller kernel) are captured once in a CUDA graph and replayed; on the CPU device
the same launches run uncaptured. Sizes are per world: ``nconmax`` contacts (pooled across
worlds) and ``njmax`` constraint rows (strict); never pass nworld-scaled values.

:class:`RolloutSim` steps the same model with MuJoCo C on the CPU's cores (``mujoco.rollout``),
for training where there is no GPU: one thread per core (1 -> 2 threads: 303 -> 184 ms per
512-env locomotion step), 5.8-7.0x mujoco-warp's env-steps/s on a 2-core machine.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import copy
import os

import mujoco
import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp
from mujoco import rollout

__all__ = ["SimCfg", "Sim", "RolloutSim"]


@dataclass
class SimCfg:
    """Sizes and execution of a batched simulation."""

    nworld: int = 4
    nconmax: int = 64  # contacts per world (pooled across worlds)
    njmax: int = 256  # constraint rows per world (strict)
    device: str | None = None  # Warp device; None = Warp's default (CUDA if present)
    substeps: int = 1  # physics steps per Sim.step() call
    graph: bool = True  # capture each Sim.step() in a CUDA graph on CUDA devices
    # Model fields given one copy per world (domain randomisation), e.g. ("body_mass",);
    # every other field stays shared by all worlds.
    per_world_fields: tuple[str, ...] = ()


class Sim:
    """mujoco-warp over ``cfg.nworld`` copies of ``mjm``."""

    def __init__(self, mjm: mujoco.MjModel, cfg: SimCfg | None = None):
        cfg = cfg or SimCfg()
        for name in ("nworld", "substeps"):
            if getattr(cfg, name) < 1:
                raise ValueError(f"SimCfg.{name}={getattr(cfg, name)}: must be >= 1")
        for name in ("nconmax", "njmax"):
            if not 0 <= getattr(cfg, name) <= 100_000:
                raise ValueError(f"SimCfg.{name}={getattr(cfg, name)} is per world; "
                                 "use a per-world count (tens to hundreds), not nworld-scaled")
        self.mjm = mjm
        self.cfg = cfg
        self.device = wp.get_device(cfg.device)
        with wp.ScopedDevice(self.device):
            self.m = mjw.put_model(mjm, batch_sizes={f: cfg.nworld for f in cfg.per_world_fields})
            self.d = mjw.make_data(mjm, nworld=cfg.nworld, nconmax=cfg.nconmax, njmax=cfg.njmax)
        self._pre_step: list[Callable[[], None]] = []
        self._graph = None
        self.steps_taken = 0

    @property
    def nworld(self) -> int:
        return self.cfg.nworld

    @property
    def dt_s(self) -> float:
        return float(self.mjm.opt.timestep)

    # Views of the batched state (Warp arrays, (nworld, n)); write with .assign or kernels.
    @property
    def qpos(self) -> wp.array:
        return self.d.qpos

    @property
    def qvel(self) -> wp.array:
        return self.d.qvel

    @property
    def ctrl(self) -> wp.array:
        return self.d.ctrl

    def add_pre_step(self, fn: Callable[[], None]):
        """Run ``fn`` (kernel launches on fixed arrays) before every physics step."""
        self._pre_step.append(fn)
        self._graph = None

    def reset(self, qpos: np.ndarray | None = None, ctrl: np.ndarray | None = None,
              keyframe: str | None = "stand", worlds: np.ndarray | None = None):
        """Reset all worlds, or those of the index array ``worlds`` (the others keep their state):
        ``qpos``/``ctrl`` (nworld, n) or (n,), else the keyframe's values."""
        m = self.mjm
        key = m.key(keyframe) if keyframe is not None else None
        q = np.asarray(qpos if qpos is not None else (key.qpos if key is not None else m.qpos0), dtype=np.float32)
        u = np.asarray(ctrl if ctrl is not None else (key.ctrl if key is not None else np.zeros(m.nu)),
                       dtype=np.float32)
        q = np.broadcast_to(q, (self.nworld, m.nq)) if q.ndim == 1 else q
        u = np.broadcast_to(u, (self.nworld, m.nu)) if u.ndim == 1 else u
        if q.shape != (self.nworld, m.nq):
            raise ValueError(f"qpos: expected shape ({self.nworld}, {m.nq}) or ({m.nq},), got {q.shape}")
        if u.shape != (self.nworld, m.nu):
            raise ValueError(f"ctrl: expected shape ({self.nworld}, {m.nu}) or ({m.nu},), got {u.shape}")
        with wp.ScopedDevice(self.device):
            if worlds is None:
                mjw.reset_data(self.m, self.d)
                self.d.qpos.assign(np.ascontiguousarray(q))
                self.d.ctrl.assign(np.ascontiguousarray(u))
                self.steps_taken = 0
            else:
                w = np.asarray(worlds, np.int64)
                mask = np.zeros(self.nworld, bool)
                mask[w] = True
                mjw.reset_data(self.m, self.d, reset=wp.array(mask, dtype=bool))
                for dst, src in ((self.d.qpos, q), (self.d.ctrl, u)):
                    t = wp.to_torch(dst)
                    idx = torch.as_tensor(w, device=t.device)
                    t[idx] = torch.as_tensor(np.ascontiguousarray(src[w]), dtype=t.dtype, device=t.device)
            # (forward recomputes every world's derived quantities; the others' state is untouched)
            mjw.forward(self.m, self.d)

    def _advance(self):
        for _ in range(self.cfg.substeps):
            for fn in self._pre_step:
                fn()
            mjw.step(self.m, self.d)

    def step(self):
        """Advance every world by ``cfg.substeps`` physics steps."""
        with wp.ScopedDevice(self.device):
            if self.device.is_cuda and self.cfg.graph:
                if self._graph is None:
                    with wp.ScopedCapture(device=self.device) as cap:
                        self._advance()
                    self._graph = cap.graph
                wp.capture_launch(self._graph)
            else:
                self._advance()
        self.steps_taken += self.cfg.substeps

    def kinematics(self):
        """Recompute body/site poses of the current qpos (after a step they lag one step)."""
        with wp.ScopedDevice(self.device):
            mjw.kinematics(self.m, self.d)

    def recapture(self):
        """Drop the CUDA graph (call after replacing any array a captured launch reads)."""
        self._graph = None

    def contact_count(self) -> int:
        """Active contacts summed over all worlds (host sync; for logs, not the hot path)."""
        return int(self.d.nacon.numpy()[0])


_CONTACT_OBJ = {"body": mujoco.mjtObj.mjOBJ_BODY, "subtree": mujoco.mjtObj.mjOBJ_XBODY,
                "geom": mujoco.mjtObj.mjOBJ_GEOM}


class RolloutSim:
    """MuJoCo C over ``nworld`` worlds on the CPU, stepped by ``mujoco.rollout``'s thread pool.

    The state is float32 torch tensors (nworld, ...), as mujoco-warp's views are: ``qpos``,
    ``qvel``, ``ctrl`` and ``xfrc_applied`` (nworld, nbody, 6) are read and written between steps;
    after a step ``qacc`` (the last substep's velocity change over dt), ``actuator_force``,
    ``site_xpos`` (nworld, nsite, 3) and ``contact_count`` (nworld, len(contact_counts)) are
    those of the last substep's forward pass (before its integration, as mujoco-warp's arrays
    are), read from sensors that this class adds to the spec. ``contact_counts`` names pairs
    (("body"|"subtree"|"geom", name), (kind, name)) whose contacts are counted per world.

    Each world has its own MjModel (strip the spec's visual meshes first:
    :func:`hmg_warp.scene.strip_visual_meshes`); ``per_world_fields`` are float32 tensors
    (nworld, ...) over those models' fields, and a world whose row changed is copied into its
    model before the next step (a loop over the changed worlds only: the ones just reset). Each
    step's solver starts from ``qacc_warmstart``, the last step's ``qacc`` (zero it for a reset
    world; ``mujoco.rollout`` returns no warm start of its own).
    """

    def __init__(self, spec: mujoco.MjSpec, nworld: int, substeps: int = 1, nthread: int | None = None,
                 per_world_fields: tuple[str, ...] = (),
                 contact_counts: dict[str, tuple[tuple[str, str], tuple[str, str]]] | None = None,
                 keyframe: str | None = "stand"):
        for name, v in (("nworld", nworld), ("substeps", substeps), ("nthread", nthread or 1)):
            if v < 1:
                raise ValueError(f"RolloutSim {name}={v}: must be >= 1")
        spec = spec.copy()
        sens = mujoco.mjtSensor
        for i, site in enumerate(spec.sites):
            spec.add_sensor(name=f"_rs_site{i}", type=sens.mjSENS_FRAMEPOS, objtype=mujoco.mjtObj.mjOBJ_SITE,
                            objname=site.name)
        for i, act in enumerate(spec.actuators):
            spec.add_sensor(name=f"_rs_act{i}", type=sens.mjSENS_ACTUATORFRC, objtype=mujoco.mjtObj.mjOBJ_ACTUATOR,
                            objname=act.name)
        self.contact_names = tuple(contact_counts or {})
        found = 1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND)
        for i, (name, ((k1, n1), (k2, n2))) in enumerate((contact_counts or {}).items()):
            for k in (k1, k2):
                if k not in _CONTACT_OBJ:
                    raise ValueError(f"contact_counts[{name!r}]: kind {k!r}, expected one of {sorted(_CONTACT_OBJ)}")
            spec.add_sensor(name=f"_rs_con{i}", type=sens.mjSENS_CONTACT, objtype=_CONTACT_OBJ[k1], objname=n1,
                            reftype=_CONTACT_OBJ[k2], refname=n2, intprm=[found, 0, 1])
        self.mjm = m = spec.compile()
        for f in per_world_fields:
            if not isinstance(getattr(m, f, None), np.ndarray):
                raise ValueError(f"RolloutSim per_world_fields: {f!r} is not an MjModel array field "
                                 "(e.g. 'body_mass', 'geom_friction')")
        self.nworld, self.substeps = nworld, substeps
        nstate = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        if nstate != 1 + m.nq + m.nv + m.na:
            raise ValueError("RolloutSim: models with plugin or history state are not supported")
        self._qpos = slice(1, 1 + m.nq)
        self._qvel = slice(1 + m.nq, 1 + m.nq + m.nv)
        adr = lambda name, dim: slice(int(m.sensor(name).adr[0]), int(m.sensor(name).adr[0]) + dim)  # noqa: E731
        self._site = adr("_rs_site0", 3 * m.nsite) if m.nsite else slice(0, 0)
        self._act = adr("_rs_act0", m.nu) if m.nu else slice(0, 0)
        self._con = adr("_rs_con0", len(self.contact_names)) if self.contact_names else slice(0, 0)
        self._control_spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED
        self._x0 = np.zeros((nworld, nstate))
        self._u = np.zeros((nworld, 1, m.nu + 6 * m.nbody))
        self._state = np.zeros((nworld, substeps, nstate))
        self._sens = np.zeros((nworld, substeps, m.nsensordata))
        self.models = [copy.copy(m) for _ in range(nworld)] if per_world_fields else [m] * nworld
        self.datas = [mujoco.MjData(m) for _ in range(nthread or os.cpu_count() or 1)]
        z = lambda *shape: torch.zeros(nworld, *shape)  # noqa: E731
        self.qpos, self.qvel, self.qacc, self.ctrl = z(m.nq), z(m.nv), z(m.nv), z(m.nu)
        self.qacc_warmstart = z(m.nv)
        self.xfrc_applied, self.actuator_force = z(m.nbody, 6), z(m.nu)
        self.site_xpos, self.contact_count = z(m.nsite, 3), z(len(self.contact_names))
        self.fields = {f: torch.as_tensor(getattr(m, f), dtype=torch.float32).expand(nworld, *getattr(m, f).shape)
                       .clone() for f in per_world_fields}
        self._synced = {f: t.clone() for f, t in self.fields.items()}
        self.steps_taken = 0
        self.reset(keyframe)

    @property
    def dt_s(self) -> float:
        return float(self.mjm.opt.timestep)

    def reset(self, keyframe: str | None = "stand"):
        """Every world to the keyframe (or qpos0), at rest, with its forward pass computed."""
        m = self.mjm
        key = m.key(keyframe) if keyframe is not None else None
        self.qpos.copy_(torch.as_tensor(key.qpos if key is not None else m.qpos0))
        self.ctrl.copy_(torch.as_tensor(key.ctrl if key is not None else np.zeros(m.nu)))
        self.qvel.zero_()
        self.xfrc_applied.zero_()
        d = mujoco.MjData(m)
        d.qpos[:], d.ctrl[:] = self.qpos[0].numpy(), self.ctrl[0].numpy()
        mujoco.mj_forward(m, d)
        self.site_xpos.copy_(torch.as_tensor(d.site_xpos))
        self.actuator_force.copy_(torch.as_tensor(d.actuator_force))
        self.qacc.zero_()
        self.qacc_warmstart.zero_()
        self.steps_taken = 0

    def _sync_models(self):
        if not self.fields:
            return
        changed = torch.zeros(self.nworld, dtype=torch.bool)
        for f, t in self.fields.items():
            changed |= (t != self._synced[f]).flatten(1).any(1)
        for w in torch.nonzero(changed).flatten().tolist():
            for f, t in self.fields.items():
                getattr(self.models[w], f)[:] = t[w].numpy()
                self._synced[f][w] = t[w]

    def step(self):
        """Advance every world by ``substeps`` physics steps at constant ctrl and xfrc_applied."""
        self._sync_models()
        m, x0 = self.mjm, self._x0
        x0[:, self._qpos] = self.qpos.numpy()
        x0[:, self._qvel] = self.qvel.numpy()
        self._u[:, 0, :m.nu] = self.ctrl.numpy()
        self._u[:, 0, m.nu:] = self.xfrc_applied.reshape(self.nworld, -1).numpy()
        rollout.rollout(self.models, self.datas, x0, self._u, control_spec=self._control_spec,
                        nstep=self.substeps, initial_warmstart=self.qacc_warmstart.double().numpy(),
                        state=self._state, sensordata=self._sens, persistent_pool=True)
        last = self._state[:, -1]
        prev_qvel = self._state[:, -2, self._qvel] if self.substeps > 1 else x0[:, self._qvel]
        self.qacc.copy_(torch.from_numpy((last[:, self._qvel] - prev_qvel) / self.dt_s))
        self.qpos.copy_(torch.from_numpy(last[:, self._qpos]))
        self.qvel.copy_(torch.from_numpy(last[:, self._qvel]))
        self.qacc_warmstart.copy_(self.qacc)  # (184 -> 155 ms per 512-env policy step against a cold start)
        sens = self._sens[:, -1]
        self.site_xpos.copy_(torch.from_numpy(sens[:, self._site]).reshape(self.nworld, -1, 3))
        self.actuator_force.copy_(torch.from_numpy(sens[:, self._act]))
        self.contact_count.copy_(torch.from_numpy(sens[:, self._con]))
        self.steps_taken += self.substeps
