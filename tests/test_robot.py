"""The G1 model: gains, groups, sites, keyframe, standing smoke test, floating base, hands."""

import math

import mujoco
import numpy as np
import pytest

from conftest import CPU
from hmg_warp.robot import ARM_JOINTS, JOINT_MOTOR, LEG_JOINTS, MOTORS, WAIST_JOINTS
from hmg_warp.scene import g1_scene, g1_scene_spec


def test_groups_and_sites(g1_legged, g1_floating):
    sizes = {"legs": 12, "waist": 3, "left_arm": 7, "right_arm": 7, "left_hand": 2, "right_hand": 2}
    for g, n in sizes.items():
        assert len(g1_legged.groups[g]) == n, g
        assert len(g1_floating.groups[g]) == (0 if g == "legs" else n), g
    for r in (g1_legged, g1_floating):
        m = r.model
        for name in ("left_hand", "right_hand", "left_foot", "right_foot"):
            assert r.site_id(name) >= 0
        # Groups never overlap and index the named joints.
        all_ids = np.concatenate([v for v in r.groups.values()])
        assert len(set(all_ids.tolist())) == len(all_ids)
        assert [m.joint(j).name for j in r.groups["waist"]] == list(WAIST_JOINTS)
        assert [m.joint(j).name for j in r.groups["left_arm"]] == list(ARM_JOINTS["left"])
        assert len(r.group_actuator["left_hand"]) == 1 and len(r.group_actuator["right_hand"]) == 1
    assert g1_legged.model.nu == 29 + 2
    assert g1_floating.model.nu == 17 + 2 + 8
    assert g1_legged.model.jnt_type[g1_legged.groups["base"][0]] == mujoco.mjtJoint.mjJNT_FREE


def test_gains_follow_the_motor_classes(g1_legged):
    m = g1_legged.model
    limits = set()
    for name in LEG_JOINTS + WAIST_JOINTS + ARM_JOINTS["left"] + ARM_JOINTS["right"]:
        wn = 2 * math.pi * (10.0 if name in LEG_JOINTS else 20.0)  # legs 10 Hz, waist and arms 20 Hz
        motor = MOTORS[JOINT_MOTOR[name]]
        a = m.actuator(name.removesuffix("_joint"))
        j = m.joint(name)
        armature = m.dof_armature[j.dofadr[0]]
        assert armature == pytest.approx(motor.armature, rel=1e-9)
        assert a.gainprm[0] == pytest.approx(armature * wn ** 2, rel=1e-9)  # kp
        assert a.biasprm[1] == pytest.approx(-armature * wn ** 2, rel=1e-9)
        assert -a.biasprm[2] == pytest.approx(2 * 2.0 * armature * wn, rel=1e-9)  # damping ratio 2
        assert a.forcerange[1] == motor.effort_limit
        assert np.allclose(a.ctrlrange, m.jnt_range[j.id])
        limits.add(motor.effort_limit)
    assert limits == {25.0, 88.0, 139.0, 50.0, 5.0}
    assert MOTORS["5020"].armature == pytest.approx(0.139e-4 * (46 / 18 + 1) ** 2 * 4.5 ** 2
                                                    + 0.017e-4 * 4.5 ** 2 + 0.169e-4)
    assert m.opt.timestep == 0.005 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_stand_keyframe(g1_legged):
    m = g1_legged.model
    key = m.key("stand")
    assert key.qpos[2] == pytest.approx(0.76)
    assert key.qpos[m.joint("left_knee_joint").qposadr[0]] > 0.5  # knees bent
    mjm = g1_scene(g1_legged)
    d = mujoco.MjData(mjm)
    mujoco.mj_resetDataKeyframe(mjm, d, mjm.key("stand").id)
    mujoco.mj_kinematics(mjm, d)
    for foot in ("left_foot", "right_foot"):
        assert abs(d.site(foot).xpos[2]) < 0.01  # soles on the floor
    # Position actuators hold the keyframe pose.
    for a in g1_legged.group_actuator["legs"]:
        j = m.actuator_trnid[a, 0]
        assert key.ctrl[a] == pytest.approx(key.qpos[m.jnt_qposadr[j]])


def test_legged_drop_stays_finite_without_self_penetration(g1_legged):
    """2 s at the stand keyframe under PD only (no policy): finite, no self-penetration."""
    mjm = g1_scene(g1_legged)
    d = mujoco.MjData(mjm)
    mujoco.mj_resetDataKeyframe(mjm, d, mjm.key("stand").id)
    worst = 0.0
    for _ in range(400):
        mujoco.mj_step(mjm, d)
        assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
        for c in d.contact[:d.ncon]:
            if mjm.geom_bodyid[c.geom1] != 0 and mjm.geom_bodyid[c.geom2] != 0:  # robot-robot
                worst = min(worst, c.dist)
    assert worst > -0.005, f"self-penetration {worst * 1000:.1f} mm"


def test_floating_base_tracks_command(g1_floating):
    """[vx, vy, yaw_rate, z] commands tracked within 2 cm / 0.02 rad after 2 s (mujoco-warp, CPU)."""
    from hmg_warp.control import FloatingBaseController
    from hmg_warp.sim import Sim, SimCfg

    sim = Sim(g1_scene(g1_floating), SimCfg(nworld=3, device=CPU))
    sim.reset()
    ctl = FloatingBaseController(g1_floating, sim)
    ctl.reset_from_state()
    cmd = np.array([[0.5, 0.0, 0.0, 0.76], [0.3, -0.2, 0.8, 0.60], [-0.4, 0.3, -1.0, 0.50]])
    ctl.set_command(cmd)
    for _ in range(400):
        sim.step()
    T = 2.0

    def unicycle(vx, vy, w):  # exact pose after T at constant body velocity
        if abs(w) < 1e-12:
            return vx * T, vy * T
        s, c = math.sin(w * T), math.cos(w * T)
        return (vx * s + vy * (c - 1)) / w, (vx * (1 - c) + vy * s) / w

    ref = np.array([[*unicycle(*c[:3]), c[3], c[2] * T] for c in cmd])
    pose = ctl.base_pose()
    assert np.abs(pose[:, :3] - ref[:, :3]).max() < 0.02
    assert np.abs(pose[:, 3] - ref[:, 3]).max() < 0.02


def test_controller_rejects_bad_commands(g1_floating, g1_legged):
    from hmg_warp.control import FloatingBaseController
    from hmg_warp.sim import Sim, SimCfg

    sim = Sim(g1_scene(g1_floating), SimCfg(nworld=2, device=CPU))
    ctl = FloatingBaseController(g1_floating, sim)
    with pytest.raises(ValueError, match=r"cmd: expected shape \(2, 4\)"):
        ctl.set_command(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="floating G1"):
        FloatingBaseController(g1_legged, sim)


def _hand_frame(mjm, d, side):
    s = mjm.site(f"{side}_hand")
    return d.site(s.id).xpos.copy(), d.site(s.id).xmat.reshape(3, 3).copy()


def test_one_hand_holds_a_drill_sized_load(g1_floating):
    """A 1.5 kg handle (4 cm diameter) squeezed by one hand stays in it for 1.5 s."""
    spec = g1_scene_spec(g1_floating)
    mjm0 = spec.compile()
    d0 = mujoco.MjData(mjm0)
    mujoco.mj_resetDataKeyframe(mjm0, d0, mjm0.key("stand").id)
    mujoco.mj_kinematics(mjm0, d0)
    pos, rot = _hand_frame(mjm0, d0, "right")
    handle = spec.worldbody.add_body(name="handle", pos=pos.tolist())
    handle.add_freejoint()
    # Cylinder axis along the hand's z: perpendicular to the fingers and to the jaw motion.
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.flatten())
    g = handle.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.02, 0.06, 0], quat=quat.tolist())
    g.mass = 1.5
    spec.delete(spec.keys[0])  # the keyframe's qpos no longer fits the model
    mjm = spec.compile()
    d = mujoco.MjData(mjm)
    key_q = mjm0.key("stand").qpos
    d.qpos[:mjm0.nq] = key_q
    d.qpos[mjm0.nq:mjm0.nq + 3] = pos
    d.qpos[mjm0.nq + 3:mjm0.nq + 7] = [1, 0, 0, 0]
    d.ctrl[:] = mjm0.key("stand").ctrl
    fa = mjm.joint("right_hand_finger_a_joint").qposadr[0]
    fb = mjm.joint("right_hand_finger_b_joint").qposadr[0]
    d.qpos[fa] = d.qpos[fb] = 0.03  # open wider than the handle
    d.ctrl[mjm.actuator("right_hand").id] = 0.0  # close
    for _ in range(300):
        mujoco.mj_step(mjm, d)
    mujoco.mj_kinematics(mjm, d)
    hand_pos, _ = _hand_frame(mjm, d, "right")
    assert np.linalg.norm(d.body("handle").xpos - hand_pos) < 0.03
    assert 0.015 < d.qpos[fa] < 0.025 and abs(d.qpos[fa] - d.qpos[fb]) < 2e-3  # closed on it, coupled


def test_palms_hold_a_2kg_box_squeezed_between_them(g1_floating):
    """The G1 palms (their geometry, friction, condim, solver options) squeezing a 2 kg box
    with 25 N each (a 5020 shoulder gives ~80 N at 0.3 m) keep it within 5 mm for 1.5 s.

    The arms are replaced by force-driven slides: holding a payload squarely is the
    joint controller's job (payload feed-forward), not the hand's.
    """
    m = g1_floating.model
    palm = m.geom("left_palm_collision")
    hx, hy, hz = palm.size
    mu = " ".join(str(v) for v in palm.friction)
    cone = "elliptic" if m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC else "pyramidal"
    plates = "".join(
        f'<body name="p{s}" pos="0 {sgn * (0.18 + hy)} 1"><joint name="p{s}_j" type="slide" axis="0 1 0"/>'
        f'<geom type="box" size="{hx} {hy} {hz}" condim="{palm.condim[0]}" priority="{palm.priority[0]}" '
        f'friction="{mu}" mass="0.5"/></body>' for s, sgn in (("l", 1), ("r", -1)))
    xml = (f'<mujoco><option timestep="{m.opt.timestep}" integrator="implicitfast" cone="{cone}" '
           f'impratio="{m.opt.impratio}"/><worldbody>{plates}'
           '<body name="box" pos="0.05 0 1"><freejoint/><geom type="box" size="0.12 0.18 0.1" mass="2"/>'
           '</body></worldbody><actuator><motor joint="pl_j"/><motor joint="pr_j"/></actuator></mujoco>')
    rig = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(rig)
    d.ctrl[:] = [-25.0, 25.0]  # squeeze
    for _ in range(300):
        mujoco.mj_step(rig, d)
    assert 1.0 - d.body("box").xpos[2] < 0.005
