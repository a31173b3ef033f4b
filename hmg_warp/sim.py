"""Batched physics: a mujoco-warp model and data over ``nworld`` worlds on one Warp device.

On CUDA devices the physics steps of one :meth:`Sim.step` call (and the pre-step hooks,
e.g. a controller kernel) are captured once in a CUDA graph and replayed; on the CPU device
the same launches run uncaptured. Sizes are per world: ``nconmax`` contacts (pooled across
worlds) and ``njmax`` constraint rows (strict); never pass nworld-scaled values.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import mujoco
import mujoco_warp as mjw
import numpy as np
import warp as wp

__all__ = ["SimCfg", "Sim"]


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
                import torch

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
