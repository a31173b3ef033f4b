"""The Unitree G1 (29 DoF) with project-made hands, as a scene-ready MuJoCo model.

Built with ``mujoco.MjSpec`` from mjlab's MJCF (see :mod:`hmg_warp.assets`):

* position actuators on all 29 body joints, gains from the motor classes: the armature is
  the motor's reflected rotor inertia, ``kp = armature * wn^2`` and damping ratio 2 (a naive kp
  without armature is unstable at dt = 5 ms), wn = 2 pi 10 Hz on the legs (mjlab's rule) and
  2 pi 20 Hz on the waist and arms (they carry payloads);
* a two-finger parallel gripper on each wrist-yaw link: two fingers on opposing slide joints
  coupled by a joint equality, one position actuator per hand;
* sites ``left_hand``/``right_hand`` (grasp frame between the fingers: x along the fingers,
  y across the jaws) and ``left_foot``/``right_foot``;
* a standing keyframe ``stand`` with bent knees;
* two embodiments: ``legged`` (free joint, legs actuated) and ``floating`` (the paper's
  "G1 w/o legs": the pelvis rides on base_x, base_y, base_z slides and a base_yaw hinge, each
  servoed by a position and a velocity actuator so that a [vx, vy, yaw_rate, z] command is
  tracked; the legs are welded in the standing pose and do not collide).

Quaternions are wxyz (MuJoCo's order) everywhere in hmg_warp.
"""

from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass, field

import mujoco
import numpy as np

from hmg_warp.assets import g1_dir

__all__ = ["G1", "MotorClass", "MOTORS", "JOINT_MOTOR", "LEG_JOINTS", "WAIST_JOINTS",
           "ARM_JOINTS", "STAND_POSE", "STAND_HEIGHT_M", "EMBODIMENTS", "NATURAL_FREQ_RAD_S",
           "UPPER_NATURAL_FREQ_RAD_S"]

EMBODIMENTS = ("legged", "floating")
NATURAL_FREQ_RAD_S = 2.0 * math.pi * 10.0  # legs (mjlab's rule; the leg policy is trained on it)
# Waist and arms: twice as stiff. At 10 Hz the shoulders have kp 14 Nm/rad and a 1 kg drill held
# at arm's length tilted the hand by 34-53 degrees while lifting (the gravity feed-forward knows
# the arm, not the payload); at 20 Hz by 12 degrees. 20 Hz is still well inside the 5 ms
# implicit step (w dt = 0.63) and close to the 40-60 Nm/rad arm gains used on the real robot.
UPPER_NATURAL_FREQ_RAD_S = 2.0 * math.pi * 20.0
DAMPING_RATIO = 2.0


def _reflected_inertia(rotor: tuple[float, float, float], gear: tuple[float, float, float]) -> float:
    """Rotor inertia of a two-stage planetary gearbox seen at the output shaft.

    Stage inertias are each reflected through the reduction that follows them.
    """
    return rotor[0] * (gear[1] * gear[2]) ** 2 + rotor[1] * gear[2] ** 2 + rotor[2]


@dataclass(frozen=True)
class MotorClass:
    """A G1 joint drive: reflected armature [kg m^2], effort limit [Nm], velocity limit [rad/s]."""

    name: str
    armature: float
    effort_limit: float
    velocity_limit: float

    def kp(self, wn: float = NATURAL_FREQ_RAD_S) -> float:
        """Stiffness [Nm/rad] for the natural frequency ``wn`` [rad/s]."""
        return self.armature * wn ** 2

    def kd(self, wn: float = NATURAL_FREQ_RAD_S) -> float:
        """Damping [Nm s/rad] at ``DAMPING_RATIO`` for the natural frequency ``wn``."""
        return 2.0 * DAMPING_RATIO * self.armature * wn


# Unitree's rotor inertias and gear stages per motor (as in mjlab's G1 constants).
_A5020 = _reflected_inertia((0.139e-4, 0.017e-4, 0.169e-4), (1.0, 1.0 + 46.0 / 18.0, 1.0 + 56.0 / 16.0))
_A7520_14 = _reflected_inertia((0.489e-4, 0.098e-4, 0.533e-4), (1.0, 4.5, 1.0 + 48.0 / 22.0))
_A7520_22 = _reflected_inertia((0.489e-4, 0.109e-4, 0.738e-4), (1.0, 4.5, 5.0))
_A4010 = _reflected_inertia((0.068e-4, 0.0, 0.0), (1.0, 5.0, 5.0))

MOTORS: dict[str, MotorClass] = {
    "5020": MotorClass("5020", _A5020, 25.0, 37.0),
    "7520_14": MotorClass("7520_14", _A7520_14, 88.0, 32.0),
    "7520_22": MotorClass("7520_22", _A7520_22, 139.0, 20.0),
    "4010": MotorClass("4010", _A4010, 5.0, 22.0),
    # Waist pitch/roll and ankles are 4-bar linkages driven by two 5020s; at the nominal
    # configuration the joint sees twice a 5020's armature and torque.
    "2x5020": MotorClass("2x5020", 2.0 * _A5020, 50.0, 37.0),
}

LEG_JOINTS = tuple(f"{s}_{j}_joint" for s in ("left", "right") for j in
                   ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll"))
WAIST_JOINTS = ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint")
ARM_JOINTS = {s: tuple(f"{s}_{j}_joint" for j in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw",
                                                    "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw"))
              for s in ("left", "right")}


def _motor_of(joint: str) -> str:
    j = joint.removeprefix("left_").removeprefix("right_")
    if j in ("elbow_joint", "shoulder_pitch_joint", "shoulder_roll_joint", "shoulder_yaw_joint",
             "wrist_roll_joint"):
        return "5020"
    if j in ("hip_pitch_joint", "hip_yaw_joint", "waist_yaw_joint"):
        return "7520_14"
    if j in ("hip_roll_joint", "knee_joint"):
        return "7520_22"
    if j in ("wrist_pitch_joint", "wrist_yaw_joint"):
        return "4010"
    if j in ("waist_pitch_joint", "waist_roll_joint", "ankle_pitch_joint", "ankle_roll_joint"):
        return "2x5020"
    raise KeyError(joint)


JOINT_MOTOR: dict[str, str] = {j: _motor_of(j) for j in
                               LEG_JOINTS + WAIST_JOINTS + ARM_JOINTS["left"] + ARM_JOINTS["right"]}

# Standing posture with bent knees (pelvis at STAND_HEIGHT_M, feet flat).
STAND_HEIGHT_M = 0.76
STAND_POSE: dict[str, float] = {
    "left_hip_pitch_joint": -0.312, "right_hip_pitch_joint": -0.312,
    "left_knee_joint": 0.669, "right_knee_joint": 0.669,
    "left_ankle_pitch_joint": -0.363, "right_ankle_pitch_joint": -0.363,
    "left_shoulder_pitch_joint": 0.2, "right_shoulder_pitch_joint": 0.2,
    "left_shoulder_roll_joint": 0.2, "right_shoulder_roll_joint": -0.2,
    "left_elbow_joint": 0.6, "right_elbow_joint": 0.6,
}

# Hands: fingers slide along the wrist-yaw link's y axis; q = 0 closed, q = FINGER_OPEN_M open.
FINGER_OPEN_M = 0.045
# Palm block half sizes (x along the fingers, y across them): wider than the wrist capsule
# (radius 35 mm), so that a hand pressed flat against a box side touches it with the palm
# (friction, condim 4), never with the frictionless wrist.
PALM_HALF_M = (0.03, 0.04, 0.03)
FINGER_KP = 2000.0  # N/m
FINGER_FORCE_N = 60.0
FINGER_ARMATURE_KG = 0.2  # reflected mass of the lead-screw drive; keeps kp stable at 5 ms
_HAND_STAND_OPEN_M = 0.02

# Floating base servo: stiff PD with velocity feed-forward (a position and a velocity
# actuator on each base joint), so that a moving command is tracked without lag.
BASE_JOINTS = ("base_x", "base_y", "base_z", "base_yaw")
BASE_KP = {"base_x": 2.0e5, "base_y": 2.0e5, "base_z": 2.0e5, "base_yaw": 2.0e4}
BASE_KV = {"base_x": 6.0e3, "base_y": 6.0e3, "base_z": 6.0e3, "base_yaw": 6.0e2}


@dataclass
class G1:
    """The G1 robot model.

    Attributes:
        embodiment: ``"legged"`` or ``"floating"``.
        spec: the ``mujoco.MjSpec`` it was built from (edit a copy to make scenes).
        model: the compiled ``mujoco.MjModel`` (actuators, hands, sites, keyframe ``stand``).
        groups: group name -> MuJoCo joint ids (``legs``, ``waist``, ``left_arm``, ``right_arm``,
            ``left_hand``, ``right_hand``, ``base``).
        group_qpos / group_dof / group_actuator: the same groups as qpos addresses, dof
            addresses and actuator ids (a hand has two joints but one actuator).
        site_names: the end-effector sites.
    """

    embodiment: str = "legged"
    asset_dir: pathlib.Path | None = None
    spec: mujoco.MjSpec = field(init=False, repr=False)
    model: mujoco.MjModel = field(init=False, repr=False)
    groups: dict[str, np.ndarray] = field(init=False, repr=False)
    group_qpos: dict[str, np.ndarray] = field(init=False, repr=False)
    group_dof: dict[str, np.ndarray] = field(init=False, repr=False)
    group_actuator: dict[str, np.ndarray] = field(init=False, repr=False)
    site_names: tuple[str, ...] = ("left_hand", "right_hand", "left_foot", "right_foot")

    def __post_init__(self):
        if self.embodiment not in EMBODIMENTS:
            raise ValueError(f"embodiment={self.embodiment!r}: expected one of {EMBODIMENTS}")
        folder = pathlib.Path(self.asset_dir) if self.asset_dir else g1_dir()
        self.spec = build_g1_spec(folder, self.embodiment)
        self.model = self.spec.compile()
        self._index()

    # -- derived index tables -------------------------------------------------------------
    def _index(self):
        m = self.model
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        names = {
            "legs": LEG_JOINTS if self.embodiment == "legged" else (),
            "waist": WAIST_JOINTS,
            "left_arm": ARM_JOINTS["left"],
            "right_arm": ARM_JOINTS["right"],
            "left_hand": ("left_hand_finger_a_joint", "left_hand_finger_b_joint"),
            "right_hand": ("right_hand_finger_a_joint", "right_hand_finger_b_joint"),
            "base": ("floating_base_joint",) if self.embodiment == "legged" else BASE_JOINTS,
        }
        self.groups, self.group_qpos, self.group_dof, self.group_actuator = {}, {}, {}, {}
        for g, joints in names.items():
            ids = np.array([jid(n) for n in joints], dtype=np.int32)
            if (ids < 0).any():
                raise RuntimeError(f"group {g}: joint missing from the model")
            self.groups[g] = ids
            qadr, dadr = [], []
            for j in ids:
                width_q, width_v = _joint_width(int(m.jnt_type[j]))
                qadr += range(m.jnt_qposadr[j], m.jnt_qposadr[j] + width_q)
                dadr += range(m.jnt_dofadr[j], m.jnt_dofadr[j] + width_v)
            self.group_qpos[g] = np.array(qadr, dtype=np.int32)
            self.group_dof[g] = np.array(dadr, dtype=np.int32)
            acts = [a for a in range(m.nu) if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
                    and m.actuator_trnid[a, 0] in set(ids.tolist())]
            self.group_actuator[g] = np.array(acts, dtype=np.int32)

    @property
    def nq(self) -> int:
        return self.model.nq

    @property
    def nv(self) -> int:
        return self.model.nv

    def stand_qpos(self) -> np.ndarray:
        """The ``stand`` keyframe's qpos (float64 copy)."""
        return self.model.key("stand").qpos.copy()

    def site_id(self, name: str) -> int:
        i = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)
        if i < 0:
            raise KeyError(f"no site {name!r}; sites are {self.site_names}")
        return i

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) per qpos address; unlimited coordinates (free joint) get -inf/inf."""
        m = self.model
        lo = np.full(m.nq, -np.inf)
        hi = np.full(m.nq, np.inf)
        for j in range(m.njnt):
            if m.jnt_limited[j] and int(m.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_HINGE),
                                                           int(mujoco.mjtJoint.mjJNT_SLIDE)):
                lo[m.jnt_qposadr[j]], hi[m.jnt_qposadr[j]] = m.jnt_range[j]
        return lo, hi


def _joint_width(jtype: int) -> tuple[int, int]:
    return {mujoco.mjtJoint.mjJNT_FREE: (7, 6), mujoco.mjtJoint.mjJNT_BALL: (4, 3)}.get(jtype, (1, 1))


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _axis_angle_quat(axis, angle):
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def _add_hand(spec: mujoco.MjSpec, side: str):
    """Replace the rubber hand by a palm block and a two-finger parallel gripper."""
    link = spec.body(f"{side}_wrist_yaw_link")
    for g in list(link.geoms):
        if g.name == f"{side}_hand_collision" or (g.type == mujoco.mjtGeom.mjGEOM_MESH
                                                   and g.meshname == f"{side}_rubber_hand"):
            spec.delete(g)
    palm = link.add_geom(name=f"{side}_palm_collision", type=mujoco.mjtGeom.mjGEOM_BOX,
                         pos=[0.095, 0.0, 0.0], size=list(PALM_HALF_M), rgba=[0.2, 0.2, 0.2, 1])
    palm.mass = 0.15
    palm.condim = 4
    palm.friction = [1.0, 0.02, 0.001]
    palm.priority = 1
    for finger, sign in (("a", 1.0), ("b", -1.0)):
        body = link.add_body(name=f"{side}_hand_finger_{finger}", pos=[0.155, sign * 0.008, 0.0])
        body.add_joint(name=f"{side}_hand_finger_{finger}_joint", type=mujoco.mjtJoint.mjJNT_SLIDE,
                       axis=[0.0, sign, 0.0], range=[0.0, FINGER_OPEN_M], armature=FINGER_ARMATURE_KG,
                       damping=1.0)
        g = body.add_geom(name=f"{side}_hand_finger_{finger}_collision", type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[0.035, 0.008, 0.015], rgba=[0.3, 0.3, 0.35, 1])
        g.mass = 0.05
        g.condim = 4
        g.friction = [1.2, 0.02, 0.001]
        g.priority = 1
    spec.add_exclude(bodyname1=f"{side}_hand_finger_a", bodyname2=f"{side}_hand_finger_b")
    eq = spec.add_equality(name=f"{side}_hand_coupling", type=mujoco.mjtEq.mjEQ_JOINT,
                           name1=f"{side}_hand_finger_b_joint", name2=f"{side}_hand_finger_a_joint")
    eq.data[:5] = [0.0, 1.0, 0.0, 0.0, 0.0]
    eq.solref = [0.01, 1.0]  # stiffer than the default: the fingers move as one
    link.add_site(name=f"{side}_hand", pos=[0.155, 0.0, 0.0], size=[0.01, 0.01, 0.01])
    act = spec.add_actuator(name=f"{side}_hand", target=f"{side}_hand_finger_a_joint",
                            trntype=mujoco.mjtTrn.mjTRN_JOINT)
    act.set_to_position(kp=FINGER_KP, kv=2.0 * 0.7 * math.sqrt(FINGER_KP * (FINGER_ARMATURE_KG + 0.05)))
    act.forcelimited = True
    act.forcerange = [-FINGER_FORCE_N, FINGER_FORCE_N]
    act.ctrlrange = [0.0, FINGER_OPEN_M]
    act.ctrllimited = True


def _weld_legs(spec: mujoco.MjSpec):
    """Floating embodiment: fold the standing leg angles into the bodies, drop the leg joints."""
    for name in LEG_JOINTS:
        j = spec.joint(name)
        body = j.parent
        angle = STAND_POSE.get(name, 0.0)
        q = _quat_mul(np.asarray(body.quat, dtype=float), _axis_angle_quat(j.axis, angle))
        body.quat = q / np.linalg.norm(q)
        spec.delete(j)
    # Legs ride along with the base and never touch anything (the paper's "G1 w/o legs").
    for g in spec.geoms:
        b = g.parent.name
        if any(b.startswith(f"{s}_{p}") for s in ("left", "right")
               for p in ("hip", "knee", "ankle")):
            g.contype = 0
            g.conaffinity = 0


def build_g1_spec(folder: pathlib.Path, embodiment: str = "legged") -> mujoco.MjSpec:
    """The G1 ``MjSpec`` of one embodiment, built from mjlab's ``g1.xml`` in ``folder``."""
    xml = pathlib.Path(folder) / "g1.xml"
    if not xml.is_file():
        raise FileNotFoundError(f"{xml} not found; see hmg_warp.assets.g1_dir()")
    spec = mujoco.MjSpec.from_file(str(xml))
    spec.modelname = f"g1_{embodiment}"
    spec.option.timestep = 0.005
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # 10 solver iterations are not always enough for float32 mujoco-warp to converge with
    # elliptic cones (it then drifts from MuJoCo by ~1e-3); 20 is a cap, not a cost.
    spec.option.iterations = 20
    spec.option.ls_iterations = 50
    # Elliptic cones with a high impratio keep grasped objects from creeping out of the
    # fingers (soft pyramidal friction lets a squeezed handle slide ~1 cm/s).
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0

    # Contacts as in mjlab's FULL_COLLISION: self collisions on, feet condim 3 with priority.
    for g in spec.geoms:
        if g.name.endswith("_collision"):
            foot = "_foot" in g.name
            g.contype, g.conaffinity = 1, 1
            g.condim = 3 if foot else 1
            g.priority = 1 if foot else 0
            if foot:
                g.friction = [0.6, 0.005, 0.0001]

    pelvis = spec.body("pelvis")
    if embodiment == "floating":
        spec.delete(spec.joint("floating_base_joint"))
        pelvis.pos = [0.0, 0.0, 0.0]
        for name, jtype, axis in (("base_x", mujoco.mjtJoint.mjJNT_SLIDE, [1, 0, 0]),
                                  ("base_y", mujoco.mjtJoint.mjJNT_SLIDE, [0, 1, 0]),
                                  ("base_z", mujoco.mjtJoint.mjJNT_SLIDE, [0, 0, 1]),
                                  ("base_yaw", mujoco.mjtJoint.mjJNT_HINGE, [0, 0, 1])):
            pelvis.add_joint(name=name, type=jtype, axis=axis, limited=mujoco.mjtLimited.mjLIMITED_FALSE)
        _weld_legs(spec)
    elif embodiment != "legged":
        raise ValueError(f"embodiment={embodiment!r}: expected one of {EMBODIMENTS}")

    body_joints = (LEG_JOINTS if embodiment == "legged" else ()) + WAIST_JOINTS + \
        ARM_JOINTS["left"] + ARM_JOINTS["right"]
    for name in body_joints:
        motor = MOTORS[JOINT_MOTOR[name]]
        spec.joint(name).armature = motor.armature
        act = spec.add_actuator(name=name.removesuffix("_joint"), target=name,
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        wn = NATURAL_FREQ_RAD_S if name in LEG_JOINTS else UPPER_NATURAL_FREQ_RAD_S
        act.set_to_position(kp=motor.kp(wn), kv=motor.kd(wn))
        act.forcelimited = True
        act.forcerange = [-motor.effort_limit, motor.effort_limit]
        act.inheritrange = 1.0  # ctrlrange = joint range

    for side in ("left", "right"):
        _add_hand(spec, side)

    if embodiment == "floating":
        for name in BASE_JOINTS:
            a = spec.add_actuator(name=f"{name}_pos", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            a.set_to_position(kp=BASE_KP[name], kv=0.0)
            a.ctrllimited = False
            v = spec.add_actuator(name=f"{name}_vel", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            v.set_to_velocity(kv=BASE_KV[name])
            v.ctrllimited = False

    _add_stand_keyframe(spec, embodiment)
    return spec


def _add_stand_keyframe(spec: mujoco.MjSpec, embodiment: str):
    model = spec.compile()
    qpos = model.qpos0.copy()
    ctrl = np.zeros(model.nu)
    for j in range(model.njnt):
        name = model.joint(j).name
        if name in STAND_POSE and model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
            qpos[model.jnt_qposadr[j]] = STAND_POSE[name]
        if name.endswith("_finger_a_joint") or name.endswith("_finger_b_joint"):
            qpos[model.jnt_qposadr[j]] = _HAND_STAND_OPEN_M
    if embodiment == "legged":
        qpos[0:7] = [0.0, 0.0, STAND_HEIGHT_M, 1.0, 0.0, 0.0, 0.0]
    else:
        qpos[model.joint("base_z").qposadr[0]] = STAND_HEIGHT_M
    for a in range(model.nu):
        j = model.actuator_trnid[a, 0]
        if model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_AFFINE and model.actuator_biasprm[a, 1] != 0:
            ctrl[a] = qpos[model.jnt_qposadr[j]]  # position actuators hold the pose
    spec.add_key(name="stand", qpos=qpos.tolist(), ctrl=ctrl.tolist())
