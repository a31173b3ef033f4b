"""mujoco-warp on the CPU device against plain MuJoCo, on the G1 scene."""

import mujoco
import numpy as np
import pytest

from conftest import CPU
from hmg_warp.scene import g1_scene
from hmg_warp.sim import Sim, SimCfg


def test_mujoco_warp_matches_mujoco_over_100_steps(g1_legged):
    """nworld=4 worlds from different perturbed stand poses, 100 steps (0.5 s, feet in contact)."""
    mjm = g1_scene(g1_legged)
    rng = np.random.default_rng(0)
    q0 = np.tile(mjm.key("stand").qpos, (4, 1))
    q0[:, 7:] += rng.normal(0.0, 0.02, (4, mjm.nq - 7))
    q0 = q0.astype(np.float32).astype(np.float64)  # the same start in both
    sim = Sim(mjm, SimCfg(nworld=4, device=CPU))
    sim.reset(qpos=q0)
    refs = []
    for w in range(4):
        d = mujoco.MjData(mjm)
        mujoco.mj_resetDataKeyframe(mjm, d, mjm.key("stand").id)
        d.qpos[:] = q0[w]
        refs.append(d)
    worst = 0.0
    for _ in range(100):
        sim.step()
        for d in refs:
            mujoco.mj_step(mjm, d)
        worst = max(worst, float(np.abs(sim.qpos.numpy() - np.stack([d.qpos for d in refs])).max()))
    assert all(d.ncon > 0 for d in refs)  # the feet were in contact: contacts were compared too
    assert worst < 1e-4, f"max |qpos - qpos_ref| over 100 steps = {worst:.2e}"
    assert sim.steps_taken == 100


def test_sim_rejects_world_scaled_sizes(g1_legged):
    mjm = g1_scene(g1_legged)
    with pytest.raises(ValueError, match="SimCfg.njmax=.*per world"):
        Sim(mjm, SimCfg(nworld=4, njmax=4096 * 256, device=CPU))
    sim = Sim(mjm, SimCfg(nworld=2, device=CPU))
    with pytest.raises(ValueError, match=r"qpos: expected shape \(2, 40\)"):
        sim.reset(qpos=np.zeros((3, 40)))
