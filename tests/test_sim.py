"""mujoco-warp on the CPU device against plain MuJoCo, on the G1 scene."""

import copy

import mujoco
import numpy as np
import pytest
import torch

from conftest import CPU
from hmg_warp.scene import g1_scene, g1_scene_spec, strip_visual_meshes
from hmg_warp.sim import RolloutSim, Sim, SimCfg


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


def test_rollout_sim_matches_mujoco_per_world(g1_legged):
    """RolloutSim (mujoco.rollout threads) against mj_step on each world's own model: a heavier
    pelvis in world 1, a pushed hand in world 2; the sensor-read arrays against MjData's."""
    spec = strip_visual_meshes(g1_scene_spec(g1_legged))
    floor = ("geom", "floor")
    sim = RolloutSim(spec, nworld=3, substeps=4, nthread=2, per_world_fields=("body_mass",),
                     contact_counts={"left_foot": (("body", "left_ankle_roll_link"), floor),
                                     "robot": (("subtree", "pelvis"), floor)})
    m = sim.mjm
    assert m.nmesh == 0 and m.nbuffer < 2e6  # the visual meshes are gone: thousands of models fit
    pelvis, hand = m.body("pelvis").id, m.body("left_wrist_yaw_link").id
    body_mass = sim.fields["body_mass"]
    body_mass[1, pelvis] += 2.0
    sim.xfrc_applied[2, hand, :3] = torch.tensor([0.0, 30.0, 0.0])
    refs, models = [], []
    for w in range(3):
        mw = copy.copy(m)
        mw.body_mass[:] = body_mass[w].double().numpy()
        d = mujoco.MjData(mw)
        mujoco.mj_resetDataKeyframe(mw, d, mw.key("stand").id)
        d.qpos[:] = sim.qpos[w].double().numpy()  # float32 start, as the sim's
        d.xfrc_applied[:] = sim.xfrc_applied[w].double().numpy()
        refs.append(d), models.append(mw)
    for _ in range(10):
        warm = sim.qacc_warmstart.double().numpy().copy()
        sim.step()
        qvel3 = []  # each world's velocity before its last substep
        for w, (mw, d) in enumerate(zip(models, refs)):
            d.ctrl[:] = sim.ctrl[0].double().numpy()
            d.qpos[:] = d.qpos.astype(np.float32)  # the sim keeps float32 state between steps
            d.qvel[:] = d.qvel.astype(np.float32)
            d.qacc_warmstart[:] = warm[w]  # the sim's warm start: its last qacc
            for k in range(4):
                if k == 3:
                    qvel3.append(d.qvel.copy())
                mujoco.mj_step(mw, d)
        ref_q = np.stack([d.qpos for d in refs])
        assert np.abs(sim.qpos.numpy() - ref_q).max() < 1e-4
    qacc = (np.stack([d.qvel for d in refs]) - np.stack(qvel3)) / 0.005
    assert np.abs(sim.qacc.numpy() - qacc).max() < 1e-1
    assert sim.qpos[1, 2] < sim.qpos[0, 2] + 1e-3  # the heavier pelvis sits no higher
    assert abs(float(sim.qpos[2, 1] - sim.qpos[0, 1])) > 1e-3  # the pushed world moved sideways
    assert (sim.contact_count[:, 0] > 0).all() and (sim.contact_count[:, 1] >= sim.contact_count[:, 0]).all()
    foot = m.site("left_foot").id
    assert np.abs(sim.site_xpos[:, foot].numpy() - np.stack([d.site_xpos[foot] for d in refs])).max() < 5e-3
    # A changed row is copied into its world's model only.
    assert models[1].body_mass[pelvis] == pytest.approx(float(sim.models[1].body_mass[pelvis]))
    assert sim.models[0].body_mass[pelvis] != sim.models[1].body_mass[pelvis]
    with pytest.raises(ValueError, match="per_world_fields: 'body_mas' is not"):
        RolloutSim(spec, nworld=1, per_world_fields=("body_mas",))
    with pytest.raises(ValueError, match="contact_counts.*kind 'site'"):
        RolloutSim(spec, nworld=1, contact_counts={"x": (("site", "left_foot"), floor)})
