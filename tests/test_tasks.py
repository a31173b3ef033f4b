"""The nine benchmark tasks, their USD props and the USD importer (CPU device)."""

import math

import mujoco
import numpy as np
import pytest
import torch

import hmg_warp.tasks as tasks
from conftest import CPU
from hmg_warp.props import DIMS, PROPS, author_all, prop_path
from hmg_warp.usd_import import add_usd


def test_props_are_authored_by_the_script(tmp_path):
    """assets_usd/ holds exactly what `python -m hmg_warp.props` writes."""
    for p in author_all(tmp_path):
        assert p.read_text() == prop_path(p.stem).read_text(), f"{p.name} differs; re-run python -m hmg_warp.props"


def test_importer_reads_bodies_masses_joints():
    spec = mujoco.MjSpec()
    for i, name in enumerate(PROPS):
        add_usd(spec, prop_path(name), name, pos=(2.0 * i, 0, 0))
    m = spec.compile()
    box = m.body("box")
    assert m.body_mass[box.id] == pytest.approx(DIMS["box"]["mass"])
    assert m.body_mass[m.body("cart").id] == pytest.approx(DIMS["cart"]["mass"])
    assert int(m.jnt_type[m.body("box").jntadr[0]]) == int(mujoco.mjtJoint.mjJNT_FREE)
    assert m.body("table").jntnum[0] == 0  # static
    j = m.joint("button_panel_Button_joint")
    assert int(j.type[0]) == int(mujoco.mjtJoint.mjJNT_SLIDE)
    np.testing.assert_allclose(j.range, [0.0, DIMS["button_panel"]["travel"]])
    assert j.stiffness[0] == pytest.approx(DIMS["button_panel"]["spring_n_m"])
    # Box geometry: one colliding box of the authored size; the drill's look mesh does not collide.
    g = [k for k in range(m.ngeom) if m.geom_bodyid[k] == box.id]
    np.testing.assert_allclose(2 * m.geom_size[g[0]], DIMS["box"]["size"], atol=1e-6)
    look = m.geom("drill_Look")
    assert look.contype[0] == 0 and look.conaffinity[0] == 0
    with pytest.raises(FileNotFoundError):
        add_usd(spec, "missing.usda", "x")


@pytest.mark.parametrize("embodiment", ["floating", "legged"])
def test_every_task_builds_steps_and_is_not_solved_at_reset(embodiment, g1_legged, g1_floating):
    robot = g1_legged if embodiment == "legged" else g1_floating
    assert len(tasks.names()) == 9
    for name in tasks.names():
        env = tasks.make(name, 2, CPU, embodiment, seed=0, robot=robot)
        env.reset()
        assert not env.success().any(), name
        for _ in range(3):
            env.sim.step()
        assert torch.isfinite(env.qpos).all(), name
    with pytest.raises(KeyError, match="unknown task"):
        tasks.make("fly", 1, CPU)


def _host_data(env, e):
    m = env.mjm
    d = mujoco.MjData(m)
    d.qpos[:] = env.sim.d.qpos.numpy()[e]
    if m.nmocap:
        d.mocap_pos[:] = env.sim.d.mocap_pos.numpy()[e]
        d.mocap_quat[:] = env.sim.d.mocap_quat.numpy()[e]
    mujoco.mj_forward(m, d)
    return m, d


@pytest.mark.parametrize("name", tasks.names())
def test_init_sampling_respects_ranges_and_never_interpenetrates(name, g1_floating):
    env = tasks.make(name, 8, CPU, "floating", seed=3, robot=g1_floating)
    layout = env.reset()
    rr = np.array(env.task.robot_ranges)
    assert (np.abs(layout["robot"][:, [0, 1, 3]]) <= rr + 1e-9).all()
    for p in env.task.placements:
        pose = layout[p.name]
        if p.on is None:
            dev = np.abs(pose[:, [0, 1, 3]] - np.array(p.xy_yaw))
            assert (dev <= np.array(p.ranges) + 1e-9).all(), p.name
        np.testing.assert_allclose(env.object_pos(p.name).numpy(), pose[:, :3], atol=1e-5)
    for e in range(env.num_envs):
        m, d = _host_data(env, e)
        for c in d.contact[:d.ncon]:
            assert c.dist > -2e-3, (name, e, m.geom(c.geom[0]).name, m.geom(c.geom[1]).name, c.dist)


def _set_free(env, name, pos, quat=(1.0, 0, 0, 0)):
    a = env._free_adr(name)
    env.qpos[:, a:a + 3] = torch.as_tensor(pos, dtype=torch.float32)
    env.qpos[:, a + 3:a + 7] = torch.as_tensor(quat, dtype=torch.float32)
    env.sim.kinematics()


def test_success_predicates_on_constructed_states(g1_floating):
    env = tasks.make("box_lift", 2, CPU, "floating", robot=g1_floating)
    env.reset()
    p = env.object_pos("box").clone()
    _set_free(env, "box", p + torch.tensor([0.0, 0.0, 0.2]))
    assert env.success().all()
    _set_free(env, "box", p + torch.tensor([0.0, 0.0, 0.22]), (0.0, 1.0, 0.0, 0.0))  # upside down on the table
    assert not env.success().any()

    env = tasks.make("push_button", 2, CPU, "floating", robot=g1_floating)
    env.reset()
    env.qpos[:, int(env.mjm.joint("button_panel_Button_joint").qposadr[0])] = 0.018
    assert env.success().all()

    env = tasks.make("push_shelf_forward", 2, CPU, "floating", robot=g1_floating)
    env.reset()
    p = env.object_pos("cart").clone()
    assert not env.success().any()
    p[:, :2] = env.target_zone
    _set_free(env, "cart", p)
    assert env.success().all()

    env = tasks.make("drill_pnp", 2, CPU, "floating", robot=g1_floating)
    env.reset()
    t2 = env.object_pos("table2").clone()
    _set_free(env, "drill", t2 + torch.tensor([0.0, 0.0, DIMS["table"]["height"]]))
    assert env.success().all()
    tilted = (math.cos(0.4), math.sin(0.4), 0.0, 0.0)  # 46 deg: not upright
    _set_free(env, "drill", t2 + torch.tensor([0.0, 0.0, DIMS["table"]["height"]]), tilted)
    assert not env.success().any()

    env = tasks.make("box_table_to_shelf", 2, CPU, "floating", robot=g1_floating)
    env.reset()
    s = env.object_pos("shelf").clone()
    d = DIMS["shelf"]
    _set_free(env, "box", s + torch.tensor([0.0, 0.0, d["boards"][1] + d["board_t"]]))
    assert env.success().all()

    env = tasks.make("pick_drill_from_holder", 2, CPU, "floating", robot=g1_floating)
    env.reset()
    p = env.object_pos("drill").clone()
    _set_free(env, "drill", p + torch.tensor([0.0, 0.0, 0.1]))
    assert not env.success().any()  # still inside the holder's walls + not lifted enough
    _set_free(env, "drill", p + torch.tensor([0.0, 0.0, 0.3]))
    assert env.success().all()


def test_skills_and_constraints_are_consistent():
    from hmg_warp.tasks.benchmark import TASKS

    for t in TASKS.values():
        names = {s.name for s in t.skills}
        places = {p.name for p in t.placements}
        for s in t.skills:
            assert s.eef in ("left_hand", "right_hand") and s.frame in places, (t.name, s)
        for a, b in t.precedence + t.concurrency:
            assert a in names and b in names, (t.name, a, b)
