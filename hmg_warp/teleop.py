"""A scripted teleoperator that records source demonstrations through the hybrid action interface.

    python -m hmg_warp.teleop --task push_button --embodiment floating --out demos/

It drives what a person with a VR rig would: hand pose targets (turned into waist/arm joint
targets by the whole-body IK, torso + arms), a base velocity + height command (here from a
path follower), and hand open/close, at 50 Hz control (4 physics steps of 5 ms). Every step
records joint state, end-effector and object poses and the actions; the skill segmentation
comes from the script's phases. :func:`replay` runs recorded actions open-loop from the
recorded initial state and returns the task's success (the check every shipped demo passes).

Scripts exist for both embodiments of every task (see :data:`SCRIPTS`): the same script drives
the floating G1 (its base servoed to the command) and the legged one, whose legs walk by the
shipped RL leg policy (:class:`hmg_warp.locomotion.LocomotionPolicy`); the path follower closes
the loop on the measured pelvis pose either way, within looser tolerances when legged, and the
legged robot's reaches stream the hand targets through the IK every step.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

import hmg_warp.tasks as tasks
from hmg_warp.demos import Demo, save
from hmg_warp.poses import mats_to_quat, quat_conj, quat_mul, quat_rotate, yaw_quat
from hmg_warp.robot import FINGER_OPEN_M, PALM_HALF_M, STAND_HEIGHT_M
from hmg_warp.sim import SimCfg

__all__ = ["Recorder", "replay", "record", "SCRIPTS"]

CONTROL_HZ = 50.0
SUBSTEPS = 4
_HAND_REST_M = 0.02  # the opening of a hand that is not grasping


class Recorder:
    """One env of a task on the CPU device, driven by hybrid actions and recorded."""

    def __init__(self, task: str, embodiment: str = "floating", seed: int = 0, leg_policy: str | None = None):
        from hmg_warp.observe import HybridActuator, StateReader

        self.env = tasks.make(task, 1, "cpu", embodiment, seed=seed,
                              sim_cfg=SimCfg(nworld=1, device="cpu", substeps=SUBSTEPS, nconmax=128, njmax=512))
        self.env.reset()
        env, m, r = self.env, self.env.mjm, self.env.robot
        self.obs = obs = StateReader(env)
        self.act = HybridActuator(env, leg_policy)  # the generator's and the evaluation's action path
        self.act.reset()
        self.upper_qadr = obs.upper_qadr
        self.joint_qadr, self.joint_dof = obs.joint_qadr_t.numpy(), obs.joint_dof_t.numpy()  # the demo's joints
        self.sites = [r.site_id(s) for s in ("left_hand", "right_hand")]
        self.init_qpos = env.sim.d.qpos.numpy()[0].astype(np.float64).copy()
        self.init_mocap = (env.sim.d.mocap_pos.numpy()[0].copy(), env.sim.d.mocap_quat.numpy()[0].copy()) \
            if m.nmocap else (None, None)
        self.upper = self.init_qpos[self.upper_qadr].copy()
        self.hands = np.full(2, _HAND_REST_M)
        self.command = np.array([0.0, 0.0, 0.0, STAND_HEIGHT_M])
        self.hold = None  # legged: the follower that keeps the base at its last goal between walks
        # legged: the hand targets (world) the last streamed step commanded, and the base pose
        # they were mapped through; dropped when the upper body is commanded otherwise
        self.streamed: tuple[dict, np.ndarray] | None = None
        self.rows: dict[str, list] = {k: [] for k in ("time", "joint_pos", "joint_vel", "base_pose", "left_hand",
                                                     "right_hand", "upper_body", "base_command", "hands")}
        self.objects = {p.name: [] for p in env.task.placements}
        self.t = 0

    # -- state -------------------------------------------------------------------------------
    def qpos(self) -> np.ndarray:
        return self.env.sim.d.qpos.numpy()[0]

    def base_pose(self) -> np.ndarray:
        """x, y, yaw, z of the base (the pelvis on the legged G1)."""
        return self.obs.base_pose()[0].numpy().astype(np.float64)

    def site_pos(self, name: str) -> np.ndarray:
        return self.env.sim.d.site_xpos.numpy()[0, self.env.robot.site_id(name)].astype(np.float64)

    # -- one control step --------------------------------------------------------------------
    def step(self, upper=None, command=None, hands=None):
        if upper is not None:
            self.upper = np.asarray(upper, np.float64)
            self.streamed = None
        if command is not None:
            self.command = np.asarray(command, np.float64)
        elif self.hold is not None:  # the operator steps back onto the spot the robot drifted from
            cmd, _ = self.hold.command(self.base_pose()[None].astype(np.float32))
            self.command = np.r_[np.asarray(cmd, np.float64)[0, :3], self.command[3]]
        if hands is not None:
            self.hands = np.asarray(hands, np.float64)
        env, d = self.env, self.env.sim.d
        d_np = {"qpos": d.qpos.numpy()[0], "qvel": d.qvel.numpy()[0]}
        self.rows["time"].append(self.t / CONTROL_HZ)
        self.rows["joint_pos"].append(d_np["qpos"][self.joint_qadr].copy())
        self.rows["joint_vel"].append(d_np["qvel"][self.joint_dof].copy())
        self.rows["base_pose"].append(self.base_pose())
        xpos, xmat = d.site_xpos.numpy()[0], d.site_xmat.numpy()[0]
        quats = mats_to_quat(xmat[self.sites])
        for k, s in enumerate(("left_hand", "right_hand")):
            self.rows[s].append(np.r_[xpos[self.sites[k]], quats[k]])
        bx, bq = d.xpos.numpy()[0], d.xquat.numpy()[0]
        for name in self.objects:
            b = env.body_id[name]
            self.objects[name].append(np.r_[bx[b], bq[b]])
        self.rows["upper_body"].append(self.upper.copy())
        self.rows["base_command"].append(self.command.copy())
        self.rows["hands"].append(self.hands.copy())
        apply_actions(self, self.upper, self.command, self.hands)
        self.t += 1

    def demo(self, skills, precedence=(), concurrency=()) -> Demo:
        R = {k: np.asarray(v, np.float64) for k, v in self.rows.items()}
        return Demo(task=self.env.task.name, embodiment=self.env.embodiment, time=R["time"],
                    init_qpos=self.init_qpos, joint_pos=R["joint_pos"], joint_vel=R["joint_vel"],
                    base_pose=R["base_pose"], eef={"left_hand": R["left_hand"], "right_hand": R["right_hand"]},
                    objects={k: np.asarray(v, np.float64) for k, v in self.objects.items()},
                    upper_body=R["upper_body"], base_command=R["base_command"], hands=R["hands"],
                    skills=list(skills), precedence=list(precedence), concurrency=list(concurrency),
                    init_mocap_pos=self.init_mocap[0], init_mocap_quat=self.init_mocap[1], control_hz=CONTROL_HZ)


def apply_actions(rec, upper, command, hands):
    """Hybrid action -> controls (upper body through the gravity-compensating joint
    controller), then one control step of physics."""
    t = lambda a: torch.as_tensor(np.asarray(a, np.float32))[None]  # noqa: E731
    rec.act.apply(t(upper), t(hands), t(command))


def replay(demo: Demo, seed: int = 0, leg_policy: str | None = None) -> bool:
    """Open-loop replay of ``demo``'s actions from its initial state; True if the task succeeds."""
    return bool(replayed(demo, seed, leg_policy).env.success()[0])


def replayed(demo: Demo, seed: int = 0, leg_policy: str | None = None) -> Recorder:
    """A fresh recorder's env after ``demo``'s actions, replayed open-loop from its initial state
    (legged: through ``leg_policy``, the one it was recorded with, from a fresh history)."""
    rec = Recorder(demo.task, demo.embodiment, seed=seed, leg_policy=leg_policy)
    env = rec.env
    env.sim.d.qpos.assign(demo.init_qpos[None].astype(np.float32))
    env.sim.d.qvel.zero_()
    if demo.init_mocap_pos is not None:
        env.sim.d.mocap_pos.assign(demo.init_mocap_pos[None].astype(np.float32))
        env.sim.d.mocap_quat.assign(demo.init_mocap_quat[None].astype(np.float32))
    env.sim.kinematics()
    rec.act.reset()
    for t in range(demo.num_samples):
        apply_actions(rec, demo.upper_body[t], demo.base_command[t], demo.hands[t])
    env.sim.kinematics()
    return rec


# -- scripts --------------------------------------------------------------------------------------
def _walk_to(rec: Recorder, goal_xy_yaw, max_s: float = 12.0, height: float = STAND_HEIGHT_M):
    """Base command from a straight-line path and the follower until the goal pose is reached
    (the pelvis at ``height``)."""
    from hmg_warp.planning import BasePathFollower, FollowerCfg

    start = rec.base_pose()
    goal = np.r_[goal_xy_yaw, height]
    goal[2] = start[2] + np.arctan2(np.sin(goal[2] - start[2]), np.cos(goal[2] - start[2]))
    path = np.linspace(start, goal, 40)[None].astype(np.float32)
    # (the generator's tolerances: the leg policy steps about its goal, the servoed base does not)
    # (legged: an operator walks the robot gently, well inside the policy's command box)
    tol = (FollowerCfg(vx=(-0.3, 0.5), vy_max=0.25, yaw_rate_max=0.5) if rec.act.legged
           else FollowerCfg(tol_pos_m=0.02, tol_yaw_rad=0.03))
    f = BasePathFollower(path, tol, device="cpu")
    for _ in range(int(max_s * CONTROL_HZ)):
        cmd, done = f.command(rec.base_pose()[None].astype(np.float32))
        if done[0]:
            break
        rec.step(command=cmd[0])
    rec.hold = f if rec.act.legged else None
    rec.command = np.array([0.0, 0.0, 0.0, height])
    for _ in range(int(0.5 * CONTROL_HZ)):  # settle
        rec.step()


def _base_motion(b0, b1, with_z: bool = True):
    """Functions carrying a world point and a world orientation (wxyz) fixed to the base from
    base pose ``b0`` (x, y, yaw, z) to ``b1``: the planar move, and the height change ``with_z``."""
    dyaw = b1[2] - b0[2]
    c, s = np.cos(dyaw), np.sin(dyaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    dq = torch.as_tensor(yaw_quat(dyaw))
    shift = np.r_[b1[:2], b1[3] - b0[3] if with_z else 0.0]
    move = lambda p: rot @ (np.asarray(p) - np.r_[b0[:2], 0.0]) + shift  # noqa: E731
    turn = lambda q: quat_mul(dq, torch.as_tensor(np.asarray(q, np.float64))).numpy()  # noqa: E731
    return move, turn


def _site_quat(rec: Recorder, site: str) -> np.ndarray:
    return mats_to_quat(rec.env.sim.d.site_xmat.numpy()[0][rec.env.robot.site_id(site)][None])[0].astype(np.float64)


def _reach_all(rec: Recorder, ik, targets: dict, seconds: float, corrections: int = 6, along=None, aims=None,
               quats=None, rot_weight: float = 0.0, fix_rot: bool = False, hold: float = 0.5, until=None):
    """Move every site of ``targets`` ({site: position}) there at once: the IK solution's joint
    targets, interpolated over ``seconds`` (legged: the hand targets streamed, :func:`_stream`), then up to ``corrections`` corrections of the
    commanded hand targets by the remaining error (as an operator closes the loop by eye: the
    arms' PD joints sag under gravity and give under contact). ``quats`` ({site: wxyz}, default
    identity) are the hand orientations, weighted by ``rot_weight`` in the IK; with ``fix_rot``
    the commanded orientation is corrected too, until every hand is within 1.5 degrees.
    ``along`` ({site: unit vector}): a direction in which the error is not corrected (pushing
    into a contact); ``aims`` ({site: position}, {site: wxyz}): the first commanded targets
    (default: the targets); ``until`` (legged only): a predicate of the recorder that ends the
    reach as soon as it holds (the operator sees the button light up). Returns the last commanded
    (positions, orientations)."""
    sites = list(targets)
    goal_q = {k: np.asarray(quats[k] if quats and quats.get(k) is not None else (1.0, 0.0, 0.0, 0.0), np.float64)
              for k in sites}
    pos = {k: np.asarray(targets[k], np.float64) for k in sites}
    aim_p = {k: (pos[k] if aims is None else np.asarray(aims[0][k], np.float64)).copy() for k in sites}
    aim_q = {k: (goal_q[k] if aims is None or aims[1] is None else np.asarray(aims[1][k], np.float64)).copy()
             for k in sites}
    for k in range(corrections + 1):
        n = max(1, int((seconds if k == 0 else 0.5) * CONTROL_HZ))
        if rec.act.legged:
            if _stream(rec, ik, aim_p, aim_q, n, int(hold * CONTROL_HZ), rot_weight, until):
                break
        else:
            q = rec.qpos()[None, : rec.env.robot.nq].astype(np.float64)
            q[0, rec.upper_qadr] = rec.upper  # solve from the commanded posture
            sol = ik.solve(q, {s: {"pose": np.r_[aim_p[s], aim_q[s]][None], "rot_weight": rot_weight} for s in sites},
                           free=("arms", "waist"))
            goal = sol.q[0, rec.upper_qadr]
            start = rec.upper.copy()
            for i in range(1, n + 1):
                a = 0.5 - 0.5 * np.cos(np.pi * i / n)
                rec.step(upper=start + a * (goal - start))
            for _ in range(int(hold * CONTROL_HZ)):  # let the arms settle before judging the error
                rec.step()
        err, fix = {}, {}
        for s in sites:
            err[s] = pos[s] - rec.site_pos(s)
            if along is not None and s in along:
                err[s] = err[s] - np.dot(err[s], along[s]) * along[s]
            fix[s] = quat_mul(torch.as_tensor(goal_q[s]), quat_conj(torch.as_tensor(_site_quat(rec, s))))
        rot_ok = (not fix_rot) or all(2.0 * np.arccos(min(1.0, abs(float(f[0])))) < np.radians(1.5)
                                      for f in fix.values())
        if rot_ok and all(np.linalg.norm(e) < 0.005 for e in err.values()):
            break
        for s in sites:
            aim_p[s] = aim_p[s] + err[s]
            if fix_rot:
                aim_q[s] = quat_mul(fix[s], torch.as_tensor(aim_q[s])).numpy()
                aim_q[s] /= np.linalg.norm(aim_q[s])
    return aim_p, aim_q


def _stream(rec: Recorder, ik, aim_p: dict, aim_q: dict, n: int, hold: int, rot_weight: float,
            until=None) -> bool:
    """The legged operator's reach: the hands' world targets move from where the hands are to
    the aims over ``n`` steps (then stay ``hold`` more), and every step the IK's tracking path
    maps them through the measured pelvis pose to torso and arm targets, as a VR rig streams the
    operator's hands. The leg policy lets the pelvis sway and turn under a raised arm; a posture
    solved once would carry the hand along with it. True if ``until(rec)`` ended it early."""
    nq = rec.env.robot.nq
    p0 = {s: rec.site_pos(s) for s in aim_p}
    q0 = {s: _site_quat(rec, s) for s in aim_p}
    if rec.streamed is not None:  # start from where the hands are commanded, not where they are
        last, b0 = rec.streamed  # (a squeeze or a press pushes them short: starting from the
        move, turn = _base_motion(b0, rec.base_pose())  # measured hands would release it)
        for s in aim_p:
            if s in last:
                p0[s], q0[s] = move(last[s][0]), turn(last[s][1])
    ik.reset_tracking()
    for i in range(1, n + hold + 1):
        a = 0.5 - 0.5 * np.cos(np.pi * min(i, n) / n)
        targets = {}
        for s in aim_p:
            qa, qb = q0[s], aim_q[s] * np.sign(np.dot(q0[s], aim_q[s]) or 1.0)
            quat = (1.0 - a) * qa + a * qb  # (normalised lerp: the hand turns little within a reach)
            targets[s] = {"pose": np.r_[p0[s] + a * (aim_p[s] - p0[s]), quat / np.linalg.norm(quat)][None],
                          "rot_weight": rot_weight}
        q = rec.qpos()[None, :nq].astype(np.float64)
        q[0, rec.upper_qadr] = rec.upper  # the measured base and legs, the commanded upper body
        base = rec.base_pose()
        sol, _, _ = ik.track(q, targets)
        kept = {}  # (hands not in this reach keep theirs, carried to this base pose)
        if rec.streamed is not None:
            move, turn = _base_motion(rec.streamed[1], base)
            kept = {s: (move(p), turn(q)) for s, (p, q) in rec.streamed[0].items() if s not in targets}
        rec.step(upper=np.asarray(sol)[0, rec.upper_qadr])
        rec.streamed = ({**kept, **{s: (t["pose"][0, :3], t["pose"][0, 3:]) for s, t in targets.items()}}, base)
        if until is not None and until(rec):
            return True
    return False


def _reach(rec: Recorder, ik, site: str, target_pos, seconds: float, corrections: int = 6, along=None,
           aim=None, quat=None, rot_weight: float = 0.0, until=None):
    """:func:`_reach_all` for one hand, position corrected only. Returns the last aim."""
    aims = None if aim is None else ({site: aim}, None)
    p, _ = _reach_all(rec, ik, {site: target_pos}, seconds, corrections, None if along is None else {site: along},
                      aims, {site: quat}, rot_weight, until=until)
    return p[site]


def script_push_button(rec: Recorder) -> Demo:
    from hmg_warp.ik import IKCfg, WholeBodyIK

    env = rec.env
    panel = env.layout["button_panel"][0]
    px, py, yaw = panel[0], panel[1], panel[3]
    c, s = np.cos(yaw), np.sin(yaw)
    from hmg_warp.props import DIMS

    d = DIMS["button_panel"]
    front = np.array([px, py, d["panel_z"]]) + np.array([c, s, 0]) * (-d["panel"][0] / 2 - d["button_len"])
    # Stand 0.45 m in front of the button, offset so the right hand is in line with it.
    normal = np.array([c, s, 0.0])
    side = np.array([-s, c, 0.0])
    stand = front - 0.42 * normal + 0.2 * side
    _walk_to(rec, np.r_[stand[:2], yaw])
    ik = WholeBodyIK(env.robot, IKCfg(), device="cpu")
    t0 = rec.t
    rec.hands = np.zeros(2)  # close the hands: press with the fingertips
    pre = 0.12
    aim = _reach(rec, ik, "right_hand", front - pre * normal, 1.5)
    if rec.act.legged:
        # The streamed hand holds its target, and the leg policy gives way to the push: pressing
        # on past the button's stop walks the robot backwards (the arm reaching after the target)
        # until it falls, so the operator stops once the button is 90% in (success is 60%).
        pressed = lambda r: float(r.env.joint_q("button_panel_Button_joint")[0]) >= 0.9 * d["travel"]  # noqa: E731
        _reach(rec, ik, "right_hand", front + d["travel"] * normal, 1.0, corrections=2, along=normal,
               aim=aim + (pre + d["travel"]) * normal, until=pressed)
    else:
        _reach(rec, ik, "right_hand", front + 0.03 * normal, 1.0, corrections=2, along=normal,
               aim=aim + (pre + 0.03) * normal)
        for _ in range(int(0.4 * CONTROL_HZ)):
            rec.step()
    return rec.demo([{"name": "press", "eef": "right_hand", "frame": "button_panel", "start": t0, "end": rec.t}])


def script_push_shelf_forward(rec: Recorder) -> Demo:
    """Walk up to the cart, put both fists on the middle of its push plate, walk it forward
    into the target zone (the operator watches the cart and stops in the zone)."""
    from hmg_warp.ik import IKCfg, WholeBodyIK
    from hmg_warp.props import DIMS

    env = rec.env
    cart = env.layout["cart"][0]
    d = DIMS["cart"]
    yaw = cart[3]
    c, s = np.cos(yaw), np.sin(yaw)
    fwd, side = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    edge = np.array([cart[0], cart[1], d["top_z"] + d["base"][2] + d["plate"][2] / 2]) - fwd * d["base"][0] / 2
    _walk_to(rec, np.r_[(edge - 0.42 * fwd)[:2], yaw])
    ik = WholeBodyIK(env.robot, IKCfg(), device="cpu")
    t0 = rec.t
    rec.hands = np.zeros(2)
    # Both fists at once: reaching one after the other, the second solve (waist free) dropped
    # the first fist 20 cm, below the plate.
    _reach_all(rec, ik, {site: edge - 0.08 * fwd + sgn * 0.18 * side
                         for site, sgn in (("left_hand", 1.0), ("right_hand", -1.0))}, 1.0)
    zone = env.target_zone[0].numpy().astype(np.float64)
    for _ in range(int(12 * CONTROL_HZ)):
        p = env.object_pos("cart")[0].numpy()[:2]
        left = np.dot(zone - p, fwd[:2])
        if left < 0.03:
            break
        rec.step(command=np.array([min(0.3, 0.6 * left + 0.05), 0.0, 0.0, STAND_HEIGHT_M]))
    for _ in range(int(1.0 * CONTROL_HZ)):
        rec.step(command=np.array([0.0, 0.0, 0.0, STAND_HEIGHT_M]))
    return rec.demo([{"name": "push_left", "eef": "left_hand", "frame": "cart", "start": t0, "end": rec.t},
                     {"name": "push_right", "eef": "right_hand", "frame": "cart", "start": t0, "end": rec.t}],
                    concurrency=[("push_left", "push_right")])


def _to_world(base, local):
    """A point given in the base's heading frame (x forward, y left, z absolute) -> world."""
    c, s = np.cos(base[2]), np.sin(base[2])
    return np.array([base[0] + c * local[0] - s * local[1], base[1] + s * local[0] + c * local[1], local[2]])


def _grasp_drill(rec: Recorder, ik, heading: float, stand_back: float = 0.45, side: float = 0.18, via=()):
    """Raise the open right hand above table height (so the arm never sweeps under the table
    edge), walk up to the drill (legged: the walks, ``via`` included, with the arm down all the
    way to the stand point, the hand raised there), bring the hand in level with the heading from
    12 cm behind the handle, close on its middle. Returns (grip point, last aim, hand quaternion,
    segment start)."""
    from hmg_warp.props import DIMS

    d = DIMS["drill"]
    drill = rec.env.object_pos("drill")[0].numpy().astype(np.float64)
    handle = drill + np.array([0.0, 0.0, d["battery"][2] + 0.5 * d["handle"][2]])
    c, s = np.cos(heading), np.sin(heading)
    fwd, left = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    base = rec.base_pose()
    open_right = np.array([_HAND_REST_M, FINGER_OPEN_M])
    rec.hands = open_right
    stand = np.r_[(handle - stand_back * fwd + side * left)[:2], heading]
    walks = [np.asarray(w, np.float64) for w in via]  # detour waypoints (x, y, yaw)
    if rec.act.legged:  # (walk and turn with the arm down, raise it at the stand point)
        # Raised 0.3 m short with a step in after it, the demos the generator adapted knocked the
        # drill over in the skill (legged drill_lift, CPU, 4 envs x 2: 1/8 -> 7/8 with the arm
        # raised at the stand point); after drill_lift_obstacle's detour, 0.3 m back along the
        # heading lay in the shelf, and a 0.28 m sidestep with the arm raised ended 8 cm short.
        for w in walks + [stand]:
            _walk_to(rec, w, max_s=15.0)
        base, walks = rec.base_pose(), []
    # (0.3 m ahead, 0.3 m right: the sphere model keeps 12 mm between arm and torso there, so the
    # generator's planners start clear)
    _reach(rec, ik, "right_hand", _to_world(base, (0.3, -0.3, 0.9)), 1.0, quat=yaw_quat(base[2]),
           rot_weight=1.0, corrections=1)
    for w in walks:
        _walk_to(rec, w, max_s=15.0)
    _walk_to(rec, stand, max_s=15.0)
    t0 = rec.t
    quat = yaw_quat(heading)
    aim = _reach(rec, ik, "right_hand", handle - 0.12 * fwd, 1.5, quat=quat, rot_weight=1.0)
    aim = _reach(rec, ik, "right_hand", handle, 1.0, quat=quat, rot_weight=1.0, aim=aim + 0.12 * fwd, corrections=3)
    for _ in range(int(0.6 * CONTROL_HZ)):
        rec.step(hands=np.array([_HAND_REST_M, 0.0]))
    return handle, aim, quat, t0


def script_drill_lift(rec: Recorder) -> Demo:
    """Walk to the table, grasp the drill's handle with the right hand, lift it 22 cm."""
    from hmg_warp.ik import IKCfg, WholeBodyIK

    heading = rec.env.layout["table"][0][3]
    ik = WholeBodyIK(rec.env.robot, IKCfg(), device="cpu")
    handle, aim, quat, t0 = _grasp_drill(rec, ik, heading)
    up = np.array([0.0, 0.0, 0.22])
    _reach(rec, ik, "right_hand", handle + up, 1.5, quat=quat, rot_weight=1.0, aim=aim + up, corrections=3)
    for _ in range(int(1.0 * CONTROL_HZ)):
        rec.step()
    return rec.demo([{"name": "grasp", "eef": "right_hand", "frame": "drill", "start": t0, "end": rec.t}])


def script_drill_pnp(rec: Recorder) -> Demo:
    """Grasp the drill on table 1, lift it 12 cm, walk sideways to the same spot at table 2,
    lower it onto the top (1.5 cm above, the hand lets go and it drops upright), open, pull the
    hand back and up."""
    from hmg_warp.ik import IKCfg, WholeBodyIK

    env = rec.env
    t1, t2 = env.layout["table1"][0], env.layout["table2"][0]
    ik = WholeBodyIK(env.robot, IKCfg(), device="cpu")
    handle, aim, quat, t0 = _grasp_drill(rec, ik, t1[3])
    up = np.array([0.0, 0.0, 0.12])
    aim = _reach(rec, ik, "right_hand", handle + up, 1.2, quat=quat, rot_weight=1.0, aim=aim + up, corrections=2)
    grasp_end = rec.t
    # The handle's place point: its offset from table 1, carried to table 2 (same heading).
    c1, s1 = np.cos(t1[3]), np.sin(t1[3])
    rel = handle[:2] - t1[:2]
    local = np.array([c1 * rel[0] + s1 * rel[1], -s1 * rel[0] + c1 * rel[1]])
    place = _to_world(t2[[0, 1, 3]], np.r_[local, handle[2]])  # layout rows are (x, y, z, yaw)
    base = rec.base_pose()
    _walk_to(rec, np.r_[base[:2] + (place[:2] - handle[:2]), base[2] + (t2[3] - t1[3])])
    t1_place = rec.t
    fwd = np.array([np.cos(t2[3]), np.sin(t2[3]), 0.0])
    # The drill pitches forward in the grasp (its body is ahead of the handle): pitch the hand
    # back until the drill stands upright, as an operator would by eye.
    drop = np.array([0.0, 0.0, 0.015])
    pitch = 0.0
    aim = aim + (place - handle)
    for _ in range(3):
        u = quat_rotate(torch.as_tensor(env.object_quat("drill")[:1]), torch.tensor([[0.0, 0.0, 1.0]]))[0].numpy()
        tilt = np.arctan2(np.dot(u, fwd), u[2])
        if abs(tilt) < np.radians(3):
            break
        pitch -= tilt
        quat = quat_mul(torch.as_tensor(yaw_quat(t2[3])),
                        torch.tensor([np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0], dtype=torch.float64)).numpy()
        aim = _reach(rec, ik, "right_hand", place + up, 0.8, quat=quat, rot_weight=1.0, aim=aim, corrections=1)
    aim = _reach(rec, ik, "right_hand", place + drop, 1.2, quat=quat, rot_weight=1.0, aim=aim - up + drop,
                 corrections=2)
    # Let the table take the load (aim at where the hand is, 1 cm lower), so the arm does not
    # spring up when the fingers open; open; pull the hand straight back, then up.
    rest = rec.site_pos("right_hand") - np.array([0.0, 0.0, 0.01])
    _reach(rec, ik, "right_hand", rest, 1.0, quat=quat, rot_weight=1.0, corrections=0)
    for _ in range(int(0.6 * CONTROL_HZ)):
        rec.step(hands=np.array([_HAND_REST_M, FINGER_OPEN_M]))
    _reach(rec, ik, "right_hand", rest - 0.15 * fwd, 1.0, quat=quat, rot_weight=1.0, corrections=0)
    _reach(rec, ik, "right_hand", rest - 0.15 * fwd + np.array([0.0, 0.0, 0.12]), 0.8, quat=yaw_quat(t2[3]),
           rot_weight=1.0, corrections=0)
    for _ in range(int(1.0 * CONTROL_HZ)):
        rec.step()
    return rec.demo([{"name": "grasp", "eef": "right_hand", "frame": "drill", "start": t0, "end": grasp_end},
                     {"name": "place", "eef": "right_hand", "frame": "table2", "start": t1_place, "end": rec.t}],
                    precedence=[("grasp", "place")])


def script_pick_drill_from_holder(rec: Recorder) -> Demo:
    """Grasp the drill standing in its holder as in drill_lift, draw it straight up out of the
    walls (slowly, so it does not catch on them), then lift it clear."""
    from hmg_warp.ik import IKCfg, WholeBodyIK
    from hmg_warp.props import DIMS

    heading = rec.env.layout["table"][0][3]
    ik = WholeBodyIK(rec.env.robot, IKCfg(), device="cpu")
    handle, aim, quat, t0 = _grasp_drill(rec, ik, heading)
    out = np.array([0.0, 0.0, DIMS["holder"]["wall_h"] + 0.03])
    aim = _reach(rec, ik, "right_hand", handle + out, 1.5, quat=quat, rot_weight=1.0, aim=aim + out, corrections=3)
    up = np.array([0.0, 0.0, 0.2])
    _reach(rec, ik, "right_hand", handle + out + up, 1.2, quat=quat, rot_weight=1.0, aim=aim + up, corrections=2)
    for _ in range(int(1.0 * CONTROL_HZ)):
        rec.step()
    return rec.demo([{"name": "grasp", "eef": "right_hand", "frame": "drill", "start": t0, "end": rec.t}])


def script_drill_lift_obstacle(rec: Recorder) -> Demo:
    """drill_lift behind a shelf: raise the open hand, walk past the shelf's right end (the
    raised right arm on the far side of it), then on to the drill as in drill_lift."""
    from hmg_warp.ik import IKCfg, WholeBodyIK
    from hmg_warp.props import DIMS

    env = rec.env
    heading = env.layout["table"][0][3]
    ob = env.layout["obstacle"][0]
    c, s = np.cos(ob[3]), np.sin(ob[3])
    half = DIMS["obstacle_shelf"]["width"] / 2 + 0.5  # the shelf's half width and the robot's reach
    depth = DIMS["obstacle_shelf"]["depth"] / 2 + 0.45
    right = np.array([s, -c])  # the shelf's -y side, in the world
    fwd = np.array([c, s])
    via = [np.r_[ob[:2] + half * right - depth * fwd, ob[3]], np.r_[ob[:2] + half * right + depth * fwd, ob[3]]]
    ik = WholeBodyIK(env.robot, IKCfg(), device="cpu")
    handle, aim, quat, t0 = _grasp_drill(rec, ik, heading, via=via)
    up = np.array([0.0, 0.0, 0.22])
    _reach(rec, ik, "right_hand", handle + up, 1.5, quat=quat, rot_weight=1.0, aim=aim + up, corrections=3)
    for _ in range(int(1.0 * CONTROL_HZ)):
        rec.step()
    return rec.demo([{"name": "grasp", "eef": "right_hand", "frame": "drill", "start": t0, "end": rec.t}])


_PALM_M = PALM_HALF_M[1]  # site to palm face (the hand's half width there)
_SQUEEZE_M = 0.05  # how far inside the box faces the palms are commanded (the squeeze force)


def _box_sides(rec: Recorder):
    """The box's size, centre, heading and unit axes (forward, left) now."""
    from hmg_warp.props import DIMS

    size = DIMS[rec.env.placements["box"].prop]["size"]
    box = rec.env.object_pos("box")[0].numpy().astype(np.float64)
    yaw = _yaw_of(rec.env.object_quat("box")[0].numpy())
    c, s = np.cos(yaw), np.sin(yaw)
    return size, box + np.array([0.0, 0.0, size[2] / 2]), yaw, np.array([c, s, 0.0]), np.array([-s, c, 0.0])


def _yaw_of(q) -> float:
    from hmg_warp.poses import yaw_of

    return float(yaw_of(torch.as_tensor(q, dtype=torch.float64)[None])[0])


def _grasp_box(rec: Recorder, ik, height: float = STAND_HEIGHT_M, stand_back: float = 0.35, pitch: float = 0.0,
               grip_below_top: float | None = None):
    """Both hands closed, raised to table height and wide; walk up to the box (``stand_back`` behind its
    centre, facing its heading; legged: to 0.3 m short with the arms down, raised there); lower the pelvis to ``height``; bring the palms flat against
    its side faces from 5 cm outside, the hands pitched ``pitch`` down (fingers forward and down,
    the palms still parallel to the sides), the palm centres over the box's centre of mass (so
    the squeeze does not pivot it) at mid height or ``grip_below_top`` below its top; squeeze
    3 cm in, the operator correcting the hands' orientation as they give. Returns (site
    targets, last commands, hand orientations, segment start)."""
    rec.hands = np.zeros(2)  # closed: the palms press, the fingers stay inside their width
    if rec.act.legged:  # (the legs carry the arms' swing: walk and turn with them down, then step in)
        size, mid, yaw, fwd, left = _box_sides(rec)
        _walk_to(rec, np.r_[(mid - (stand_back + 0.3) * fwd)[:2], yaw], max_s=15.0)
    base = rec.base_pose()
    level = {"left_hand": yaw_quat(base[2]), "right_hand": yaw_quat(base[2])}
    # (at table height, wide of the box and behind its near face, so the robot walks up clear)
    _reach_all(rec, ik, {"left_hand": _to_world(base, (0.12, 0.33, 0.9)),
                         "right_hand": _to_world(base, (0.12, -0.33, 0.9))}, 1.0, 1, quats=level, rot_weight=1.0)
    size, mid, yaw, fwd, left = _box_sides(rec)
    _walk_to(rec, np.r_[(mid - stand_back * fwd)[:2], yaw], max_s=15.0)
    if height != STAND_HEIGHT_M:
        _change_height(rec, height)
    t0 = rec.t
    size, mid, yaw, fwd, left = _box_sides(rec)
    q = quat_mul(torch.as_tensor(yaw_quat(yaw)),
                 torch.tensor([np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0], dtype=torch.float64)).numpy()
    quats = {"left_hand": q, "right_hand": q}
    x_hand = np.cos(pitch) * fwd - np.array([0.0, 0.0, np.sin(pitch)])
    grip = mid if grip_below_top is None else mid + np.array([0.0, 0.0, size[2] / 2 - grip_below_top])
    side = {"left_hand": left, "right_hand": -left}
    # The site is at the fingers, 6 cm ahead of the palm's centre along the hand.
    face = {k: grip + 0.06 * x_hand + (size[1] / 2 + _PALM_M) * side[k] for k in side}
    gap = 0.05
    aim_p, aim_q = _reach_all(rec, ik, {k: face[k] + gap * side[k] for k in side}, 1.5, quats=quats, rot_weight=1.0,
                              fix_rot=True)
    aims = ({k: aim_p[k] - (gap + _SQUEEZE_M) * side[k] for k in side}, aim_q)
    aims = _reach_all(rec, ik, face, 1.0, 2, along={k: left for k in side}, aims=aims, quats=quats, rot_weight=1.0,
                      fix_rot=True)
    return face, aims, quats, t0


def _move_box(rec: Recorder, ik, face, aims, quats, delta, seconds: float, corrections: int = 1):
    """Carry the squeezed box by ``delta`` (world) with both hands; returns (targets, commands)."""
    face = {k: face[k] + delta for k in face}
    aims = ({k: aims[0][k] + delta for k in face}, aims[1])
    return face, _reach_all(rec, ik, face, seconds, corrections, aims=aims, quats=quats, rot_weight=1.0, fix_rot=True)


def _walk_carrying(rec: Recorder, goal_xy_yaw, face, aims, quats, max_s: float = 12.0):
    """:func:`_walk_to` with the box held: the hand targets (world) ride along with the base.
    Returns the moved (targets, commands, orientations)."""
    b0 = rec.base_pose()
    _walk_to(rec, goal_xy_yaw, max_s, height=float(rec.command[3]))
    move, turn = _base_motion(b0, rec.base_pose(), with_z=False)
    return ({k: move(v) for k, v in face.items()}, ({k: move(v) for k, v in aims[0].items()},
            {k: turn(v) for k, v in aims[1].items()}), {k: turn(v) for k, v in quats.items()})


def _change_height(rec: Recorder, height: float, face=None, aims=None):
    """Command the pelvis to ``height`` and wait until it is there; hand targets (world), if
    given, ride along. Returns them moved."""
    z0 = rec.base_pose()[3]
    for _ in range(int((0.5 + abs(height - z0) / 0.5) * CONTROL_HZ)):
        rec.step(command=np.array([0.0, 0.0, 0.0, height]))
    if face is None:
        return None, None
    dz = np.array([0.0, 0.0, rec.base_pose()[3] - z0])
    return {k: v + dz for k, v in face.items()}, ({k: v + dz for k, v in aims[0].items()}, aims[1])


def _box_lift(rec: Recorder, up: float, **grasp) -> Demo:
    from hmg_warp.ik import IKCfg, WholeBodyIK

    ik = WholeBodyIK(rec.env.robot, IKCfg(), device="cpu")
    face, aims, quats, t0 = _grasp_box(rec, ik, **grasp)
    z0 = rec.base_pose()[3]
    face, aims = _change_height(rec, STAND_HEIGHT_M, face, aims)  # stand up with it (crouched grasps)
    up = up - (rec.base_pose()[3] - z0)
    face, aims = _move_box(rec, ik, face, aims, quats, np.array([0.0, 0.0, up]), 1.5)  # the rest with the arms
    for _ in range(int(1.0 * CONTROL_HZ)):
        rec.step()
    return rec.demo([{"name": "grasp_left", "eef": "left_hand", "frame": "box", "start": t0, "end": rec.t},
                     {"name": "grasp_right", "eef": "right_hand", "frame": "box", "start": t0, "end": rec.t}],
                    concurrency=[("grasp_left", "grasp_right")])


def script_box_lift(rec: Recorder) -> Demo:
    """Walk to the table, squeeze the box between both palms, lift it 22 cm."""
    return _box_lift(rec, 0.22)


def script_box_lift_floor(rec: Recorder) -> Demo:
    """Walk to the (tall) box on the floor, crouch to 0.45 m, squeeze the top of its sides
    between both palms, the hands pitched down, stand up with it and lift it 45 cm off the
    floor."""
    return _box_lift(rec, 0.45, height=0.45, stand_back=0.28, pitch=0.8, grip_below_top=0.06)


def script_box_table_to_shelf(rec: Recorder) -> Demo:
    """Squeeze the box on the table between both palms (above its centre, so it hangs), lift it
    10 cm, step back clear of the table, walk sideways to 0.45 m short of the shelf, facing it;
    lower the box into the opening above the middle board, walk in until it is over the board's
    centre, set it down 1 cm above the board, open the hands 6 cm and step back out."""
    from hmg_warp.ik import IKCfg, WholeBodyIK
    from hmg_warp.props import DIMS

    env = rec.env
    ik = WholeBodyIK(env.robot, IKCfg(), device="cpu")
    # (legged: from 0.42 m the arms reached further, the grip tilted the box 10 degrees and it
    # dropped on the walk to the shelf)
    face, aims, quats, t0 = _grasp_box(rec, ik, stand_back=0.35 if rec.act.legged else 0.42, grip_below_top=0.05)
    size, _, _, fwd, _ = _box_sides(rec)
    face, aims = _move_box(rec, ik, face, aims, quats, np.array([0.0, 0.0, 0.10]), 1.0)
    pick_end = rec.t
    base = rec.base_pose()
    face, aims, quats = _walk_carrying(rec, np.r_[base[:2] - 0.6 * fwd[:2], base[2]], face, aims, quats)
    # The base goal: facing the shelf, the box's centre over the shelf's centre (the box keeps
    # its place ahead of the base).
    sh = env.layout["shelf"][0]
    base, box = rec.base_pose(), _box_sides(rec)[1]
    c, s_ = np.cos(base[2]), np.sin(base[2])
    rel = box[:2] - base[:2]
    ahead = np.array([c * rel[0] + s_ * rel[1], -s_ * rel[0] + c * rel[1]])  # in the base frame
    c, s_ = np.cos(sh[3]), np.sin(sh[3])
    sfwd = np.array([c, s_])
    goal = np.r_[sh[:2] - np.array([c * ahead[0] - s_ * ahead[1], s_ * ahead[0] + c * ahead[1]]), sh[3]]
    face, aims, quats = _walk_carrying(rec, np.r_[goal[:2] - 0.45 * sfwd, sh[3]], face, aims, quats, max_s=15.0)
    t_place = rec.t
    d = DIMS["shelf"]
    board = d["boards"][1] + d["board_t"]
    lower = lambda above: np.array([0.0, 0.0, board + above + size[2] / 2 - _box_sides(rec)[1][2]])  # noqa: E731
    face, aims = _move_box(rec, ik, face, aims, quats, lower(0.07), 1.0)  # below the top board
    face, aims, quats = _walk_carrying(rec, goal, face, aims, quats)
    face, aims = _move_box(rec, ik, face, aims, quats, lower(0.01), 1.0)
    left = _box_sides(rec)[4]
    side = {"left_hand": left, "right_hand": -left}
    _reach_all(rec, ik, {k: face[k] + 0.06 * side[k] for k in face}, 0.8, 0,
               aims=({k: aims[0][k] + (_SQUEEZE_M + 0.06) * side[k] for k in face}, aims[1]), quats=quats,
               rot_weight=1.0)
    base = rec.base_pose()
    _walk_to(rec, np.r_[base[:2] - 0.4 * sfwd, base[2]])
    for _ in range(int(1.0 * CONTROL_HZ)):
        rec.step()
    return rec.demo([{"name": "pick_left", "eef": "left_hand", "frame": "box", "start": t0, "end": pick_end},
                     {"name": "pick_right", "eef": "right_hand", "frame": "box", "start": t0, "end": pick_end},
                     {"name": "place_left", "eef": "left_hand", "frame": "shelf", "start": t_place, "end": rec.t},
                     {"name": "place_right", "eef": "right_hand", "frame": "shelf", "start": t_place, "end": rec.t}],
                    precedence=[(a, b) for a in ("pick_left", "pick_right") for b in ("place_left", "place_right")],
                    concurrency=[("pick_left", "pick_right"), ("place_left", "place_right")])


SCRIPTS = {(task, emb): script
           for task, script in (("push_button", script_push_button), ("push_shelf_forward", script_push_shelf_forward),
                                ("drill_lift", script_drill_lift), ("drill_pnp", script_drill_pnp),
                                ("drill_lift_obstacle", script_drill_lift_obstacle),
                                ("pick_drill_from_holder", script_pick_drill_from_holder),
                                ("box_lift", script_box_lift), ("box_lift_floor", script_box_lift_floor),
                                ("box_table_to_shelf", script_box_table_to_shelf))
           for emb in ("floating", "legged")}


def record(task: str, embodiment: str = "floating", seed: int = 0, leg_policy: str | None = None) -> Demo:
    key = (task, embodiment)
    if key not in SCRIPTS:
        raise NotImplementedError(f"no scripted teleoperator for {task}/{embodiment} yet; scripted: {list(SCRIPTS)}")
    rec = Recorder(task, embodiment, seed, leg_policy)
    demo = SCRIPTS[key](rec)
    rec.env.sim.kinematics()
    demo.meta_success = bool(rec.env.success()[0])
    return demo


@dataclass
class Args:
    task: str = "push_button"  # a task of hmg_warp.tasks.names()
    embodiment: str = "floating"  # floating | legged
    seed: int = 0  # the scene's layout
    out: str = "demos"  # folder for <task>_<embodiment>.hdf5
    leg_policy: str | None = None  # legged: an exported leg policy (default: the shipped one)


def main(argv=None):
    import tyro

    wp.config.log_level = wp.LOG_WARNING
    a = tyro.cli(Args, args=argv)
    demo = record(a.task, a.embodiment, a.seed, a.leg_policy)
    if not demo.meta_success:
        raise SystemExit(f"{a.task}: the scripted demo did not succeed; not saved")
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{a.task}_{a.embodiment}.hdf5"
    save(path, [demo])
    print(f"{path}: {demo.num_samples} steps, success on record; replay success: {replay(demo, a.seed, a.leg_policy)}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
