"""Source demonstrations: the HDF5 format, a validating loader, a writer and a robomimic importer.

A demo file is laid out as robomimic's datasets are, so robomimic's ``SequenceDataset`` and
``train.py`` read it as it is (obs keys below, ``actions``, ``rewards``, ``dones``, ``next_obs``)::

    /data                          attrs: format="hmg_warp.demo", version=2, task, embodiment,
                                          control_hz (50), total (frames), env_args (JSON)
    /data/demo_0                   attrs: num_samples=T, objects (JSON prop names), skills (JSON),
                                          precedence (JSON), concurrency (JSON)
        time                       (T,)        seconds
        init/qpos                  (nq,)       full scene qpos at t = 0 (robot + props)
        init/mocap_pos, mocap_quat (nmocap, 3), (nmocap, 4)   static prop poses (optional)
        obs/joint_pos, joint_vel   (T, 29|17)  legs (legged only), waist, left arm, right arm
        obs/base_pose              (T, 4)      x, y, yaw, z of the pelvis
        obs/left_hand_pose, right_hand_pose   (T, 7)   pos + quat wxyz (world)
        obs/<prop>_pose            (T, 7)      every prop of the task (world)
        next_obs/<key>             the obs one step later (the last step repeated)
        actions                    (T, 23)     upper-body joint targets [rad] (17: waist, left arm,
                                               right arm), base command vx, vy, yaw_rate, z (4),
                                               left and right finger opening [m] (2); attrs names
        rewards, dones             (T,)        1 at the last step (a demo ends in success), else 0

``skills`` is a list of {"name", "eef", "frame", "start", "end"} (steps, end exclusive), the
segmentation of the demo into the task's skills; precedence/concurrency are lists of name pairs.
``env_args`` has no robomimic environment type: train robomimic with rollouts off and evaluate
with ``train/policy.py eval``. Version 1 files (actions and the hand and prop poses as groups of
named datasets) still load.
"""

from __future__ import annotations

import json
import pathlib
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Demo", "DemoFormatError", "load", "save", "import_robomimic", "shipped", "resolve", "action_names",
           "joint_names", "FORMAT", "VERSION", "ACTION_DIM"]

FORMAT = "hmg_warp.demo"
VERSION = 2
READS = (1, 2)  # versions load() reads
EEFS = ("left_hand", "right_hand")
EMBODIMENTS = ("legged", "floating")
UPPER, LEGS = 17, 12
ACTION_PARTS = (("upper_body", UPPER), ("base_command", 4), ("hands", 2))  # the columns of actions
_cuts = np.cumsum([0] + [n for _, n in ACTION_PARTS]).tolist()
ACTION_SLICES = {name: slice(a, b) for (name, _), a, b in zip(ACTION_PARTS, _cuts[:-1], _cuts[1:])}
ACTION_DIM = _cuts[-1]
_OBS_FIXED = ("joint_pos", "joint_vel", "base_pose", "left_hand_pose", "right_hand_pose")


def joint_names(embodiment: str) -> list[str]:
    """The joints of obs/joint_pos and joint_vel, in order: legs (legged only), waist, arms."""
    from hmg_warp.robot import ARM_JOINTS, LEG_JOINTS, WAIST_JOINTS

    upper = [*WAIST_JOINTS, *ARM_JOINTS["left"], *ARM_JOINTS["right"]]
    return ([*LEG_JOINTS] if embodiment == "legged" else []) + upper


def action_names() -> list[str]:
    """The names of the columns of ``actions`` (and of the LeRobot ``action`` feature)."""
    return ([f"upper_body.{j.removesuffix('_joint')}" for j in joint_names("floating")]
            + [f"base_command.{c}" for c in ("vx", "vy", "yaw_rate", "z")] + ["hands.left", "hands.right"])


class DemoFormatError(ValueError):
    """A demo file that does not follow the format; the message names the field and the fix."""


@dataclass
class Demo:
    task: str
    embodiment: str
    time: np.ndarray
    init_qpos: np.ndarray
    joint_pos: np.ndarray
    joint_vel: np.ndarray
    base_pose: np.ndarray
    eef: dict[str, np.ndarray]
    objects: dict[str, np.ndarray]
    upper_body: np.ndarray
    base_command: np.ndarray
    hands: np.ndarray
    skills: list[dict] = field(default_factory=list)
    precedence: list[tuple[str, str]] = field(default_factory=list)
    concurrency: list[tuple[str, str]] = field(default_factory=list)
    init_mocap_pos: np.ndarray | None = None
    init_mocap_quat: np.ndarray | None = None
    control_hz: float = 50.0

    @property
    def num_samples(self) -> int:
        return int(self.time.shape[0])

    def validate(self, where: str = "demo"):
        """Raise DemoFormatError naming the first bad field."""
        from hmg_warp.tasks.benchmark import TASKS

        def bad(field_, msg):
            raise DemoFormatError(f"{where}: {field_}: {msg}")

        if self.task not in TASKS:
            bad("task", f"unknown task {self.task!r}; tasks are {list(TASKS)}")
        if self.embodiment not in EMBODIMENTS:
            bad("embodiment", f"{self.embodiment!r}; expected one of {EMBODIMENTS}")
        T = self.num_samples
        if T < 2:
            bad("time", f"{T} samples; a demo needs at least 2")
        if not np.all(np.diff(self.time) > 0):
            bad("time", "must increase strictly")
        nj = UPPER + (LEGS if self.embodiment == "legged" else 0)
        # the fields named where the file keeps them (the action parts as their columns of actions)
        shapes = {"obs/joint_pos": (self.joint_pos, (T, nj)), "obs/joint_vel": (self.joint_vel, (T, nj)),
                  "obs/base_pose": (self.base_pose, (T, 4))}
        for name, sl in ACTION_SLICES.items():
            shapes[f"{name} (actions[:, {sl.start}:{sl.stop}])"] = (getattr(self, name), (T, sl.stop - sl.start))
        for e in EEFS:
            if e not in self.eef:
                bad(f"obs/{e}_pose", "missing")
            shapes[f"obs/{e}_pose"] = (self.eef[e], (T, 7))
        task = TASKS[self.task]
        for n in self.objects:
            if f"{n}_pose" in _OBS_FIXED:
                bad(f"objects[{n!r}]", f"would be stored as obs/{n}_pose, a robot key; rename the prop")
        for p in task.placements:
            if p.name not in self.objects:
                bad(f"obs/{p.name}_pose", f"missing (task {self.task} places {[q.name for q in task.placements]})")
            shapes[f"obs/{p.name}_pose"] = (self.objects[p.name], (T, 7))
        for name, (a, shape) in shapes.items():
            if a is None or tuple(np.shape(a)) != shape:
                bad(name, f"expected shape {shape}, got {None if a is None else tuple(np.shape(a))}")
            if not np.isfinite(a).all():
                bad(name, "contains NaN or inf")
        if self.init_qpos is None or np.ndim(self.init_qpos) != 1:
            bad("init/qpos", "expected a (nq,) vector")
        names = set()
        for i, s in enumerate(self.skills):
            for k in ("name", "eef", "frame", "start", "end"):
                if k not in s:
                    bad(f"skills[{i}]", f"missing key {k!r}")
            if s["eef"] not in EEFS:
                bad(f"skills[{i}].eef", f"{s['eef']!r}; expected one of {EEFS}")
            if s["frame"] not in {p.name for p in task.placements}:
                bad(f"skills[{i}].frame", f"{s['frame']!r} is not a prop of {self.task}")
            if not 0 <= int(s["start"]) < int(s["end"]) <= T:
                bad(f"skills[{i}]", f"segment [{s['start']}, {s['end']}) outside [0, {T}]")
            names.add(s["name"])
        for kind, pairs in (("precedence", self.precedence), ("concurrency", self.concurrency)):
            for a, b in pairs:
                if a not in names or b not in names:
                    bad(kind, f"pair ({a}, {b}) names a skill that is not in skills")
        return self


def shipped() -> dict[str, pathlib.Path]:
    """The source demos that ship with hmg_warp: name (e.g. ``push_button_floating``) -> file."""
    here = pathlib.Path(__file__).resolve().parent
    for folder in (here.parent / "demos", here / "source_demos"):
        files = sorted(folder.glob("*.hdf5"))
        if files:
            return {f.stem: f for f in files}
    return {}


def resolve(demo: str | pathlib.Path) -> pathlib.Path:
    """A demo file path, or the name of a shipped demo."""
    p = pathlib.Path(demo)
    if p.is_file():
        return p
    ship = shipped()
    if str(demo) in ship or p.stem in ship:
        return ship[str(demo) if str(demo) in ship else p.stem]
    raise FileNotFoundError(f"demo {demo!r}: no such file and no shipped demo of that name; shipped: {sorted(ship)}")


def _get(g, key, where):
    if key not in g:
        raise DemoFormatError(f"{where}: {key}: missing")
    return np.asarray(g[key][()])


def load(path: str | pathlib.Path) -> list[Demo]:
    """Every demo in ``path``, validated (DemoFormatError names the bad field)."""
    import h5py

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such demo file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DemoFormatError(f"{path}: not a readable HDF5 file ({e}); was it truncated?") from e
    with f:
        if "data" not in f:
            raise DemoFormatError(f"{path}: /data: missing (not a demo file)")
        data = f["data"]
        if data.attrs.get("format") != FORMAT:
            raise DemoFormatError(f"{path}: /data.attrs['format']: expected {FORMAT!r}, got "
                                  f"{data.attrs.get('format')!r}; robomimic files go through import_robomimic")
        version = int(data.attrs.get("version", -1))
        if version not in READS:
            raise DemoFormatError(f"{path}: /data.attrs['version']: expected one of {READS}, got "
                                  f"{data.attrs.get('version')} (a newer hmg_warp wrote it?)")
        out = []
        keys = sorted((k for k in data if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
        if not keys:
            raise DemoFormatError(f"{path}: /data: no demo_<k> groups")
        for k in keys:
            g, where = data[k], f"{path}:/data/{k}"
            if version == 1:
                eef = {e: _get(g, f"obs/eef/{e}", where) for e in EEFS if f"obs/eef/{e}" in g}
                objs = {n: np.asarray(g["obs/object"][n][()]) for n in g["obs/object"]} if "obs/object" in g else {}
                acts = {name: _get(g, f"actions/{name}", where) for name, _ in ACTION_PARTS}
            else:
                eef = {e: _get(g, f"obs/{e}_pose", where) for e in EEFS if f"obs/{e}_pose" in g}
                objs = {n: _get(g, f"obs/{n}_pose", where) for n in json.loads(g.attrs.get("objects", "[]"))}
                a = _get(g, "actions", where)
                if a.ndim != 2 or a.shape[1] != ACTION_DIM:
                    raise DemoFormatError(f"{where}: actions: expected shape (T, {ACTION_DIM}) "
                                          f"({', '.join(f'{p} {n}' for p, n in ACTION_PARTS)}), got {a.shape}")
                acts = {name: np.ascontiguousarray(a[:, sl]) for name, sl in ACTION_SLICES.items()}
            js = lambda a: json.loads(g.attrs.get(a, "[]"))  # noqa: E731
            d = Demo(task=str(data.attrs.get("task", "")), embodiment=str(data.attrs.get("embodiment", "")),
                     time=_get(g, "time", where), init_qpos=_get(g, "init/qpos", where),
                     joint_pos=_get(g, "obs/joint_pos", where), joint_vel=_get(g, "obs/joint_vel", where),
                     base_pose=_get(g, "obs/base_pose", where), eef=eef, objects=objs, **acts,
                     skills=js("skills"), precedence=[tuple(p) for p in js("precedence")],
                     concurrency=[tuple(p) for p in js("concurrency")],
                     init_mocap_pos=np.asarray(g["init/mocap_pos"][()]) if "init/mocap_pos" in g else None,
                     init_mocap_quat=np.asarray(g["init/mocap_quat"][()]) if "init/mocap_quat" in g else None,
                     control_hz=float(data.attrs.get("control_hz", 50.0)))
            out.append(d.validate(where))
        return out


def save(path: str | pathlib.Path, demos: list[Demo], attrs: dict[str, str] | None = None):
    """Write ``demos`` (one task and embodiment) to ``path``, atomically (a crash leaves no
    half-written file); ``attrs``: more attributes of ``/data``."""
    import h5py

    if not demos:
        raise ValueError("demos: nothing to save")
    for i, d in enumerate(demos):
        d.validate(f"demos[{i}]")
        if (d.task, d.embodiment) != (demos[0].task, demos[0].embodiment):
            raise ValueError(f"demos[{i}]: {d.task}/{d.embodiment} differs from demos[0]; one task per file")
    path = pathlib.Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")

    def put(g, name, a):  # gzip level 1: the size of level 4 (the default) at 0.6x the time
        a = np.asarray(a)
        g.create_dataset(name, data=a, **({"compression": "gzip", "compression_opts": 1} if a.size > 64 else {}))

    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        env_args = {"env_name": demos[0].task, "type": None,
                    "env_kwargs": {"embodiment": demos[0].embodiment, "control_hz": demos[0].control_hz,
                                   "simulator": "hmg_warp (mujoco-warp); no robomimic env: rollouts off"}}
        data.attrs.update({"format": FORMAT, "version": VERSION, "task": demos[0].task,
                           "embodiment": demos[0].embodiment, "control_hz": demos[0].control_hz,
                           "total": sum(d.num_samples for d in demos), "env_args": json.dumps(env_args),
                           **(attrs or {})})
        names = action_names()
        for k, d in enumerate(demos):
            g = data.create_group(f"demo_{k}")
            g.attrs["num_samples"] = d.num_samples
            g.attrs["objects"] = json.dumps(list(d.objects))
            g.attrs["skills"] = json.dumps(d.skills)
            g.attrs["precedence"] = json.dumps([list(p) for p in d.precedence])
            g.attrs["concurrency"] = json.dumps([list(p) for p in d.concurrency])
            put(g, "time", d.time)
            put(g, "init/qpos", d.init_qpos)
            if d.init_mocap_pos is not None:
                put(g, "init/mocap_pos", d.init_mocap_pos)
                put(g, "init/mocap_quat", d.init_mocap_quat)
            obs = {"joint_pos": d.joint_pos, "joint_vel": d.joint_vel, "base_pose": d.base_pose,
                   **{f"{e}_pose": a for e, a in d.eef.items()}, **{f"{n}_pose": a for n, a in d.objects.items()}}
            for key, a in obs.items():
                a = np.asarray(a)
                put(g, f"obs/{key}", a)
                put(g, f"next_obs/{key}", np.concatenate([a[1:], a[-1:]]))
            put(g, "actions", np.concatenate([np.asarray(getattr(d, p)) for p, _ in ACTION_PARTS], 1))
            g["actions"].attrs["names"] = names
            end = np.zeros(d.num_samples)
            end[-1] = 1.0
            put(g, "rewards", end)
            put(g, "dones", end.astype(np.int64))
    tmp.replace(path)


# robomimic key -> our field; override with ``keys=`` for your own obs names.
ROBOMIMIC_KEYS = {
    "joint_pos": "obs/joint_pos", "joint_vel": "obs/joint_vel", "base_pose": "obs/base_pose",
    "eef/left_hand": "obs/left_hand_pose", "eef/right_hand": "obs/right_hand_pose",
    "upper_body": "actions_upper_body", "base_command": "actions_base_command", "hands": "actions_hands",
    "init_qpos": "states",
}


def import_robomimic(path: str | pathlib.Path, task: str, embodiment: str, keys: dict | None = None,
                     objects: dict[str, str] | None = None, control_hz: float = 50.0) -> list[Demo]:
    """Demos from a robomimic-style HDF5 file (``/data/demo_k`` with ``obs/*``, ``actions*`` and
    ``states``). ``keys`` maps our fields to its dataset paths inside each demo (defaults in
    ROBOMIMIC_KEYS; ``init_qpos`` takes row 0 of that dataset); ``objects`` maps prop names to
    (T, 7) pose datasets. Skills are left empty (segment them before generating)."""
    import h5py

    k = {**ROBOMIMIC_KEYS, **(keys or {})}
    out = []
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise DemoFormatError(f"{path}: /data: missing (not a robomimic file)")
        names = sorted((n for n in f["data"] if n.startswith("demo_")), key=lambda n: int(n.split("_")[1]))
        for n in names:
            g, where = f["data"][n], f"{path}:/data/{n}"
            get = lambda field_: _get(g, k[field_], where)  # noqa: E731
            T = get("joint_pos").shape[0]
            d = Demo(task=task, embodiment=embodiment, time=np.arange(T) / control_hz,
                     init_qpos=get("init_qpos")[0], joint_pos=get("joint_pos"), joint_vel=get("joint_vel"),
                     base_pose=get("base_pose"), eef={e: get(f"eef/{e}") for e in EEFS},
                     objects={o: _get(g, p, where) for o, p in (objects or {}).items()},
                     upper_body=get("upper_body"), base_command=get("base_command"), hands=get("hands"),
                     control_hz=control_hz)
            out.append(d.validate(where))
    return out
