"""The nine G1 loco-manipulation tasks of HumanoidMimicGen on mujoco-warp.

    env = hmg_warp.tasks.make("box_lift", num_envs=4096, device="cuda:0", embodiment="floating")
    env.reset()                        # samples robot root and object poses per env
    env.sim.step(); env.success()      # (num_envs,) bool on the device

A task is data: the props it places (USD files from ``assets_usd/`` through
:func:`hmg_warp.usd_import.add_usd`), each prop's init distribution (nominal pose in the
robot's start frame plus uniform ranges, or relative to a support prop), the object frames the
skills refer to, the skills (end-effector, reference object) with their precedence and
concurrency pairs, and a success predicate evaluated batched from the simulation state.
Static props (tables, shelves, the panel, the holder) are mocap bodies, so every env has its
own layout; movable props have free joints. Nothing loops over environments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import mujoco
import numpy as np
import torch
import warp as wp

from hmg_warp.poses import quat_rotate, quat_rotate_inv, yaw_quat
from hmg_warp.props import DIMS, prop_path
from hmg_warp.robot import G1, STAND_HEIGHT_M
from hmg_warp.scene import g1_scene_spec
from hmg_warp.sim import Sim, SimCfg
from hmg_warp.usd_import import add_usd

__all__ = ["Placement", "Skill", "TaskDef", "TaskEnv", "TASKS", "names", "make"]

TABLE_H = DIMS["table"]["height"]


@dataclass(frozen=True)
class Placement:
    """A prop instance: ``prop`` (USD name) as body ``name``; pose (x, y, yaw) in the robot's
    nominal start frame, or on top of ``on`` (x, y, yaw relative to that prop, z = its top);
    ``ranges`` are the uniform half-widths of (x, y, yaw)."""

    name: str
    prop: str
    xy_yaw: tuple[float, float, float]
    ranges: tuple[float, float, float] = (0.0, 0.0, 0.0)
    on: str | None = None
    z: float = 0.0


@dataclass(frozen=True)
class Skill:
    """An object-centric skill: end-effector ``eef`` acting relative to ``frame`` (a prop)."""

    name: str
    eef: str
    frame: str


@dataclass
class TaskDef:
    name: str
    placements: tuple[Placement, ...]
    skills: tuple[Skill, ...]
    precedence: tuple[tuple[str, str], ...] = ()  # (a, b): a before b
    concurrency: tuple[tuple[str, str], ...] = ()  # start together
    success: Callable | None = None  # (env) -> (N,) bool
    robot_ranges: tuple[float, float, float] = (0.2, 0.2, 0.4)  # root x, y, yaw half-widths
    params: dict = field(default_factory=dict)


def _top(prop: str) -> float:
    if prop == "table":
        return TABLE_H
    if prop == "holder":
        return DIMS["holder"]["base"][2]
    raise KeyError(prop)


# -- success predicates (batched torch over the sim state) ---------------------------------------
def _lifted(obj: str, above: float):
    """Lifted ``above`` its support and still upright (a knocked-over box lying on the table
    raises its origin too; that is not a lift)."""
    def f(env):
        return (env.object_pos(obj)[:, 2] >= env.support_top(obj) + above) & _upright(env, obj, math.cos(math.radians(30)))
    return f


def _button_pressed(env):
    return env.joint_q("button_panel_Button_joint") >= 0.6 * DIMS["button_panel"]["travel"]


def _cart_in_zone(env):
    d = env.object_pos("cart")[:, :2] - env.target_zone
    return (d * d).sum(1) <= env.task.params["zone_r"] ** 2


def _upright(env, obj, cos_max=math.cos(math.radians(20))):
    up = quat_rotate(env.object_quat(obj), env._z.expand(env.num_envs, 3))
    return up[:, 2] >= cos_max


def _drill_on_table2(env):
    p = env.local_pos("drill", "table2")
    tx, ty, _ = DIMS["table"]["top"]
    on = (p[:, 0].abs() <= tx / 2) & (p[:, 1].abs() <= ty / 2) & (p[:, 2] >= TABLE_H - 0.01) & (p[:, 2] <= TABLE_H + 0.03)
    still = env.object_speed("drill") < 0.05
    return on & _upright(env, "drill") & still


def _box_in_shelf(env):
    d = DIMS["shelf"]
    p = env.local_pos("box", "shelf")
    inside = (p[:, 0].abs() <= d["depth"] / 2) & (p[:, 1].abs() <= d["width"] / 2)
    return inside & (p[:, 2] >= d["boards"][1]) & (p[:, 2] <= d["boards"][2]) & (env.object_speed("box") < 0.05)


_LIFT = 0.15  # target lift above the support [m]
_LEAN = {"track_groups": ("arms", "waist")}  # the generator's skill IK may lean (as the teleoperator's does)
_SQUEEZE = {**_LEAN, "track_rot_weight": 1.0}  # ... and holds the palms flat on the box's sides
TASKS: dict[str, TaskDef] = {t.name: t for t in (
    TaskDef("box_lift_floor",
            (Placement("box", "crate", (1.5, 0.0, 0.0), (0.2, 0.2, 0.3)),),
            (Skill("grasp_left", "left_hand", "box"), Skill("grasp_right", "right_hand", "box")),
            concurrency=(("grasp_left", "grasp_right"),), success=_lifted("box", 0.35),
            params={**_SQUEEZE, "motion_noise": 0.005}),  # (the crate slips in the palms under more jitter)
    TaskDef("push_button",
            (Placement("button_panel", "button_panel", (2.0, 0.0, 0.0), (0.2, 0.3, 0.3)),),
            (Skill("press", "right_hand", "button_panel"),), success=_button_pressed),
    TaskDef("box_lift",
            (Placement("table", "table", (1.8, 0.0, 0.0), (0.2, 0.2, 0.2)),
             Placement("box", "box", (-0.25, 0.0, 0.0), (0.05, 0.1, 0.3), on="table")),
            (Skill("grasp_left", "left_hand", "box"), Skill("grasp_right", "right_hand", "box")),
            concurrency=(("grasp_left", "grasp_right"),), success=_lifted("box", _LIFT), params=_SQUEEZE),
    TaskDef("push_shelf_forward",
            (Placement("cart", "cart", (1.2, 0.0, 0.0), (0.1, 0.2, 0.2)),),
            (Skill("push_left", "left_hand", "cart"), Skill("push_right", "right_hand", "cart")),
            concurrency=(("push_left", "push_right"),), success=_cart_in_zone,
            params={"zone_offset": (1.0, 0.0), "zone_r": 0.25}),
    TaskDef("drill_lift",
            (Placement("table", "table", (1.8, 0.0, 0.0), (0.2, 0.2, 0.2)),
             Placement("drill", "drill", (-0.32, 0.0, math.pi / 2), (0.05, 0.15, 0.5), on="table")),
            (Skill("grasp", "right_hand", "drill"),), success=_lifted("drill", _LIFT), params=_LEAN),
    TaskDef("drill_pnp",
            (Placement("table1", "table", (1.5, -0.8, 0.0), (0.1, 0.1, 0.1)),
             Placement("table2", "table", (1.5, 0.8, 0.0), (0.1, 0.1, 0.1)),
             Placement("drill", "drill", (-0.32, 0.0, math.pi / 2), (0.05, 0.15, 0.5), on="table1")),
            (Skill("grasp", "right_hand", "drill"), Skill("place", "right_hand", "table2")),
            precedence=(("grasp", "place"),), success=_drill_on_table2, params=_LEAN),
    TaskDef("box_table_to_shelf",
            (Placement("table", "table", (1.5, -0.8, 0.0), (0.1, 0.1, 0.1)),
             Placement("shelf", "shelf", (1.5, 0.9, 0.0), (0.1, 0.1, 0.1)),
             Placement("box", "box", (-0.25, 0.0, 0.0), (0.05, 0.1, 0.3), on="table")),
            (Skill("pick_left", "left_hand", "box"), Skill("pick_right", "right_hand", "box"),
             Skill("place_left", "left_hand", "shelf"), Skill("place_right", "right_hand", "shelf")),
            precedence=(("pick_left", "place_left"), ("pick_left", "place_right"),
                        ("pick_right", "place_left"), ("pick_right", "place_right")),
            concurrency=(("pick_left", "pick_right"), ("place_left", "place_right")), success=_box_in_shelf,
            params=_SQUEEZE),
    TaskDef("pick_drill_from_holder",
            (Placement("table", "table", (1.8, 0.0, 0.0), (0.2, 0.2, 0.2)),
             Placement("holder", "holder", (-0.32, 0.0, math.pi / 2), (0.05, 0.15, 0.3), on="table"),
             Placement("drill", "drill", (0.0, 0.0, 0.0), on="holder")),
            (Skill("grasp", "right_hand", "drill"),),
            success=_lifted("drill", DIMS["holder"]["wall_h"] + _LIFT), params=_LEAN),
    TaskDef("drill_lift_obstacle",
            (Placement("table", "table", (2.8, 0.0, 0.0), (0.2, 0.2, 0.2)),
             Placement("obstacle", "obstacle_shelf", (1.4, 0.0, 0.0), (0.1, 0.3, 0.2)),
             Placement("drill", "drill", (-0.32, 0.0, math.pi / 2), (0.05, 0.15, 0.5), on="table")),
            (Skill("grasp", "right_hand", "drill"),), success=_lifted("drill", _LIFT), params=_LEAN),
)}


def names() -> list[str]:
    """The nine task ids."""
    return list(TASKS)


class TaskEnv:
    """One task's batched scene: the G1, its props, init sampling and the success check."""

    def __init__(self, task: TaskDef, num_envs: int, device=None, embodiment: str = "legged", seed: int = 0,
                 robot: G1 | None = None, sim_cfg: SimCfg | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs={num_envs}: must be >= 1")
        self.task = task
        self.num_envs = num_envs
        self.robot = robot if robot is not None else G1(embodiment)
        if self.robot.embodiment != embodiment:
            raise ValueError(f"robot: a {self.robot.embodiment!r} G1 for embodiment={embodiment!r}")
        self.embodiment = embodiment
        self.rng = np.random.default_rng(seed)
        spec = g1_scene_spec(self.robot)
        spec.delete(spec.key("stand"))
        self.placements = {p.name: p for p in task.placements}
        for p in task.placements:
            if p.on is not None and p.on not in self.placements:
                raise ValueError(f"task {task.name}: {p.name} is on {p.on!r}, which it does not place")
            body = add_usd(spec, prop_path(p.prop), p.name)
            if body.first_joint() is None:  # static prop: a mocap body, posed per env
                body.mocap = True
        self.mjm = mjm = spec.compile()
        cfg = sim_cfg or SimCfg(nworld=num_envs, device=device, nconmax=128, njmax=512)
        cfg.nworld = num_envs
        self.sim = Sim(mjm, cfg)
        self.device = torch.device(wp.device_to_torch(self.sim.device))
        self._stand = self._stand_qpos()
        self.sim.reset(qpos=self._stand, ctrl=self._stand_ctrl(), keyframe=None)
        self.qpos = wp.to_torch(self.sim.d.qpos)
        self.qvel = wp.to_torch(self.sim.d.qvel)
        self.mocap_pos = wp.to_torch(self.sim.d.mocap_pos)
        self.mocap_quat = wp.to_torch(self.sim.d.mocap_quat)
        self.xpos = wp.to_torch(self.sim.d.xpos)
        self.xquat = wp.to_torch(self.sim.d.xquat)
        self._z = torch.tensor([0.0, 0.0, 1.0], device=self.device)
        self.body_id = {p.name: mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_BODY, p.name) for p in task.placements}
        self.target_zone = torch.zeros(num_envs, 2, device=self.device)
        self.layout = {}

    # -- construction helpers -------------------------------------------------------------------
    def _stand_qpos(self) -> np.ndarray:
        m, rkey = self.mjm, self.robot.model.key("stand")
        q = m.qpos0.copy()
        q[: self.robot.nq] = rkey.qpos
        return q

    def _stand_ctrl(self) -> np.ndarray:
        return self.robot.model.key("stand").ctrl.copy()

    def _free_adr(self, name: str) -> int:
        return int(self.mjm.joint(f"{name}_free").qposadr[0])

    # -- init sampling ---------------------------------------------------------------------------
    def sample_layout(self) -> dict[str, np.ndarray]:
        """Per env (N, 4) [x, y, z, yaw] of the robot root and every prop (world frame)."""
        N, rng = self.num_envs, self.rng
        rr = np.array(self.task.robot_ranges)
        robot = rng.uniform(-1, 1, (N, 3)) * rr
        out = {"robot": np.c_[robot[:, 0], robot[:, 1], np.full(N, STAND_HEIGHT_M), robot[:, 2]]}
        for p in self.task.placements:
            local = np.array(p.xy_yaw) + rng.uniform(-1, 1, (N, 3)) * np.array(p.ranges)
            if p.on is None:  # in the robot's nominal start frame (the origin)
                out[p.name] = np.c_[local[:, 0], local[:, 1], np.full(N, p.z), local[:, 2]]
            else:
                base = out[p.on]
                c, s = np.cos(base[:, 3]), np.sin(base[:, 3])
                x = base[:, 0] + c * local[:, 0] - s * local[:, 1]
                y = base[:, 1] + s * local[:, 0] + c * local[:, 1]
                z = base[:, 2] + _top(self.placements[p.on].prop) + p.z
                out[p.name] = np.c_[x, y, z, base[:, 3] + local[:, 2]]
        return out

    def reset(self, layout: dict[str, np.ndarray] | None = None, rows: np.ndarray | None = None):
        """Put every env in a sampled (or the given) layout, the robot standing still; with
        ``rows`` (env indices) only those envs, from their rows of the layout (N, 4) arrays."""
        layout = layout or self.sample_layout()
        N, m = self.num_envs, self.mjm
        q = np.tile(self._stand, (N, 1))
        r = layout["robot"]
        if self.embodiment == "legged":
            q[:, 0:3] = r[:, 0:3]
            q[:, 3:7] = yaw_quat(r[:, 3])
        else:
            for i, n in enumerate(("base_x", "base_y", "base_z")):
                q[:, m.joint(n).qposadr[0]] = r[:, i]
            q[:, m.joint("base_yaw").qposadr[0]] = r[:, 3]
        mpos = np.zeros((N, max(m.nmocap, 1), 3), np.float32)
        mquat = np.tile(np.array([1.0, 0, 0, 0], np.float32), (N, max(m.nmocap, 1), 1))
        for p in self.task.placements:
            pose = layout[p.name]
            b = self.body_id[p.name]
            if m.body_mocapid[b] >= 0:
                mpos[:, m.body_mocapid[b]] = pose[:, :3]
                mquat[:, m.body_mocapid[b]] = yaw_quat(pose[:, 3])
            else:
                a = self._free_adr(p.name)
                q[:, a:a + 3] = pose[:, :3]
                q[:, a + 3:a + 7] = yaw_quat(pose[:, 3])
        ctrl = np.tile(self._stand_ctrl(), (N, 1))
        if self.embodiment == "floating":
            names = [m.actuator(i).name for i in range(m.nu)]
            for i, n in enumerate(("base_x", "base_y", "base_z")):
                ctrl[:, names.index(f"{n}_pos")] = r[:, i]
            ctrl[:, names.index("base_yaw_pos")] = r[:, 3]
        if rows is not None:  # the other envs keep their mocap poses
            rows = np.asarray(rows, np.int64)
            keep = np.ones(N, bool)
            keep[rows] = False
            if m.nmocap:
                mpos[keep] = self.sim.d.mocap_pos.numpy()[keep]
                mquat[keep] = self.sim.d.mocap_quat.numpy()[keep]
            layout = {k: np.where(keep[:, None], self.layout[k], v) for k, v in layout.items()}
        if m.nmocap:
            self.sim.d.mocap_pos.assign(mpos)
            self.sim.d.mocap_quat.assign(mquat)
        self.sim.reset(qpos=q, ctrl=ctrl, keyframe=None, worlds=rows)
        if m.nmocap:  # reset_data restores the model's mocap poses; put the layout back
            self.sim.d.mocap_pos.assign(mpos)
            self.sim.d.mocap_quat.assign(mquat)
            self.sim.kinematics()
        self.layout = layout
        if "zone_offset" in self.task.params:
            base = layout["cart"]
            off = np.array(self.task.params["zone_offset"])
            c, s = np.cos(base[:, 3]), np.sin(base[:, 3])
            zone = np.c_[base[:, 0] + c * off[0] - s * off[1], base[:, 1] + s * off[0] + c * off[1]]
            self.target_zone = torch.as_tensor(zone, dtype=torch.float32, device=self.device)
        return layout

    # -- state (torch views on the device, no host sync) ------------------------------------------
    def object_pos(self, name: str) -> torch.Tensor:
        return self.xpos[:, self.body_id[name]]

    def object_quat(self, name: str) -> torch.Tensor:
        return self.xquat[:, self.body_id[name]]

    def object_speed(self, name: str) -> torch.Tensor:
        a = int(self.mjm.jnt_dofadr[self.mjm.body_jntadr[self.body_id[name]]])
        return self.qvel[:, a:a + 3].norm(dim=1)

    def local_pos(self, name: str, frame: str) -> torch.Tensor:
        """Position of ``name`` in the frame of prop ``frame``."""
        return quat_rotate_inv(self.object_quat(frame), self.object_pos(name) - self.object_pos(frame))

    def support_top(self, name: str) -> torch.Tensor:
        """Height of what ``name`` was placed on (0 for the floor), per env."""
        p = self.placements[name]
        z = torch.zeros(self.num_envs, device=self.device)
        while p.on is not None:
            z = z + _top(self.placements[p.on].prop)
            p = self.placements[p.on]
        return z

    def joint_q(self, joint: str) -> torch.Tensor:
        return self.qpos[:, int(self.mjm.joint(joint).qposadr[0])]

    def success(self) -> torch.Tensor:
        """(num_envs,) bool: the task's success predicate on the current state."""
        return self.task.success(self)


def make(name: str, num_envs: int = 1, device=None, embodiment: str = "legged", seed: int = 0, **kw) -> TaskEnv:
    """The batched scene of task ``name`` (see :func:`names`)."""
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r}; tasks are {names()}")
    return TaskEnv(TASKS[name], num_envs, device=device, embodiment=embodiment, seed=seed, **kw)
