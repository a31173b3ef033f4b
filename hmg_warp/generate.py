"""Generate demonstrations from one source demo, batched over environments (HumanoidMimicGen).

    python -m hmg_warp.generate --task push_button --num-envs 4096 --num-demos 1000 --out data/push_button

Per batch of environments, each with its own freshly sampled layout and each in its own phase
of the steps below (:class:`_Episodes`: the envs that enter a phase at a control step share one
batched planner or IK call; an env whose plan fails stops, and every env that finishes starts the
batch's next episode on a fresh layout while the others go on):

1. the source demo's skills are scheduled into layers (:func:`hmg_warp.skills.skill_layers`:
   concurrency merged, precedence as a DAG); per layer, with e each active end-effector and
   f its skill's reference object (the base goal follows the first skill's):
2. locomotion: the source's base pose at the layer's start, moved with the object
   (s[f] inv(s0[f]) base0), is the base goal; a collision-free base path is planned
   (:func:`hmg_warp.planning.plan_base_path`, whole-body spheres against the props) and
   followed by :class:`~hmg_warp.planning.BasePathFollower` on the floating base controller;
3. arm motion: the whole-body IK solves the layer's first targets T[e] = s[f] inv(s0[f]) a0[e]
   (torso + arms) from several seeds; its best ``ik_candidates`` solutions (the paper's batch Q,
   best first) are checked and planned to by :func:`~hmg_warp.planning.plan_joint_motion` in
   one batched call, and each env executes the collision-free motion to its first feasible one;
4. skill adaptation: for every step t of the segment, T_t[e] = s[f] inv(s0[f]) a_t[e] is tracked
   by the IK fast path (torso + arms, warm-started, from the measured base), hands and base
   commands replayed as recorded (optionally with motion noise: a + eps executed, a stored);
   legged, the base tracks the source's motion within the skill from where this robot stood at
   its start (:func:`track_base`, an integral term meeting steady pushes), and after the last
   skill, until the check, holds its last pose while the hands keep tracking its last targets;
   between a walk and its skill the follower holds the goal;
5. the task's success predicate decides; a successful episode is written as its env finishes
   (gathered into one file per ``flush_s``; :mod:`hmg_warp.datasets`: LeRobot v3 or robomimic
   HDF5), a failed one is counted by reason, and the env starts the batch's next episode.

``--method dexmimicgen_plus`` is the paper's baseline: IK without collisions with the torso and
arms free, a straight line to the base goal, linear joint interpolation to the IK solution, no
planning. a_t[e] are the source's commanded hand poses (the forward kinematics of its upper-body
joint targets, MimicGen's actions: a squeezing palm was commanded inside the box); joint targets
go through the gravity-compensating :class:`~hmg_warp.control.UpperBodyController`. The default
embodiment is the floating one: the legged one runs the shipped leg policy, which is still too
weak to hold its place under a raised arm (issue 3). Nothing loops over
environments in Python; every env's streams are recorded on the device, and an episode is
copied to the host once, when it ends successfully.
"""

from __future__ import annotations

import os

if __name__ == "__main__":
    # One OpenMP thread for the host-side numpy/torch work, read when they are imported (an
    # H200 machine's 16 cores: 8192 push_button demos at 4096 envs took 33.2 s against 58.4 s
    # with the default threads, bench/ray_overhead.py at f3e82ea). Ray workers get it from Ray.
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import contextlib
import json
import pathlib
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Iterator, Literal

import numpy as np
import torch
import warp as wp

import hmg_warp.tasks as tasks
from hmg_warp.demos import Demo, DemoFormatError, load, resolve, shipped
from hmg_warp.locomotion import has_fallen
from hmg_warp.poses import compose_poses, invert_poses, mats_to_quat, transform_poses, yaw_of
from hmg_warp.robot import STAND_HEIGHT_M
from hmg_warp.sim import SimCfg

__all__ = ["GenerateCfg", "Generator", "Batch", "generate", "stream", "transform_poses", "FAILURES", "source_demo"]

CONTROL_HZ = 50.0
# Why an attempt was discarded (the first reason that applies); index 0 is success.
FAILURES = ("base_plan_failed", "base_not_reached", "ik_exhausted", "arm_plan_failed", "fell", "physics_unstable",
            "task_failed")
_REASON = {n: i + 1 for i, n in enumerate(FAILURES)}


@dataclass
class GenerateCfg:
    task: str = "push_button"  # a task of hmg_warp.tasks.names(), or "all"
    demo: str | None = None  # source demo file or shipped name (default: the shipped one of task + embodiment)
    num_envs: int = 8  # parallel environments (thousands on a GPU)
    # Episodes each env runs per batch, one after another: an env whose episode ends (a success,
    # or its first failed plan or check) resets to a fresh layout and starts the next while the
    # others go on, so a batch waits for its slowest episode once, not once per round.
    episodes_per_env: int = 2
    num_demos: int = 8  # successful demos to write per task
    out: str = "data/generated"  # output folder (one sub-folder per task with --task all)
    format: Literal["lerobot", "hdf5"] = "lerobot"  # LeRobot v3 or robomimic HDF5
    device: str | None = None  # a Warp device ("cuda:0", "cpu"); default: Warp's (the GPU where there is one)
    seed: int = 0  # the episodes' layouts, noise and planner draws; one seed, one dataset
    embodiment: Literal["floating", "legged"] = "floating"  # legged: the legs walk by the RL leg policy
    leg_policy: str | None = None  # legged: an exported leg policy (default: the shipped one)
    # dexmimicgen_plus: the baseline, straight-line moves without planning or collision-aware IK
    method: Literal["hmg", "dexmimicgen_plus"] = "hmg"
    # rad, sigma of the noise on executed upper-body targets (stored noise-free); 0 = off. Default:
    # the task's, 0.01 (0.005 on box_lift_floor: at 0.01 the jitter shook the 1.5 kg crate down
    # the palms' grip below the target height, CPU 2 envs x 2 batches: 1/4, 0.005: 4/4, 0: 4/4).
    motion_noise: float | None = None
    init_noise: bool = True  # sample the robot's start pose around the nominal one (off: the nominal pose)
    # Stop after this many attempts (default: 20 x num-demos, at least one batch; a batch is
    # num-envs x episodes-per-env attempts).
    max_attempts: int | None = None
    resume: bool = False  # continue the dataset in --out up to --num-demos
    # Successful episodes are written as their envs finish, gathered into one file every this
    # many seconds (and when --num-demos is reached or a batch ends); 0 = one write per control
    # step in which some finished. A kill loses at most the episodes of the last flush_s.
    flush_s: float = 10.0
    shard: str | None = None  # "I/N": run batches I, I+N, ... (merge shards with python -m hmg_warp.datasets merge)
    progress: bool = True  # a tqdm bar (successes, DGSR, demos/h)
    base_samples: int = 64  # candidate base paths per env (BasePlanCfg.num_samples)
    # Base paths are checked every base_step_m or closer along the batch's longest straight move
    # (BasePlanCfg.max_step_m). drill_lift_obstacle (a 2 m move around a shelf, 48 waypoints),
    # CPU, 2 envs x rng 0, 1, with the segment test that sums both ends' clearances: 4/4 at
    # 0.015 (planning 11.8 s in the second batch) and at 0.03 (7.4 s), 3/4 at 0.06 (a base plan
    # failed). (With the earlier min-clearance test, 0.03 gave 0/2 and 0.015 1/2.)
    base_step_m: float = 0.03
    # Envs that base_samples left without a base path sample again with this many (0 = off), so
    # only the hard ones pay. drill_lift_obstacle, CPU, 2 envs, one batch: base_plan_failed 1/2
    # with 64 samples, 0/2 with 256 from the start, 1/2 with 64 and this retry (sampling luck:
    # two envs are a sign, not a rate).
    base_retry_samples: int = 256
    # Base paths follow the shortest route around the props' footprints (BasePlanCfg.route);
    # False (--no-base-route): sampled around the straight line, as before routes (an ablation).
    base_route: bool = True
    arm_samples: int = 64  # candidate arm motions per env (PlanCfg.num_samples)
    ik_candidates: int = 4  # IK solutions per env tried for the arm plan (the paper's batch Q), best first
    settle_s: float = 0.5  # standing still after a walk, and before the final check
    # An env due for a base or arm plan stands up to this long for others to share the planner
    # call (0: each plans the step it arrives).
    plan_wait_s: float = 0.2
    # Joint groups the IK moves for a skill. Default: the task's ("arms"; "arms", "waist" for the
    # drill grasps, which lean to reach: drill_lift on the CPU, 2 envs, gave 0/2 with the arms
    # alone and 2/2 with the waist; the waist holds the whole torso and saturates its motors when
    # it leans without need, so it is not on everywhere). Legged, the default adds the waist.
    track_groups: tuple[str, ...] | None = None
    max_walk_s: float = 15.0  # a walk not at its base goal after this long fails (base_not_reached)
    # Ray (hmg_warp.distributed): shards over a cluster's GPUs, merged into --out at the end.
    ray: bool = False  # run --num-shards shards as Ray tasks (pip install hmg_warp[ray])
    ray_address: str | None = None  # an existing cluster ("auto", "ray://host:10001"); default: start a local one
    num_gpus: int = 1  # GPUs the Ray run uses
    num_shards: int | None = None  # default: one per GPU (more: a GPU runs its shards in turn)
    ray_retries: int = 3  # restarts of a shard whose worker dies (each resumes what the shard wrote)

    def validate(self):
        """Raise ValueError naming the bad option and the fix."""
        known = tasks.names()
        if self.task != "all" and self.task not in known:
            raise ValueError(f"--task {self.task!r}: unknown; tasks are {known} or 'all'")
        for name in ("num_envs", "episodes_per_env", "num_demos", "base_samples", "arm_samples", "ik_candidates",
                     "num_gpus"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be >= 1")
        if self.base_retry_samples < 0:
            raise ValueError(f"--base-retry-samples {self.base_retry_samples}: must be >= 0 (0 = no retry)")
        if not self.base_step_m > 0:
            raise ValueError(f"--base-step-m {self.base_step_m}: must be > 0 (metres between checked base poses)")
        if self.max_attempts is not None and self.max_attempts < 1:
            raise ValueError(f"--max-attempts {self.max_attempts}: must be >= 1")
        if self.shard is not None:
            _parse_shard(self.shard)
        if self.ray and self.shard is not None:
            raise ValueError("--ray with --shard: the Ray launcher assigns the shards itself; drop --shard")
        if self.num_shards is not None and self.num_shards < 1:
            raise ValueError(f"--num-shards {self.num_shards}: must be >= 1")
        if self.flush_s < 0:
            raise ValueError(f"--flush-s {self.flush_s}: must be >= 0 (0 = write each step's finished episodes)")
        if self.plan_wait_s < 0:
            raise ValueError(f"--plan-wait-s {self.plan_wait_s}: must be >= 0 (0 = plan on arrival)")
        if self.ray_retries < 0:
            raise ValueError(f"--ray-retries {self.ray_retries}: must be >= 0")
        if self.motion_noise is not None and self.motion_noise < 0:
            raise ValueError(f"--motion-noise {self.motion_noise}: must be >= 0 (0 turns it off)")
        if self.leg_policy is not None and not pathlib.Path(self.leg_policy).is_file():
            raise ValueError(f"--leg-policy {self.leg_policy}: no such file; pass an exported policy.pt "
                             "(train/locomotion.py writes <run>/exported/policy.pt) or drop it for the shipped one")
        return self


def _parse_shard(shard: str | None) -> tuple[int, int]:
    if shard is None:
        return 0, 1
    try:
        i, n = (int(v) for v in shard.split("/"))
    except ValueError:
        i, n = -1, 0
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard {shard!r}: expected I/N with 0 <= I < N, e.g. 0/4")
    return i, n


def source_demo(task: str, embodiment: str, demo: str | None = None) -> pathlib.Path:
    """The source demo file for ``task``: ``demo`` (a file or shipped name), else the shipped
    ``<task>_<embodiment>`` demo."""
    if demo is not None:
        return resolve(demo)
    ship = shipped()
    name = f"{task}_{embodiment}"
    if name not in ship and f"{task}_floating" in ship:
        name = f"{task}_floating"  # what a demo gives the generator (hand, object and base paths) fits both
    if name not in ship:
        raise FileNotFoundError(f"--task {task}: no shipped {embodiment} source demo (shipped: {sorted(ship)}); "
                                "record one (hmg_warp.teleop) and pass --demo FILE")
    return ship[name]


def _in_heading(dx, dy, yaw) -> np.ndarray:
    """(..., 2): world displacements (dx, dy) in the frame of heading ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def _heading_velocity(base_pose: np.ndarray, hz: float, window_s: float = 1.0) -> np.ndarray:
    """(T, 3) [vx, vy (heading frame), yaw rate] of a base path (T, 4) [x, y, yaw, z], each a
    centred mean over ``window_s`` (a legged pelvis sways and twists within every step)."""
    p = np.asarray(base_pose, np.float64)
    d = np.diff(p[:, :3], axis=0, prepend=p[:1, :3])
    d[:, 2] = np.angle(np.exp(1j * d[:, 2]))
    k = max(1, int(round(window_s * hz)))
    m = np.stack([np.convolve(np.pad(d[:, i], (k // 2, k - 1 - k // 2), mode="edge"), np.ones(k) / k, "valid")
                  for i in range(3)], 1) * hz
    return np.concatenate([_in_heading(m[:, 0], m[:, 1], p[:, 2]), m[:, 2:]], 1)


def track_base(rel, vel, origin, pose, fc, integral=None, ki: float = 0.0, dt: float = 1.0 / CONTROL_HZ,
               i_max: float = 0.3) -> torch.Tensor:
    """(N, 3) [vx, vy (heading frame), yaw rate] commands that move each base along a source's
    motion, moved to ``origin`` (N, 3) [x, y, yaw], where this robot stood at the skill's start:
    ``rel`` (N, 3) is the source's pose of this frame relative to its own at the skill's start
    ([x, y] in that heading frame, yaw), ``vel`` (N, 3) its smoothed velocity (the feed-forward);
    outside the FollowerCfg ``fc``'s tolerances of that pose, a proportional correction towards
    it from the measured ``pose`` (N, >= 3) is added (inside them the legs' sway is left alone,
    as the follower leaves it at a goal). ``integral`` (N, 3), updated in place: the error's
    integral (heading frame, every step), added with gain ``ki`` (1/s^2) and held within
    ``i_max`` of command: a steady push (the press's reaction) is met without a standing
    error. Clamped to the follower's command box."""
    co, so = torch.cos(origin[:, 2]), torch.sin(origin[:, 2])
    ex_w = origin[:, 0] + co * rel[:, 0] - so * rel[:, 1] - pose[:, 0]
    ey_w = origin[:, 1] + so * rel[:, 0] + co * rel[:, 1] - pose[:, 1]
    c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
    ex, ey = c * ex_w + s * ey_w, -s * ex_w + c * ey_w
    eyaw = origin[:, 2] + rel[:, 2] - pose[:, 2]
    eyaw = torch.atan2(torch.sin(eyaw), torch.cos(eyaw))
    out = (torch.hypot(ex, ey) > fc.tol_pos_m) | (eyaw.abs() > fc.tol_yaw_rad)
    v = vel + torch.stack([fc.kp_pos * ex, fc.kp_pos * ey, fc.kp_yaw * eyaw], 1) * out[:, None]
    if integral is not None and ki > 0.0:
        lim = i_max / ki
        integral.add_(torch.stack([ex, ey, eyaw], 1) * dt).clamp_(-lim, lim)
        v = v + ki * integral
    return torch.stack([v[:, 0].clamp(*fc.vx), v[:, 1].clamp(-fc.vy_max, fc.vy_max),
                        v[:, 2].clamp(-fc.yaw_rate_max, fc.yaw_rate_max)], 1)


def source_demos(task: str, embodiment: str, demo: str | None = None) -> list[pathlib.Path]:
    """The source demo files: ``demo`` as a comma-separated list of files or shipped names (each
    file may hold several demos), else the shipped ``<task>_<embodiment>`` demo."""
    if demo is None or "," not in demo:
        return [source_demo(task, embodiment, demo)]
    return [source_demo(task, embodiment, d.strip()) for d in demo.split(",") if d.strip()]


class _Sources:
    """Several source demos of one task, each env drawing one per episode (paper: "the source
    demonstration is selected per episode"): the demos' streams stacked and padded with their
    last frame, so a batch gathers its envs' segments in one indexing op."""

    def __init__(self, demos: list[tuple[str, Demo]]):
        first_where, first = demos[0]
        key = lambda d: (sorted((s["name"], s["eef"], s["frame"]) for s in d.skills),  # noqa: E731
                         sorted(map(tuple, d.precedence)), sorted(map(tuple, d.concurrency)))
        for where, d in demos[1:]:
            if key(d) != key(first):
                raise DemoFormatError(f"--demo {where}: skills (names, hands, frames, precedence, concurrency) "
                                      f"differ from {first_where}; every source demo of a run needs the same "
                                      "skill graph")
        self.num = len(demos)
        T = max(len(d.time) for _, d in demos)

        def stack(get):
            out = []
            for _, d in demos:
                a = np.asarray(get(d), dtype=np.float32)
                out.append(np.concatenate([a, np.repeat(a[-1:], T - len(a), 0)]) if len(a) < T else a)
            return np.stack(out)

        self.base_pose = stack(lambda d: d.base_pose)
        self.upper_body = stack(lambda d: d.upper_body)
        self.hands = stack(lambda d: d.hands)
        self.base_command = stack(lambda d: d.base_command)
        self.base_vel = stack(lambda d: _heading_velocity(d.base_pose, d.control_hz))
        self.eef = {e: stack(lambda d, e=e: d.eef[e]) for e in first.eef}
        # The measured waist and arm joints (a legged demo's joint columns start with the legs).
        self.upper_pos = stack(lambda d: d.joint_pos[:, -d.upper_body.shape[1]:])
        self.objects = {f: stack(lambda d, f=f: d.objects[f]) for f in first.objects}
        self.span = {s["name"]: np.array([[int(x["start"]), int(x["end"])] for _, d in demos
                                          for x in d.skills if x["name"] == s["name"]]) for s in first.skills}

    def commanded_eef(self, robot, upper_qadr: np.ndarray, device) -> dict[str, np.ndarray]:
        """The hand poses the source commanded (the operator's targets, MimicGen's actions) per
        frame: the achieved pose moved by the difference between the forward kinematics of the
        commanded and of the measured upper-body joints (both at the same stand, so the base
        cancels). They differ from the achieved ones where the PD arms sag, and where a hand
        pushes into a contact: a squeezing palm was commanded 5 cm inside the box."""
        from hmg_warp.kinematics import fk_sites

        D, T = self.upper_body.shape[:2]
        q = np.tile(robot.stand_qpos(), (2, D * T, 1))
        q[0][:, upper_qadr] = self.upper_pos.reshape(D * T, -1)
        q[1][:, upper_qadr] = self.upper_body.reshape(D * T, -1)
        pos, quat = fk_sites(robot, q.reshape(2 * D * T, -1), device=device)
        f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        out = {}
        for e in self.eef:
            sid = robot.site_id(e)
            fk = f32(np.concatenate([pos[:, sid], quat[:, sid]], 1)).reshape(2, D * T, 7)
            rel = compose_poses(invert_poses(fk[0]), fk[1])  # commanded in the measured hand's frame
            out[e] = compose_poses(f32(self.eef[e]).reshape(D * T, 7), rel).reshape(D, T, 7).numpy()
        return out

    def layer_span(self, names: list[str], pick: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per env: the (start, end) frames of the layer of skills ``names`` in its demo."""
        sp = np.stack([self.span[n] for n in names])  # (skills, demos, 2)
        return sp[:, :, 0].min(0)[pick], sp[:, :, 1].max(0)[pick]

    @staticmethod
    def segment(a: np.ndarray, pick: np.ndarray, start: np.ndarray, end: np.ndarray, length: int) -> np.ndarray:
        """(N, length, ...) frames ``start ..`` of each env's demo, held at its ``end - 1``."""
        t = np.minimum(start[:, None] + np.arange(length)[None], end[:, None] - 1)
        return a[pick[:, None], t]


@dataclass
class Batch:
    """One batch of E episodes (``episodes_per_env`` on each of the N envs, one after another):
    per episode its success and failure reason (0 = success, else 1 + index in FAILURES, -1:
    not finished, for a batch stopped early or one still running), the env that ran it and its frames there (``start``, ``length``), its initial
    state and skill steps; ``data`` holds every recorded stream of every env as (N, T, ...)
    tensors on the generator's device (:meth:`episodes` cuts them into episodes)."""

    success: torch.Tensor  # (E,)
    reason: torch.Tensor  # (E,)
    data: dict[str, torch.Tensor]  # per env (N, T, ...)
    skills: list[dict]  # the layers' skills, as in the source demo
    env: np.ndarray  # (E,) the env each episode ran on
    start: np.ndarray  # (E,) its first frame in data
    length: np.ndarray  # (E,) its frames
    init: dict[str, torch.Tensor] = field(default_factory=dict)  # init_qpos (E, nq), mocap poses
    skill_start: dict[str, np.ndarray] = field(default_factory=dict)  # per skill (E,), from the episode's start
    skill_end: dict[str, np.ndarray] = field(default_factory=dict)
    source: np.ndarray | None = None  # (E,) the index of its source demo
    timing: dict[str, float] = field(default_factory=dict)

    def episodes(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """The episodes ``rows`` as (n, T, ...) streams (T their longest; a shorter one holds
        its last frame), their ``episode_length`` (n,) and initial state, on the device."""
        rows = torch.as_tensor(rows, dtype=torch.long).flatten()
        first = next(iter(self.data.values()))
        dev = first.device
        length = torch.as_tensor(self.length, device=dev)[rows.to(dev)]
        T = int(length.max()) if len(rows) else 0
        env = torch.as_tensor(self.env, device=dev)[rows.to(dev)]
        t = torch.as_tensor(self.start, device=dev)[rows.to(dev)][:, None] + torch.minimum(
            torch.arange(T, device=dev)[None], (length - 1).clamp(min=0)[:, None])
        out = {k: v[env[:, None], t] for k, v in self.data.items()}
        out.update({k: v[rows.to(v.device)] for k, v in self.init.items()})
        out["episode_length"] = length
        return out


class _Clock:
    """Wall time per phase; synchronises the device at phase boundaries so GPU work is billed
    to the phase that launched it."""

    def __init__(self, device):
        self.device, self.t = device, {}

    @contextlib.contextmanager
    def __call__(self, name: str):
        wp.synchronize_device(self.device)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            wp.synchronize_device(self.device)
            self.t[name] = self.t.get(name, 0.0) + time.perf_counter() - t0


class Generator:
    def __init__(self, cfg: GenerateCfg, demo_path=None):
        from hmg_warp.collision import SphereCollision
        from hmg_warp.ik import IKCfg, WholeBodyIK
        from hmg_warp.observe import HybridActuator, StateReader
        from hmg_warp.spheres import robot_spheres

        self.cfg = cfg
        paths = [pathlib.Path(p) for p in demo_path] if isinstance(demo_path, (list, tuple)) else (
            [pathlib.Path(demo_path)] if demo_path else source_demos(cfg.task, cfg.embodiment, cfg.demo))
        demos = []
        for path in paths:
            for i, d in enumerate(load(path)):
                where = f"{path} (demo {i})"
                if cfg.task != "all" and d.task != cfg.task:
                    raise ValueError(f"--demo {where}: a {d.task!r} demo, not {cfg.task!r}; pass demos of that task")
                if not d.skills:
                    raise DemoFormatError(f"{where}: skills: no skill segmentation; annotate the demo's skills first")
                demos.append((where, d))
        self.src = demos[0][1]
        self.sources = _Sources(demos)
        self.env = tasks.make(self.src.task, cfg.num_envs, cfg.device, cfg.embodiment, seed=cfg.seed,
                              sim_cfg=SimCfg(nworld=cfg.num_envs, device=cfg.device, substeps=4, nconmax=128,
                                             njmax=512))
        env = self.env
        self.dev = env.device
        self.wdev = env.sim.device
        self.clock = _Clock(self.wdev)
        r = env.robot
        self.obs, self.act = StateReader(env), HybridActuator(env, cfg.leg_policy)
        self.fallen = torch.zeros(cfg.num_envs, dtype=torch.bool, device=self.dev)
        self.props = self.obs.props
        self.col = SphereCollision(r, robot_spheres(r, device=self.wdev), device=self.wdev, num_envs=cfg.num_envs)
        self.ik = WholeBodyIK(r, IKCfg(), device=self.wdev, collision=self.col)
        self.sphere_bodies = [r.model.body(int(b)).name for b in np.unique(self.col.sphere_body_np)]
        self.upper_qadr, self.upper_qadr_t = self.obs.upper_qadr, self.obs.upper_qadr_t
        self.eef_cmd = self.sources.commanded_eef(r, self.upper_qadr, self.wdev)
        self.layers = self._layers()
        m = env.mjm
        self.movable = {p.name for p in env.task.placements if m.body_jntnum[m.body(p.name).id] > 0}
        self._prop_spheres: dict = {}
        self.track_groups = cfg.track_groups or tuple(env.task.params.get("track_groups", ("arms",)))
        # How much the tracking IK weighs the hand's orientation (1 rad^2 against 1 m^2): the box
        # squeezes hold the palms flat on its sides, as the operator did.
        self.track_rot_weight = float(env.task.params.get("track_rot_weight", self.ik.cfg.rot_weight))
        self.motion_noise = float(cfg.motion_noise if cfg.motion_noise is not None
                                  else env.task.params.get("motion_noise", 0.01))

    # -- source demo ------------------------------------------------------------------------
    def _layers(self):
        """The demo's skills scheduled by :func:`hmg_warp.skills.skill_layers` (precedence and
        concurrency): [[skill...]] per layer (each env's frames of a layer: :meth:`_Sources.layer_span`)."""
        from hmg_warp.skills import skill_layers

        by_name = {s["name"]: s for s in self.src.skills}
        layers = skill_layers({n: s["eef"] for n, s in by_name.items()}, self.src.precedence, self.src.concurrency)
        return [[by_name[n] for n in layer] for layer in layers]

    # -- helpers ----------------------------------------------------------------------------
    def _world(self, carried=None):
        """The props of every env as collision boxes (their box geoms; other shapes by their
        boxes). ``carried`` {prop: (N,) bool}: props held in a hand (their spheres ride on it,
        :meth:`_hold`), left out of those envs' worlds."""
        import mujoco

        from hmg_warp.collision import World

        m, env = self.env.mjm, self.env
        nrb = env.robot.model.nbody
        geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] >= nrb and m.geom_contype[g]]
        gx = env.sim.d.geom_xpos.numpy()[:, geoms]
        quat = mats_to_quat(env.sim.d.geom_xmat.numpy()[:, geoms])
        half = np.array([m.geom_size[g] if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_BOX)
                         else np.full(3, m.geom_rbound[g] * 0.75) for g in geoms])
        N = env.num_envs
        half = np.array(np.broadcast_to(half, gx.shape))
        for prop, envs in (carried or {}).items():
            cols = m.geom_bodyid[geoms] == m.body(prop).id
            gx[np.ix_(envs, cols)] = (0.0, 0.0, -100.0)
            half[np.ix_(envs, cols)] = 0.0
        return World.make(N, boxes=(gx, quat.reshape(N, len(geoms), 4), half), device=self.wdev)

    def _hold(self, rows: np.ndarray, last_frame: dict, hands: torch.Tensor, carried: dict):
        """The props the envs ``rows`` carry into a layer: hand ``e`` holds the movable prop its
        last skill acted on while it stays closed (opening < 1 cm; ``hands`` (len(rows), 2)).
        Their sphere models ride on the hand (collision ``attach``) for this layer's plans; a prop
        that both hands hold (a box squeezed between the palms) rides on the left and collides
        with neither. Updates ``carried`` {prop: (N,) bool} in ``rows``."""
        from scipy.spatial.transform import Rotation

        from hmg_warp.spheres import body_collision_mesh, object_spheres

        N = self.env.num_envs
        for side in ("left", "right"):
            self.col.detach(side, rows)
        for mask in carried.values():
            mask[rows] = False
        closed = (hands < 0.01).cpu().numpy()
        mat = lambda q: Rotation.from_quat(np.asarray(q, np.float64)[:, [1, 2, 3, 0]]).as_matrix()  # noqa: E731
        both = self._held_in_both(last_frame, hands)
        both = np.zeros(len(rows), bool) if both is None else both
        for eef, prop in last_frame.items():
            side = eef.split("_")[0]
            if prop not in self.movable or side not in ("left", "right"):
                continue
            sel = np.flatnonzero(closed[:, 0 if side == "left" else 1] & ~(both & (side == "right")))
            if len(sel) == 0:
                continue
            envs = rows[sel]
            if prop not in self._prop_spheres:
                mesh = body_collision_mesh(self.env.mjm, self.env.mjm.body(prop).id)
                self._prop_spheres[prop] = object_spheres(mesh, 16, device=self.wdev)
            sph = self._prop_spheres[prop]
            hb = self.col.hand_body[side]
            R_h = mat(self.env.sim.d.xquat.numpy()[envs, hb])
            p_h = self.env.sim.d.xpos.numpy()[envs, hb].astype(np.float64)
            R_o = mat(self.env.object_quat(prop)[envs].cpu().numpy())
            p_o = self.env.object_pos(prop)[envs].cpu().numpy().astype(np.float64)
            T = np.tile(np.eye(4), (len(envs), 1, 1))
            T[:, :3, :3] = np.einsum("eji,ejk->eik", R_h, R_o)
            T[:, :3, 3] = np.einsum("eji,ej->ei", R_h, p_o - p_h)
            self.col.attach(side, envs, sph.centers, sph.radii, T, both_hands=both[sel])
            carried.setdefault(prop, np.zeros(N, bool))[envs] = True

    def _held_in_both(self, last_frame: dict, hands: torch.Tensor) -> np.ndarray | None:
        """(n,) bool: the rows whose hands (openings ``hands`` (n, 2)) are both closed on the
        movable prop both their last skills acted on (a box squeezed between the palms); None
        where the last skills of the two hands did not share one movable prop."""
        prop = last_frame.get("left_hand")
        if prop is None or prop != last_frame.get("right_hand") or prop not in self.movable:
            return None
        return (hands < 0.01).all(1).cpu().numpy()

    def _regrasp(self, targets, rows, eef, prop, held, pick, start):
        """Hand targets (n, L, 7) of the envs ``rows`` that carry the held ``prop`` where the
        source carried its own: each is right-multiplied by G_src inv(G_now), with G the prop's
        pose in the hand frame (the source's at the skill's start, this env's now), so the prop's
        path follows the source's however this env's grasp sits (a generated drill grasp pitches
        up to 20 degrees unlike the source's, and was put down tilted). Rows not in ``held`` (n,)
        bool keep theirs; ``pick``, ``start`` (n,) the rows' demos and skill starts."""
        S, dev = self.sources, self.dev
        f32 = lambda a: torch.as_tensor(a, dtype=torch.float32, device=dev)  # noqa: E731
        side = 0 if eef.startswith("left") else 1
        r = torch.as_tensor(rows, device=dev)
        h_now = self.obs.eef()[r, side]
        o_now = torch.cat([self.env.object_pos(prop)[r], self.env.object_quat(prop)[r]], 1)
        g_now = compose_poses(invert_poses(h_now), o_now)
        g_src = compose_poses(invert_poses(f32(S.eef[eef][pick, start])), f32(S.objects[prop][pick, start]))
        delta = compose_poses(g_src, invert_poses(g_now))
        return torch.where(held.to(dev)[:, None, None], compose_poses(targets, delta), targets)

    def _base_pose(self) -> torch.Tensor:
        return self.obs.base_pose()

    def _apply(self, upper, hands, cmd):
        with self.clock("policy" if self.act.legged else "physics"):
            self.act.set(upper, hands, cmd)
        with self.clock("physics"):
            self.env.sim.step()
        if self.act.legged:  # the leg policy's training criterion
            self.fallen |= has_fallen(self.env.qpos)

    def _unstable(self) -> torch.Tensor:
        q, v = self.env.qpos, self.env.qvel
        return ~torch.isfinite(q).all(1) | ~torch.isfinite(v).all(1) | (v.abs().max(1).values > 1e3)

    def _reset(self, rng: np.random.Generator, rows: np.ndarray | None = None):
        """Fresh layouts from ``rng`` for every env, or for the envs ``rows`` only."""
        env = self.env
        env.rng = rng
        layout = env.sample_layout()
        if not self.cfg.init_noise:
            layout["robot"][:, [0, 1, 3]] = 0.0
        env.reset(layout, rows)
        self.act.reset(rows)
        if rows is None:
            self.fallen.zero_()
        else:
            self.fallen[torch.as_tensor(rows, device=self.dev)] = False

    # -- one batch --------------------------------------------------------------------------
    def run_batch(self, rng: np.random.Generator, on_episodes=None) -> Batch:
        """``num_envs * episodes_per_env`` episodes, each env through its own phases
        (:class:`_Episodes`). ``on_episodes(batch, rows)``, if given, is called in the control
        step in which the successful episodes ``rows`` finished, with the batch so far
        (:meth:`Batch.episodes` cuts them out; the streams are views, valid during the call); a
        true return stops the batch there: its unfinished episodes keep reason -1 (not
        attempted)."""
        return _Episodes(self, rng, on_episodes).run()

    def _plan_to_candidates(self, q_np, sol, targets_all, eefs, world, env_ids, rng, q_env):
        """Algorithm 1's loop over the IK batch Q, all at once: the best ``ik_candidates``
        solutions of every env ``env_ids`` (n,) from ``q_np`` (n, nq) (best first) are checked
        for reaching the targets and planned to in one batched call; each env takes its first
        feasible one. ``q_env`` (num_envs, nq): every env's configuration now. Returns (traj (n,
        L, 17), lengths (n,), any candidate reaches (n,), a reaching one was planned (n,))."""
        from hmg_warp.kinematics import fk_sites
        from hmg_warp.planning import PlanCfg, plan_joint_motion

        cfg, r = self.cfg, self.env.robot
        N = q_np.shape[0]
        K = max(1, min(cfg.ik_candidates, sol.q_all.shape[1]))
        cand = np.repeat(q_np[:, None], K, 1)
        cand[:, :, self.upper_qadr] = sol.q_all[:, :K][:, :, self.upper_qadr]
        cand = cand.reshape(N * K, -1)
        pos, _ = fk_sites(r, cand, device=self.wdev)
        err = np.zeros(N * K)
        for e in eefs:
            want = np.repeat(targets_all[e][:, 0, :3].cpu().numpy(), K, 0)
            err = np.maximum(err, np.linalg.norm(pos[:, r.site_id(e)] - want, axis=1))
        reach = (err <= self.ik.cfg.pos_tol_m * 1.5).reshape(N, K)
        reach[:, 0] |= sol.success  # the solver's own verdict on its best
        # The robot stands where it is: spheres that already touch a prop there (a hand under the
        # table's edge; the model is conservative) shrink until they clear it, for this plan only.
        with self.col.shrink_in_collision(q_env, world, self.sphere_bodies):
            plan = plan_joint_motion(np.repeat(q_np, K, 0), cand, ("arms", "waist"), world,
                                     PlanCfg(num_samples=cfg.arm_samples, seed=int(rng.integers(1 << 30))),
                                     collision=self.col, env=np.repeat(env_ids, K))
        feasible = reach & plan.success.reshape(N, K)
        first = np.argmax(feasible, 1)  # the first feasible candidate (0 when none: the env fails anyway)
        pick = np.arange(N) * K + first
        # The picked rows only, evaluated on the device (the candidates' trajectories never
        # come to the host).
        return (plan.traj_torch(pick, cols=self.upper_qadr), plan.length[pick], reach.any(1), feasible.any(1))

    def demos(self, batch: Batch, rows: torch.Tensor) -> list[Demo]:
        """Host copies of the episodes ``rows`` of ``batch`` (one transfer per stream)."""
        h = {k: v.double().cpu().numpy() for k, v in batch.episodes(rows).items()}
        out = []
        for i, r in enumerate(rows.cpu().tolist()):  # host-side packing of finished episodes for the writer
            T = int(batch.length[r])
            e = {k: v[i] if k.startswith("init_") else v[i, :T] for k, v in h.items() if k != "episode_length"}
            out.append(Demo(task=self.src.task, embodiment=self.cfg.embodiment, time=np.arange(T) / CONTROL_HZ,
                            init_qpos=e["init_qpos"], joint_pos=e["joint_pos"], joint_vel=e["joint_vel"],
                            base_pose=e["base_pose"],
                            eef={"left_hand": e["eef"][:, 0], "right_hand": e["eef"][:, 1]},
                            objects={p: e["objects"][:, j] for j, p in enumerate(self.props)},
                            upper_body=e["upper_body"], base_command=e["base_command"], hands=e["hands"],
                            skills=[{**sk, "start": int(batch.skill_start[sk["name"]][r]),
                                     "end": int(batch.skill_end[sk["name"]][r])} for sk in batch.skills],
                            precedence=list(self.src.precedence),
                            concurrency=list(self.src.concurrency),
                            init_mocap_pos=e.get("init_mocap_pos"), init_mocap_quat=e.get("init_mocap_quat"),
                            control_hz=CONTROL_HZ))
        return out


# An episode's phases (Algorithm 1 per env): each env moves on when its own phase is done.
_LAYER, _CARRY, _WALK, _SETTLE, _ARM, _TRACK, _FINAL, _DONE = range(8)


class _Episodes:
    """One batch of episodes, each env in its own phase: per layer, take the source's walking
    posture (CARRY), walk the planned base path (WALK), stand (SETTLE), move the arms to the
    first IK targets (ARM), track the adapted skill (TRACK); after the last layer stand and check
    success (FINAL). Every control step the envs whose phase ended move on together: the
    planners and the IK run once per step over all envs that enter that phase, and the physics
    steps every env at once, so an env that arrives early starts its grasp while others still
    walk. An episode ends at its own step (success, or the first failed plan or check); its env
    is reset to a freshly sampled layout and starts the batch's next episode while the others
    go on, until the batch's ``num_envs * episodes_per_env`` episodes have run. Everything is
    drawn from the batch's ``rng`` in step order, so a batch is the same wherever it runs."""

    def __init__(self, gen: Generator, rng: np.random.Generator, on_episodes=None):
        from hmg_warp.planning import BasePathFollower, FollowerCfg

        self.g, self.rng, self.on_episodes = gen, rng, on_episodes
        cfg, env, dev = gen.cfg, gen.env, gen.dev
        gen.clock.t = {}
        with gen.clock("bookkeeping"):
            gen._reset(rng)
        N = self.N = env.num_envs
        S = gen.sources
        self.hmg = cfg.method == "hmg"
        self.reason = torch.zeros(N, dtype=torch.long, device=dev)
        self.rec = _Recorder(gen, N)
        self.noise_gen = torch.Generator(device=dev).manual_seed(int(rng.integers(1 << 62)))
        self.pick = rng.integers(S.num, size=N) if S.num > 1 else np.zeros(N, dtype=np.int64)
        self.upper = env.qpos[:, gen.upper_qadr_t].clone()
        self.hands = torch.full((N, 2), 0.02, device=dev)
        self.hold = torch.tensor([0.0, 0.0, 0.0, STAND_HEIGHT_M], device=dev).repeat(N, 1)
        self.phase = torch.full((N,), _LAYER, dtype=torch.long, device=dev)
        self.layer = torch.zeros(N, dtype=torch.long, device=dev)
        self.k = torch.zeros(N, dtype=torch.long, device=dev)  # steps taken in the phase
        self.limit = torch.zeros(N, dtype=torch.long, device=dev)  # the phase's length
        # Episodes: the first N start on envs 0..N-1; each env that finishes takes the next.
        E = self.quota = N * cfg.episodes_per_env
        self.slot_ep = np.arange(N)
        self.next_ep = N
        self.ep_env = np.zeros(E, np.int64)
        self.ep_env[:N] = np.arange(N)
        self.ep_start = np.zeros(E, np.int64)
        self.ep_len = np.zeros(E, np.int64)
        self.ep_reason = np.full(E, -1, np.int64)  # -1 until it finishes
        self.succeeded: list[np.ndarray] = []  # successful episodes that ended since the last yield
        self.ep_source = np.zeros(E, np.int64)
        self.ep_source[:N] = self.pick
        init = self.rec.initial()
        self.ep_init = {k: torch.zeros((E, *v.shape[1:]), dtype=v.dtype, device=v.device) for k, v in init.items()}
        for k, v in init.items():
            self.ep_init[k][:N] = v
        # Per layer: its skills' ends, frames, and what each hand may hold from earlier layers.
        self.layers = gen.layers
        self.spans = [S.layer_span([sk["name"] for sk in layer], self.pick) for layer in self.layers]
        self.eefs = list(dict.fromkeys(sk["eef"] for layer in self.layers for sk in layer))
        self.in_layer = torch.tensor([[any(sk["eef"] == e for sk in layer) for e in self.eefs]
                                      for layer in self.layers], dtype=torch.bool, device=dev)
        self.frame_of = [{sk["eef"]: sk["frame"] for sk in layer} for layer in self.layers]
        self.last_frame, held = [], {}
        for fo in self.frame_of:
            self.last_frame.append(dict(held))
            held.update(fo)
        self.Lbuf = max(1, max(int((e - s).max()) for s, e in self.spans))
        f = torch.zeros
        self.targets = {e: f(N, self.Lbuf, 7, device=dev) for e in self.eefs}
        self.seg_hands = f(N, self.Lbuf, 2, device=dev)
        self.seg_cmd = f(N, self.Lbuf, 4, device=dev)
        self.seg_hold = f(N, 4, device=dev)
        # Legged: the source's base motion within the skill, relative to its pose at the skill's
        # start ([x, y] in that heading frame, yaw), its smoothed velocity, and this env's origin.
        self.seg_rel = f(N, self.Lbuf, 3, device=dev)
        self.seg_vel = f(N, self.Lbuf, 3, device=dev)
        self.track_origin = f(N, 3, device=dev)  # the layer's walk goal [x, y, yaw]
        self.traj = f(N, 1, len(gen.upper_qadr), device=dev)  # CARRY's or ARM's joint path
        self.traj_len = torch.ones(N, dtype=torch.long, device=dev)
        frames = {sk["frame"] for layer in self.layers for sk in layer}
        self.now = {fr: f(N, 7, device=dev) for fr in frames}  # each skill object's pose at its layer's start
        self.q_track = f(N, env.robot.nq, device=dev)
        self.carried: dict[str, np.ndarray] = {}
        self.skill_start = {sk["name"]: np.zeros(N, np.int64) for layer in self.layers for sk in layer}
        self.skill_end = {n: np.zeros(N, np.int64) for n in self.skill_start}
        self.ep_skill_start = {n: np.zeros(E, np.int64) for n in self.skill_start}
        self.ep_skill_end = {n: np.zeros(E, np.int64) for n in self.skill_start}
        # The floating base tracks its command exactly; the legs (the RL policy) to a few cm and
        # degrees, and the arm IK starts from wherever the base arrived. Legged walks arrive
        # within 4 cm / 0.1 rad, stepping at least 0.2 m/s and turning 0.2 rad/s until they do:
        # kp alone slows to a crawl the policy barely steps for (at 5 cm / 0.1, most walks never
        # arrived; at 8 cm / 0.15 they stopped ~8 cm short and the arm could not reach).
        tol = (FollowerCfg(tol_pos_m=0.04, tol_yaw_rad=0.1, min_speed_mps=0.2, min_yaw_rate=0.2) if gen.act.legged
               else FollowerCfg(tol_pos_m=0.02, tol_yaw_rad=0.03))
        self.follow_cfg = tol
        # Legged, inside a skill and until the check: the base holds the source's motion within
        # 2 cm / 0.05 rad, with an integral term that meets a steady push (a press's reaction
        # walked the robot 5-14 cm back off the button with the walk's tolerances alone).
        self.skill_cfg = replace(tol, tol_pos_m=0.02, tol_yaw_rad=0.05)
        self.skill_ki = 1.0
        self.skill_i = f(N, 3, device=dev)
        self.follower = BasePathFollower(np.zeros((N, 2, 4), np.float32), tol, device=gen.wdev,
                                         num_waypoints=np.zeros(N, np.int32))
        self.waiting: list[np.ndarray] = []  # envs whose episode ended this step
        self.walk_steps = int(cfg.max_walk_s * CONTROL_HZ)
        self.settle_steps = int(cfg.settle_s * CONTROL_HZ)
        self.plan_wait = int(round(cfg.plan_wait_s * CONTROL_HZ))
        self.free = gen.track_groups if self.hmg else ("arms", "waist")
        if gen.act.legged and gen.cfg.track_groups is None:
            # The legged base stops within centimetres of its goal, not on it: the skill IK may
            # lean (push_button's arms alone ended 3-6 cm short of the press).
            self.free = tuple(dict.fromkeys(self.free + ("waist",)))

    # -- helpers ----------------------------------------------------------------------------
    def f32(self, a):
        return torch.as_tensor(np.asarray(a), dtype=torch.float32, device=self.g.dev)

    def t(self, rows: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(rows, dtype=torch.long, device=self.g.dev)

    def fail(self, rows: np.ndarray, bad, name: str) -> np.ndarray:
        """Rows of ``rows`` where ``bad`` (len(rows),) bool fail with ``name`` (the first reason
        sticks) and stop; returns the others."""
        bad = np.asarray(bad, bool)
        if bad.any():
            r = self.t(rows[bad])
            self.reason[r] = torch.where(self.reason[r] == 0, _REASON[name], self.reason[r])
            self.end(rows[bad])
        return rows[~bad]

    def end(self, rows: np.ndarray):
        """The envs ``rows`` finish their episodes (reason 0: a success) and wait for a new one."""
        ep = self.slot_ep[rows]
        self.ep_len[ep] = self.rec.T - self.ep_start[ep]
        self.ep_reason[ep] = self.reason[self.t(rows)].cpu().numpy()
        self.succeeded.append(ep[self.ep_reason[ep] == 0])
        for n in self.skill_start:
            self.ep_skill_start[n][ep] = self.skill_start[n][rows] - self.ep_start[ep]
            self.ep_skill_end[n][ep] = self.skill_end[n][rows] - self.ep_start[ep]
        self.enter(rows, _DONE, 0)
        self.waiting.append(rows)

    def refill(self):
        """The envs that finished this step start the batch's next episodes (fresh layouts)."""
        g, S = self.g, self.g.sources
        rows = np.concatenate(self.waiting)[: self.quota - self.next_ep]
        self.waiting = []
        if rows.size == 0:
            return
        n = len(rows)
        with g.clock("bookkeeping"):
            g._reset(self.rng, rows)
        ep = np.arange(self.next_ep, self.next_ep + n)
        self.next_ep += n
        self.slot_ep[rows] = ep
        self.ep_env[ep], self.ep_start[ep] = rows, self.rec.T
        rt = self.t(rows)
        for k, v in self.rec.initial().items():
            self.ep_init[k][torch.as_tensor(ep, device=v.device)] = v[rt.to(v.device)]
        if S.num > 1:
            self.pick[rows] = self.rng.integers(S.num, size=n)
            self.spans = [S.layer_span([sk["name"] for sk in layer], self.pick) for layer in self.layers]
        self.ep_source[ep] = self.pick[rows]
        self.upper[rt] = g.env.qpos[rt][:, g.upper_qadr_t]
        self.hands[rt] = 0.02
        self.hold[rt] = torch.tensor([0.0, 0.0, 0.0, STAND_HEIGHT_M], device=g.dev)
        self.reason[rt] = 0
        self.layer[rt] = 0
        for side in ("left", "right"):
            g.col.detach(side, rows)
        for mask in self.carried.values():
            mask[rows] = False
        for n_ in self.skill_start:
            self.skill_start[n_][rows] = self.skill_end[n_][rows] = self.rec.T
        self.enter(rows, _LAYER, 0)

    def enter(self, rows: np.ndarray, phase: int, limit):
        r = self.t(rows)
        self.phase[r] = phase
        self.k[r] = 0
        self.limit[r] = torch.as_tensor(limit, dtype=torch.long, device=self.g.dev)

    def set_traj(self, rows: np.ndarray, traj, lengths):
        """Joint paths (n, L, 17) with their lengths (n,) for ``rows`` (the buffer grows, padded
        with each row's last point); numpy or torch."""
        traj = traj.to(self.g.dev, torch.float32) if torch.is_tensor(traj) else self.f32(traj)
        L = traj.shape[1]
        if L > self.traj.shape[1]:
            pad = self.traj[:, -1:].expand(-1, L - self.traj.shape[1], -1)
            self.traj = torch.cat([self.traj, pad], 1)
        elif L < self.traj.shape[1]:
            traj = torch.cat([traj, traj[:, -1:].expand(-1, self.traj.shape[1] - L, -1)], 1)
        r = self.t(rows)
        self.traj[r] = traj
        self.traj_len[r] = torch.as_tensor(lengths, dtype=torch.long, device=self.g.dev).clamp(min=1)
        return self.traj_len[r]

    def by_layer(self, rows: np.ndarray):
        lay = self.layer[self.t(rows)].cpu().numpy()
        for l in np.unique(lay):
            yield int(l), rows[lay == l]

    def q_now(self, rows=None) -> torch.Tensor:
        """The configuration each env commands now: measured base and legs, commanded upper body."""
        g = self.g
        q = g.env.qpos[:, : g.env.robot.nq].clone()
        q[:, g.upper_qadr_t] = self.upper
        return q if rows is None else q[self.t(rows)]

    # -- phase transitions (each over all envs that enter it this step) ---------------------
    def begin_layer(self, rows):
        g, S = self.g, self.g.sources
        g.env.sim.kinematics()
        for l, r in self.by_layer(rows):
            if l == len(self.layers):
                self.enter(r, _FINAL, self.settle_steps)
                continue
            rt, pick, start = self.t(r), self.pick[r], self.spans[l][0][r]
            for fr in set(self.frame_of[l].values()):
                self.now[fr][rt] = torch.cat([g.env.object_pos(fr)[rt], g.env.object_quat(fr)[rt]], 1)
            # The source's walking posture, taken in place: the operator may have set the arms
            # before walking (drill_lift raises the open hand above table height so the arm never
            # sweeps under the table edge); the generated robot does the same, then plans its
            # base path with that posture.
            q0, q1 = self.upper[rt].cpu().numpy(), S.upper_body[pick, start].astype(np.float64)
            sq = self._squeezed(l, rt) if g.act.legged else None
            if sq is not None:
                # Legged, a prop squeezed between the palms since the last layer keeps the posture
                # that holds it: the source's was a squeeze of its own box, at its own place
                # relative to the robot; taken here it opened the palms and dropped the box
                # (box_table_to_shelf, CPU, 4 envs x 2: 6 of 8 lifts ended 1.4-2.0 rad from it
                # and put the box back on the table; with their posture kept, 0 of 8).
                q1 = np.where(sq[:, None], q0, q1)
            path, n = _linear_joint_path(q0, q1)
            self.hands[rt] = self.f32(S.hands[pick, start])
            self.enter(r, _CARRY, self.set_traj(r, path, n))

    def _squeezed(self, l: int, rt: torch.Tensor) -> np.ndarray | None:
        """(len(rt),) bool: the envs ``rt`` whose palms squeeze a prop going into layer ``l``
        (:meth:`Generator._held_in_both`)."""
        return self.g._held_in_both(self.last_frame[l], self.hands[rt])

    def plan_base(self, rows):
        from hmg_warp.planning import BasePlanCfg, clear_base_goal, plan_base_path

        g, S, cfg = self.g, self.g.sources, self.g.cfg
        for l, r in self.by_layer(rows):
            rt, pick, start = self.t(r), self.pick[r], self.spans[l][0][r]
            n = len(r)
            g._hold(r, self.last_frame[l], self.hands[rt], self.carried)
            posture = np.tile(g.env.robot.stand_qpos(), (n, 1))
            posture[:, g.upper_qadr] = self.upper[rt].cpu().numpy()
            # The source's base pose at the layer's start, moved with the first skill's object.
            b0 = S.base_pose[pick, start].astype(np.float64)  # (n, 4) x, y, yaw, z
            zero = np.zeros(n)
            base0 = self.f32(np.stack([b0[:, 0], b0[:, 1], zero, np.cos(b0[:, 2] / 2), zero, zero,
                                       np.sin(b0[:, 2] / 2)], 1))
            fr = self.layers[l][0]["frame"]
            bg = transform_poses(self.now[fr][rt], self.f32(S.objects[fr][pick, start]), base0)
            goal = torch.stack([bg[:, 0], bg[:, 1], yaw_of(bg[:, 3:]), self.f32(b0[:, 3])], 1).cpu().numpy()
            # Standing still, the pelvis stays at the height the operator commanded when the
            # skill began (box_lift_floor crouches to 0.45 m before it grasps), not the standing one.
            self.hold[rt] = torch.cat([torch.zeros(n, 3, device=g.dev), self.f32(S.base_command[pick, start, 3:4])], 1)
            with g.clock("planning"):
                start_pose = g._base_pose()[rt].cpu().numpy()
                if self.hmg:
                    world = g._world(self.carried)
                    # A rotated object can carry the source's stand pose into the table's edge: step back.
                    goal, _, _ = clear_base_goal(goal, world, collision=g.col, posture=posture, env=r)
                    res = plan_base_path(start_pose, goal, world,
                                         BasePlanCfg(num_samples=cfg.base_samples,
                                                     seed=int(self.rng.integers(1 << 30)),
                                                     max_step_m=cfg.base_step_m,
                                                     retry_samples=cfg.base_retry_samples,
                                                     route=cfg.base_route),
                                         collision=g.col, posture=posture, env=r)
                    ok, path = res.success, res.waypoints
                else:
                    ok, path = np.ones(n, bool), _straight_base_path(start_pose, goal)
            # Legged, the skill's base tracks the source's motion from this goal (where the source
            # stood, moved with the object), not from where the robot stopped within the walk's
            # tolerances and swayed to while its arms moved: started from there, a pelvis that the
            # reach had pushed back 9 cm stayed back, its arms pushed the box away as they
            # squeezed, and the grip ended behind the box's centre, which pivoted out of the palms.
            self.track_origin[rt] = self.f32(goal[:, :3])
            self.follower.set_paths(r[ok], path[ok])
            self.enter(self.fail(r, ~ok, "base_plan_failed"), _WALK, self.walk_steps)

    def plan_arms(self, rows):
        g, S = self.g, self.g.sources
        for l, r in self.by_layer(rows):
            rt, pick = self.t(r), self.pick[r]
            start, end = self.spans[l][0][r], self.spans[l][1][r]
            eefs = [sk["eef"] for sk in self.layers[l]]
            fo = self.frame_of[l]
            # The source's commanded hand poses (what IK turns into joint targets), moved with the
            # skill's object.
            tgt = {e: transform_poses(self.now[fo[e]][rt], self.f32(S.objects[fo[e]][pick, start]),
                                      self.f32(S.segment(g.eef_cmd[e], pick, start, end, self.Lbuf))) for e in eefs}
            if self.hmg:
                for e in eefs:
                    prop = self.last_frame[l].get(e)
                    if prop in self.carried and prop != fo[e]:
                        tgt[e] = g._regrasp(tgt[e], r, e, prop, torch.as_tensor(self.carried[prop][r]), pick, start)
            q_np = self.q_now(r).cpu().numpy()
            with g.clock("planning"):
                world = g._world(self.carried) if self.hmg else None
            with g.clock("ik"):
                sol = g.ik.solve(q_np, {e: {"pose": tgt[e][:, 0].cpu().numpy().astype(np.float64), "rot_weight": 0.0}
                                        for e in eefs}, free=self.free, world=world, env=r)
            with g.clock("planning"):
                if self.hmg:
                    traj, lengths, ik_ok, plan_ok = g._plan_to_candidates(q_np, sol, tgt, eefs, world, r, self.rng,
                                                                          self.q_now().cpu().numpy())
                else:
                    ik_ok = plan_ok = sol.success
                    traj, lengths = _linear_joint_path(q_np[:, g.upper_qadr], sol.q[:, g.upper_qadr])
                    traj = self.f32(traj)
            for e in eefs:
                self.targets[e][rt] = tgt[e]
            L = end - start
            self.seg_hands[rt] = self.f32(S.segment(S.hands, pick, start, end, self.Lbuf))
            self.seg_cmd[rt] = cmd = self.f32(S.segment(S.base_command, pick, start, end, self.Lbuf))
            if g.act.legged:
                # The heading is held at the skill's start (relative yaw and yaw rate 0): a legged
                # source's yaw within a skill is its leg policy's sway, not the operator's intent
                # (pick_drill_from_holder -0.42..+0.26 rad, drill_lift +-0.2). CPU, 4 envs x 2,
                # rng [0, 0], five tasks: 26/40 vs 22/40 tracked (bench/results/
                # legged_yaw_hold_cpu.json); pick_drill stays 0/8: its pelvis still swings +-0.4 rad
                # with the yaw command at its 1 rad/s cap, the policy's own sway.
                bp = S.segment(S.base_pose, pick, start, end, self.Lbuf).astype(np.float64)
                d, y0 = bp[..., :2] - bp[:, :1, :2], bp[:, :1, 2]
                rel = np.concatenate([_in_heading(d[..., 0], d[..., 1], y0), np.zeros_like(d[..., :1])], -1)
                vel = S.segment(S.base_vel, pick, start, end, self.Lbuf)  # (a fresh array)
                vel[..., 2] = 0.0
                self.seg_rel[rt] = self.f32(rel)
                self.seg_vel[rt] = self.f32(vel)
            self.seg_hold[rt] = torch.cat([torch.zeros(len(r), 3, device=g.dev),
                                           cmd[torch.arange(len(r), device=g.dev), self.t(L - 1), 3:4]], 1)
            ik_ok, plan_ok = np.asarray(ik_ok, bool), np.asarray(plan_ok, bool)
            ok = ik_ok & plan_ok
            self.fail(r, ~ik_ok, "ik_exhausted")
            self.fail(r, ik_ok & ~plan_ok, "arm_plan_failed")
            if ok.any():
                keep = torch.as_tensor(np.flatnonzero(ok), device=traj.device)
                self.enter(r[ok], _ARM, self.set_traj(r[ok], traj[keep], np.asarray(lengths)[ok]))

    def begin_skill(self, rows):
        g = self.g
        rt = self.t(rows)
        self.q_track[rt] = self.q_now(rows)
        g.ik.reset_tracking(rt)
        self.skill_i[rt] = 0.0
        for l, r in self.by_layer(rows):
            L = self.spans[l][1][r] - self.spans[l][0][r]
            for sk in self.layers[l]:
                self.skill_start[sk["name"]][r] = self.rec.T
                self.skill_end[sk["name"]][r] = self.rec.T + L
            self.enter(r, _TRACK, L)

    def end_skill(self, rows):
        rows = self.fail(rows, self.g._unstable()[self.t(rows)].cpu().numpy(), "physics_unstable")
        rt = self.t(rows)
        self.hold[rt] = self.seg_hold[rt]
        self.layer[rt] += 1
        self.enter(rows, _LAYER, 0)

    def finish(self, rows):
        g = self.g
        g.env.sim.kinematics()
        rt = self.t(rows)
        rows = self.fail(rows, g._unstable()[rt].cpu().numpy(), "physics_unstable")
        rt = self.t(rows)
        rows = self.fail(rows, g.fallen[rt].cpu().numpy(), "fell")
        rt = self.t(rows)
        rows = self.fail(rows, ~g.env.success()[rt].cpu().numpy(), "task_failed")
        self.end(rows)

    def advance(self):
        """Move every env whose phase ended on (repeatedly: a phase may end as it begins).
        Returns the walking envs' base commands."""
        g = self.g
        walk_cmd = None
        for _ in range(32):
            if self.waiting:
                self.refill()
            walking = self.phase == _WALK
            due = (self.phase == _LAYER) | ((self.k >= self.limit) & (self.phase != _DONE) & ~walking)
            arrived = torch.zeros_like(walking)
            # Legged, standing at a walk's goal (settling, the arm moving to the skill's start):
            # the follower keeps stepping the robot back onto the goal when it drifts out of the
            # tolerances, as the teleoperator's hold does (the leg policy sways and turns there).
            standing = ((self.phase == _SETTLE) | (self.phase == _ARM)) & g.act.legged
            if bool((walking | standing).any()):
                with g.clock("planning"):
                    cmd, done = self.follower.command(g._base_pose().contiguous())
                    walk_cmd, arrived = cmd.clone(), walking & done.bool()
                due |= arrived | (walking & (self.k >= self.limit))
            due &= ~self.held_for_company(due)
            rows = torch.nonzero(due).flatten()
            if rows.numel() == 0 and not self.waiting:
                return walk_cmd
            rows_np, ph = rows.cpu().numpy(), self.phase[rows].cpu().numpy()
            ok = arrived[rows].cpu().numpy()
            for phase, step in ((_LAYER, self.begin_layer), (_CARRY, self.plan_base), (_SETTLE, self.plan_arms),
                                (_ARM, self.begin_skill), (_TRACK, self.end_skill), (_FINAL, self.finish)):
                sel = rows_np[ph == phase]
                if sel.size:
                    step(sel)
            walked = ph == _WALK
            if walked.any():
                self.enter(rows_np[walked & ok], _SETTLE, self.settle_steps)
                self.fail(rows_np[walked & ~ok], np.ones(int((walked & ~ok).sum()), bool), "base_not_reached")
        raise RuntimeError("generate: an episode's phases did not settle within one step (a zero-length loop)")

    def held_for_company(self, due: torch.Tensor) -> torch.Tensor:
        """The envs due for a base or arm plan that wait (standing, up to ``plan_wait_s``) for
        others to share the call: one planner call per env that arrives alone would be paid
        once per control step."""
        waited = self.k - self.limit
        live = self.phase != _DONE
        held = torch.zeros_like(due)
        phases = (_CARRY, _SETTLE)
        m = [due & (self.phase == p) for p in phases]
        stats = torch.stack([torch.stack([x.sum(), torch.where(x, waited, -1).max()]) for x in m]).cpu().numpy()
        n_live = None
        for x, (n, w) in zip(m, stats):
            if n == 0 or w >= self.plan_wait:
                continue
            n_live = int(live.sum()) if n_live is None else n_live
            if n < n_live:  # others may still join
                held |= x
        return held

    def control(self, walk_cmd):
        """This step's commands: (recorded upper, executed upper, hands, base command)."""
        g, dev, N = self.g, self.g.dev, self.N
        ph, k = self.phase, self.k
        rows = torch.arange(N, device=dev)
        on_path = ((ph == _CARRY) | (ph == _ARM))[:, None]
        idx = torch.minimum(k, self.traj_len - 1).clamp(max=self.traj.shape[1] - 1)
        upper = torch.where(on_path, self.traj[rows, idx], self.upper)
        hands, cmd = self.hands, self.hold
        if walk_cmd is not None:
            cmd = torch.where((ph == _WALK)[:, None], walk_cmd, cmd)
            if g.act.legged:  # the hold (see advance): the follower's velocities, the hold's height
                standing = ((ph == _SETTLE) | (ph == _ARM))[:, None]
                cmd = torch.where(standing, torch.cat([walk_cmd[:, :3], cmd[:, 3:]], 1), cmd)
        executed = upper
        skill = ph == _TRACK
        # Legged, after the last skill until the check: the hands keep tracking the skill's last
        # targets from the measured base and the base holds its last pose (a press pushes the
        # robot back; with the joints frozen, the hand slid off the button as the base gave).
        final = (ph == _FINAL) & g.act.legged
        tracking = skill | final
        t = torch.where(final, self.Lbuf - 1, k.clamp(max=self.Lbuf - 1))
        if bool(tracking.any()):
            # Track the source's commanded hand path, open loop as MimicGen replays its actions.
            # (An integral correction towards its achieved path, tried until 6abce7b, only hurt
            # once the IK tracked from the measured base: CPU, 2 envs, batches rng 0 and 1, gain 0
            # vs 0.05: drill_lift 4/4 vs 2/4, box_lift 3/4 vs 2/4, box_lift_floor 3/4 vs 0/4.)
            lay = self.layer.clamp(max=len(self.layers) - 1)
            tg = {e: {"pose": self.targets[e][rows, t], "rot_weight": g.track_rot_weight,
                      "mask": tracking & self.in_layer[lay, j]} for j, e in enumerate(self.eefs)}
            # The IK's base (and legs) are where they are now: the pelvis may rise or walk inside
            # a skill (box_lift_floor stands up with the box); its own joints warm-start.
            q_in = g.env.qpos[:, : g.env.robot.nq].clone()
            q_in[:, g.upper_qadr_t] = self.q_track[:, g.upper_qadr_t]
            with g.clock("ik"):
                q, _, _ = g.ik.track(q_in, tg, free=self.free)
            self.q_track = torch.where(tracking[:, None], q, self.q_track)
            tr = tracking[:, None]
            upper = torch.where(tr, self.q_track[:, g.upper_qadr_t], upper)
            hands = torch.where(tr, self.seg_hands[rows, t], hands)
            if not g.act.legged:
                cmd = torch.where(tr, self.seg_cmd[rows, t], cmd)
            executed = upper
            if g.motion_noise:
                noise = torch.randn(upper.shape, generator=self.noise_gen, device=dev)
                executed = torch.where(skill[:, None], upper + g.motion_noise * noise, upper)
            if g.act.legged:
                cmd = torch.where(tr, self._skill_command(rows, t, still=final), cmd)
        return upper, executed, hands, cmd

    def _skill_command(self, rows, t, still=None):
        """Legged, inside a skill: a legged source's base commands are its operator's corrections
        of that robot's own sway, so they are not replayed; the base tracks the source's motion
        within the skill instead (:func:`track_base`; its heading held, see the segments), the
        height is the source's command."""
        vel = self.seg_vel[rows, t]
        if still is not None:  # (rows standing at the skill's last pose: no feed-forward)
            vel = vel * ~still[:, None]
        v = track_base(self.seg_rel[rows, t], vel, self.track_origin, self.g._base_pose(),
                       self.skill_cfg, integral=self.skill_i, ki=self.skill_ki)
        return torch.cat([v, self.seg_cmd[rows, t, 3:]], 1)

    def run(self) -> Batch:
        for eps in self.finished():
            if self.on_episodes is not None and self.on_episodes(self.batch(), eps):
                break
        return self.batch()

    def finished(self) -> Iterator[np.ndarray]:
        """Run the batch step by step, yielding the successful episodes that ended in a step
        (stop early by leaving the loop)."""
        g = self.g
        while True:
            walk_cmd = self.advance()
            if self.succeeded:
                eps = np.concatenate(self.succeeded)
                self.succeeded = []
                if eps.size:
                    yield eps
            if bool((self.phase == _DONE).all()):
                return
            upper, executed, hands, cmd = self.control(walk_cmd)
            self.upper, self.hands = upper, hands
            self.rec.step(upper, hands, cmd)
            g._apply(executed, hands, cmd)
            self.k += 1
            if g.act.legged:  # a fallen robot stops where it lies
                down = torch.nonzero(g.fallen & (self.phase != _DONE)).flatten().cpu().numpy()
                if down.size:
                    self.fail(down, np.ones(down.size, bool), "fell")

    def batch(self) -> Batch:
        """The batch so far (its streams are views of the recorder's buffers)."""
        g = self.g
        with g.clock("bookkeeping"):
            data = self.rec.tensors()
        skills = [dict(sk) for layer in self.layers for sk in layer]
        reason = torch.as_tensor(self.ep_reason, device=g.dev)
        return Batch(success=reason == 0, reason=reason, data=data, skills=skills, env=self.ep_env,
                     start=self.ep_start, length=self.ep_len, init=self.ep_init, skill_start=self.ep_skill_start,
                     skill_end=self.ep_skill_end, source=self.ep_source, timing=dict(g.clock.t))


def _straight_base_path(start: np.ndarray, goal: np.ndarray, n: int = 16) -> np.ndarray:
    """(B, n, 4) straight lines [x, y, yaw, z] from start to goal (yaw the short way round)."""
    s = np.linspace(0.0, 1.0, n)[None, :, None]
    d = goal - start
    d[:, 2] = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))
    return (start[:, None] + s * d[:, None]).astype(np.float32)


def _linear_joint_path(q0: np.ndarray, q1: np.ndarray, vel_rad_s: float = 1.0):
    """Linear joint interpolation at ``vel_rad_s`` on the joint that moves most: (B, L, J), (B,)."""
    dur = np.abs(q1 - q0).max(1) / vel_rad_s
    lengths = np.maximum(np.ceil(dur * CONTROL_HZ).astype(np.int64), 1) + 1
    L = int(lengths.max())
    s = np.clip(np.arange(L)[None, :] / np.maximum(lengths[:, None] - 1, 1), 0.0, 1.0)[..., None]
    return q0[:, None] + s * (q1 - q0)[:, None], lengths


class _Recorder:
    """Per-step observations and (noise-free) actions of every env, kept on the device in
    time-major buffers (T, N, ...) that double when full, so an episode is a slice."""

    def __init__(self, gen: Generator, N: int):
        self.g = gen
        f = dict(dtype=torch.float32, device=gen.dev)
        now = {**self._observed(), "upper_body": torch.zeros(N, len(gen.upper_qadr), **f),
               "base_command": torch.zeros(N, 4, **f), "hands": torch.zeros(N, 2, **f)}
        self.buf = {k: torch.empty((256, *v.shape), dtype=v.dtype, device=v.device) for k, v in now.items()}
        self.T = 0

    def initial(self) -> dict[str, torch.Tensor]:
        """Every env's state now (an episode's start): qpos and mocap poses."""
        d = self.g.env.sim.d
        out = {"init_qpos": wp.to_torch(d.qpos).clone()}
        if self.g.env.mjm.nmocap:
            out.update(init_mocap_pos=wp.to_torch(d.mocap_pos).clone(), init_mocap_quat=wp.to_torch(d.mocap_quat).clone())
        return out

    def _observed(self) -> dict[str, torch.Tensor]:
        o = self.g.obs
        return {"joint_pos": o.joint_pos(), "joint_vel": o.joint_vel(), "base_pose": o.base_pose(), "eef": o.eef(),
                "objects": o.objects()}

    def step(self, upper, hands, cmd):
        with self.g.clock("bookkeeping"):
            now = {**self._observed(), "upper_body": upper, "base_command": cmd, "hands": hands}
            if self.T == len(self.buf["hands"]):
                self.buf = {k: torch.cat([v, torch.empty_like(v)]) for k, v in self.buf.items()}
            for k, v in now.items():
                self.buf[k][self.T] = v
            self.T += 1

    def tensors(self) -> dict[str, torch.Tensor]:
        """Every stream as an (N, T, ...) view."""
        return {k: v[: self.T].transpose(0, 1) for k, v in self.buf.items()}


# -- runs ---------------------------------------------------------------------------------------
def _write_json(path: pathlib.Path, obj):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


def _device_name(gen: Generator) -> str:
    d = gen.wdev
    return torch.cuda.get_device_name(d.ordinal) if d.is_cuda else f"cpu ({os.cpu_count()} cores)"


def _build_key(cfg: GenerateCfg) -> dict:
    """What a Generator is built from: the config less the fields that may differ between the
    shards (and resumes) of one run, but the device (a Generator lives on one)."""
    from hmg_warp.datasets import MERGE_IGNORED

    return {k: v for k, v in asdict(cfg).items() if k not in MERGE_IGNORED or k == "device"}


def _run_task(cfg: GenerateCfg, task: str, out: pathlib.Path, on_batch=None, keep: dict | None = None,
              budget=None, place=None) -> dict:
    from hmg_warp.datasets import make_writer

    started = time.time()
    task_cfg = GenerateCfg(**{**asdict(cfg), "task": task})
    demo_path = source_demos(task, cfg.embodiment, cfg.demo)
    for f in demo_path:
        load(f)  # a bad source demo fails before anything is built
    from hmg_warp.tasks.benchmark import TASKS

    writer = make_writer(cfg.format, out, task, cfg.embodiment, [p.name for p in TASKS[task].placements],
                         CONTROL_HZ, cfg.resume, config=asdict(task_cfg))
    key = _build_key(task_cfg)
    if keep is not None and keep.get("key") == key:
        gen = keep["gen"]
    else:
        if keep is not None:
            keep.clear()  # the old one's GPU memory goes before the new one takes its own
        gen = Generator(task_cfg, demo_path)
        if keep is not None:
            keep.update(key=key, gen=gen)
    build_s = time.time() - started  # the source demos, the writer, the Generator (if not kept)
    stats_path = out / "stats.json"
    prev = json.loads(stats_path.read_text()) if cfg.resume and stats_path.exists() else {}
    attempts, successes = int(prev.get("attempts", 0)), int(prev.get("successes", 0))
    failures = {n: int(prev.get("failures", {}).get(n, 0)) for n in FAILURES}
    split = {k: float(v) for k, v in prev.get("time_split_s", {}).items()}
    batch_written = {str(k): int(v) for k, v in prev.get("batch_written", {}).items()}  # ended batches
    batch_frames = {str(k): int(v) for k, v in prev.get("batch_frames", {}).items()}  # and their frames
    wall0 = float(prev.get("wall_s", 0.0))
    max_attempts = cfg.max_attempts or max(20 * cfg.num_demos, cfg.num_envs * cfg.episodes_per_env)
    # Batch g draws everything from default_rng([seed, g]): a resumed run continues with the
    # next batch (the dataset an uninterrupted run writes), and shard I/N runs g = I, I+N, ...
    shard_i, shard_n = _parse_shard(cfg.shard)
    next_k = int(prev.get("next_batch_k", 0))
    # A batch stopped at --num-demos (``open_batch``) is run again if the dataset now takes more
    # of it (a larger --num-demos): its figures come off the totals, and it skips the episodes it
    # wrote, as an uninterrupted run goes on. Else it stays as it ended.
    def tally(c: dict, sign: int = 1):
        nonlocal attempts, successes
        attempts += sign * int(c["attempts"])
        successes += sign * int(c["successes"])
        for n in FAILURES:
            failures[n] += sign * int(c["failures"].get(n, 0))

    open_batch = prev.get("open_batch")
    if open_batch:
        next_k = int(open_batch["k"])
    # A run killed inside a batch (or before its stats.json) wrote some of its episodes: that
    # batch runs again and skips them, so none is written twice and none goes missing.
    last = writer.last_batch()
    if last is not None:
        next_k = max(next_k, (last - shard_i) // shard_n)
    # budget(g): how many episodes of batch g the dataset takes (None: all it yields; 0: none,
    # and none of a later batch's: the run stops). A run alone knows: num_demos less what its
    # earlier batches wrote. A shard on its own writes whole batches, its share of num_demos
    # (the merge takes the first num_demos in batch order); the Ray launcher passes a budget
    # from every shard's ended batches (hmg_warp.distributed), so the shards run no more than
    # one process would.
    quota = -(-cfg.num_demos // shard_n)

    def own_budget(g: int) -> int | None:
        if shard_n == 1:
            return max(0, cfg.num_demos - writer.num_episodes + len(writer.episodes_of(g)))
        return None if writer.num_episodes < quota else 0

    budget = budget or own_budget
    t0 = time.time()
    bar = _progress(cfg, task, writer.num_episodes)
    util = _GpuUtil(gen.wdev)

    def report(live: Batch | None = None):
        """The run's figures; with ``live``, the batch so far: its finished episodes counted."""
        a, s = attempts, successes
        if live is not None:
            done = live.reason[live.reason >= 0]
            a, s = a + len(done), s + int((done == 0).sum())
        wall = wall0 + time.time() - t0
        return {"task": task, "embodiment": cfg.embodiment, "method": cfg.method, "format": cfg.format,
                "source_demo": ",".join(map(str, demo_path)), "num_envs": cfg.num_envs, "attempts": a,
                "successes": s, "written": writer.num_episodes,
                "dgsr": s / a if a else 0.0, "failures": failures, "wall_s": wall,
                "demos_per_hour": writer.num_episodes / wall * 3600 if wall > 0 else 0.0,
                "time_split_s": split, "device": _device_name(gen), "gpu_util_mean": util.mean(),
                "next_batch_k": next_k, "open_batch": open_batch, "batch_written": batch_written,
                "batch_frames": batch_frames,
                "started_at": started, "build_s": build_s, "at": time.time(), "cfg": asdict(cfg)}

    while attempts < max_attempts:
        g = shard_i + shard_n * next_k
        need = budget(g)
        reopen = open_batch is not None and int(open_batch["k"]) == next_k
        if reopen and need is not None and need <= len(writer.episodes_of(g)):
            need = 0  # it holds what the dataset takes of it
        if need == 0:
            next_k += int(reopen)
            break
        if reopen:
            tally(open_batch, -1)
            open_batch = None
        at = place(g) if place is not None else None
        if at is not None:
            writer.place(g, *at)
        sink = _Sink(gen, writer, g, cfg.flush_s, need, on_flush=lambda n, live: bar.update(n, report(live), live=True))
        try:
            batch = gen.run_batch(np.random.default_rng([cfg.seed, g]), on_episodes=sink)
        finally:
            sink.close()  # what was handed off lands even when the batch fails
        reason = batch.reason[batch.reason >= 0]  # a batch stopped at --num-demos left some unfinished
        counts = torch.bincount(reason, minlength=len(FAILURES) + 1).cpu().numpy()
        c = {"attempts": len(reason), "successes": int(counts[0]),
             "failures": {n: int(counts[i + 1]) for i, n in enumerate(FAILURES)}}
        tally(c)
        open_batch = None if len(reason) == len(batch.reason) else {"k": next_k, **c}
        batch_written[str(g)] = sink.in_batch
        batch_frames[str(g)] = writer.frames_of(g)
        next_k += 1
        batch.timing["writing"] = sink.seconds
        for k, v in batch.timing.items():
            split[k] = split.get(k, 0.0) + v
        rep = report()
        _write_json(stats_path, rep)
        bar.update(0, rep)
        if on_batch is not None:
            on_batch(task, rep)
    writer.close()
    bar.close()
    util.stop()
    rep = report()
    _write_json(stats_path, rep)
    return rep


class _Sink:
    """Writes batch ``g``'s successful episodes as their envs finish (``on_episodes`` of
    :meth:`Generator.run_batch`), in finish order (``hmg/end_step``, the batch's control step
    they ended in, then episode), gathered into one write per ``flush_s``; skips those a killed
    run already wrote; with ``need`` stops the batch once the dataset has that many of its
    episodes (those a killed run wrote included).

    The episodes are copied off the device here, and written by one writer thread, in order,
    while the batch goes on (parquet and HDF5 writing release the GIL). A write's error is
    raised here at the next call. :meth:`close` waits for every write."""

    def __init__(self, gen: Generator, writer, g: int, flush_s: float, need: int | None, on_flush=None):
        from concurrent.futures import ThreadPoolExecutor

        self.gen, self.writer, self.g, self.flush_s, self.need = gen, writer, g, flush_s, need
        self.on_flush, self.batch = on_flush, None  # on_flush(n written, the batch so far)
        self.skip = writer.episodes_of(g)
        self.pending: list = []
        self.meta: dict[str, list] = {k: [] for k in ("hmg/batch", "hmg/episode", "hmg/env", "hmg/source",
                                                      "hmg/end_step")}
        self.since = time.perf_counter()
        self.seconds, self.written = 0.0, 0
        # The batch's episodes in the dataset once every handed-off write lands (the writer's
        # own count moves inside its thread).
        self.in_batch = len(self.skip)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="hmg-writer")
        self._inflight: list = []

    def __call__(self, batch: Batch, eps: np.ndarray) -> bool:
        t0 = time.perf_counter()
        self.batch = batch
        self._collect(wait=False)
        eps = np.asarray(sorted(e for e in eps.tolist() if e not in self.skip), np.int64)
        if self.need is not None:
            eps = eps[: max(0, self.need - self.in_batch - len(self.pending))]
        if eps.size:
            self.pending += self.gen.demos(batch, torch.as_tensor(eps))
            for k, v in (("hmg/batch", [self.g] * eps.size), ("hmg/episode", eps.tolist()),
                         ("hmg/env", batch.env[eps].tolist()), ("hmg/source", batch.source[eps].tolist()),
                         ("hmg/end_step", (batch.start[eps] + batch.length[eps]).tolist())):
                self.meta[k] += v
        full = self.need is not None and self.in_batch + len(self.pending) >= self.need
        self.seconds += time.perf_counter() - t0
        if full or time.perf_counter() - self.since >= self.flush_s:
            self.flush()
        return full

    def flush(self):
        """Hand the pending episodes to the writer thread."""
        t0 = time.perf_counter()
        if self.pending:
            self._inflight.append(self._pool.submit(self.writer.write, self.pending, extra=self.meta))
            self.in_batch += len(self.pending)
        self.pending, self.meta = [], {k: [] for k in self.meta}
        self.since = time.perf_counter()
        self.seconds += time.perf_counter() - t0

    def drain(self):
        """Wait for every handed-off write."""
        t0 = time.perf_counter()
        self._collect(wait=True)
        self.seconds += time.perf_counter() - t0

    def close(self):
        self.flush()
        try:
            self.drain()
        finally:
            self._pool.shutdown(wait=True)

    def _collect(self, wait: bool):
        """Account for the writes that landed (all of them with ``wait``), in order."""
        while self._inflight and (wait or self._inflight[0].done()):
            n = self._inflight.pop(0).result()  # a write's error surfaces here
            self.written += n
            if n and self.on_flush is not None and self.batch is not None:
                self.on_flush(n, self.batch)


class _GpuUtil:
    """Mean GPU utilisation (NVML, sampled every 0.5 s in a thread) over a run; None on the
    CPU or without nvidia-ml-py."""

    def __init__(self, device):
        self.samples, self._stop = [], None
        if not device.is_cuda:
            return
        try:
            import threading

            import pynvml

            pynvml.nvmlInit()
            h = pynvml.nvmlDeviceGetHandleByIndex(device.ordinal)
        except Exception:  # no NVML here: report None
            return
        self._stop = threading.Event()

        def run():
            while not self._stop.wait(0.5):
                self.samples.append(pynvml.nvmlDeviceGetUtilizationRates(h).gpu)

        threading.Thread(target=run, daemon=True).start()

    def mean(self):
        return float(np.mean(self.samples)) if self.samples else None

    def stop(self):
        if self._stop is not None:
            self._stop.set()


class _progress:
    """A tqdm bar of written demos with attempts, DGSR and demos/hour, moving at every write
    (a plain line per batch when tqdm is missing or the bar is off)."""

    def __init__(self, cfg: GenerateCfg, task: str, done: int, total: int | None = None):
        self.bar = None
        self.total = total = total or cfg.num_demos
        if cfg.progress:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, initial=min(done, total), desc=task, unit="demo",
                                dynamic_ncols=True)
            except ImportError:
                pass

    def update(self, n: int, rep: dict, live: bool = False):
        """``n`` more demos written; ``live``: inside a batch (the plain line waits for its end)."""
        post = {"tried": rep["attempts"], "dgsr": f"{100 * rep['dgsr']:.0f}%", "demos/h": f"{rep['demos_per_hour']:.0f}"}
        if self.bar is not None:
            self.bar.update(n)
            self.bar.set_postfix(post)
        elif not live:
            print(f"{rep['task']}: {rep['written']} written, " + ", ".join(f"{k} {v}" for k, v in post.items()),
                  flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def generate(cfg: GenerateCfg, on_batch=None, keep: dict | None = None, budget=None, place=None) -> dict:
    """Run the generator; returns {task: stats} (the same figures as each task's stats.json).
    ``on_batch(task, stats)`` is called after every batch; ``cfg.ray`` runs it on Ray
    (:func:`hmg_warp.distributed.run_ray`). ``keep``: a dict passed to several calls; it holds
    the last task's Generator, which a later call whose config differs only in the fields a
    shard or a resume may change (``--shard``, ``--out``, ``--num-demos``, ...) uses instead of
    building its own (a Ray worker runs its GPU's shards in turn this way). ``budget(g)``: how
    many episodes of batch g the dataset takes (None: every one; 0: none, and the run stops);
    default: up to ``num_demos`` (a shard: whole batches up to its share). ``place(g)``: where
    batch g starts in the dataset the shards merge into, (episodes, frames) before it, or None
    where not known yet; a placed batch's rows carry those indices, so the merge links its
    files instead of rewriting them (:meth:`hmg_warp.datasets.LeRobotWriter.place`)."""
    cfg.validate()
    if cfg.ray:
        from hmg_warp.distributed import run_ray

        return run_ray(cfg)
    wp.config.log_level = wp.LOG_WARNING
    out = pathlib.Path(cfg.out)
    if cfg.task != "all":
        return {cfg.task: _run_task(cfg, cfg.task, out, on_batch, keep, budget, place)}
    reports = {}
    for task, skipped in task_list(cfg):
        if skipped:
            reports[task] = {"task": task, "skipped": skipped}
            print(f"{task}: skipped ({skipped})", file=sys.stderr)
            continue
        reports[task] = _run_task(replace(cfg, demo=None), task, out / task, on_batch, keep)
    _write_json(out / "stats_all.json", reports)
    return reports


def task_list(cfg: GenerateCfg) -> list[tuple[str, str | None]]:
    """The tasks ``cfg`` runs, each with why it is skipped (None: it runs): ``--task all`` runs
    every task that has a source demo for the embodiment (each from its own)."""
    if cfg.task != "all":
        return [(cfg.task, None)]
    out = []
    for task in tasks.names():
        try:
            source_demo(task, cfg.embodiment, None)
            out.append((task, None))
        except FileNotFoundError as e:
            out.append((task, str(e)))
    return out


def stream(cfg: GenerateCfg, num_batches: int | None = None,
           min_episodes: int | None = None) -> Iterator[dict[str, torch.Tensor]]:
    """Yield successful episodes as their envs finish, as torch tensors on the generator's
    device (no host copy: ``wp.from_torch`` views them from Warp), for a trainer in the same
    process::

        for ep in stream(GenerateCfg(task="push_button", num_envs=4096)):
            loss = bc_loss(ep["observation.state"], ep["action"])   # (n, T, D) each

    Each yield holds at least ``min_episodes`` (default ``num_envs``) episodes, except a batch's
    last (the rest; empty when a batch had none). Keys: observation.state,
    observation.environment_state, action (the dataset's features), every raw stream
    (joint_pos, eef, objects, upper_body, base_command, hands, ...) and episode_length (n,): the
    episodes end at their own step; past it, to the longest of the yield, the robot stands
    still."""
    cfg.validate()
    if cfg.task == "all":
        raise ValueError("--task all: stream one task at a time")
    want = cfg.num_envs if min_episodes is None else min_episodes
    if want < 1:
        raise ValueError(f"min_episodes {min_episodes}: must be >= 1")
    gen = Generator(cfg)
    rng = np.random.default_rng(cfg.seed)
    b = 0
    while num_batches is None or b < num_batches:
        run, pending, sent = _Episodes(gen, rng), [], False
        for eps in run.finished():
            pending.append(eps)
            if sum(map(len, pending)) >= want:
                yield _features(run.batch().episodes(np.concatenate(pending)))
                pending, sent = [], True
        if pending or not sent:
            yield _features(run.batch().episodes(np.concatenate(pending) if pending else np.zeros(0, np.int64)))
        b += 1


def _features(d: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The dataset's features of episodes cut by :meth:`Batch.episodes`, on their device."""
    n, T = d["joint_pos"].shape[:2]
    d["observation.state"] = torch.cat([d["joint_pos"], d["joint_vel"], d["base_pose"],
                                        d["eef"].reshape(n, T, -1)], -1)
    d["observation.environment_state"] = d["objects"].reshape(n, T, -1)
    d["action"] = torch.cat([d["upper_body"], d["base_command"], d["hands"]], -1)
    return d


def main(argv=None):
    import tyro

    from hmg_warp.datasets import OutputError

    cfg = tyro.cli(GenerateCfg, args=argv)
    try:
        reports = generate(cfg)
    except (ValueError, FileNotFoundError, NotImplementedError, OutputError, DemoFormatError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    for task, rep in reports.items():
        if "skipped" in rep:
            continue
        split = ", ".join(f"{k} {v:.1f}s" for k, v in sorted(rep["time_split_s"].items(), key=lambda kv: -kv[1]))
        fails = ", ".join(f"{k} {v}" for k, v in rep["failures"].items() if v)
        util = f", GPU utilisation {rep['gpu_util_mean']:.0f}%" if rep.get("gpu_util_mean") is not None else ""
        print(f"{task}: {rep['written']} written, {rep['successes']}/{rep['attempts']} successful "
              f"(DGSR {100 * rep['dgsr']:.1f}%), {rep['demos_per_hour']:.0f} demos/h on {rep['device']}{util}; "
              f"failures: {fails or 'none'}; time: {split}")


if __name__ == "__main__":
    main()
