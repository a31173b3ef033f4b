"""Dataset writers for generated demonstrations: LeRobot v3 (default) and robomimic HDF5.

Both write episodes as they finish, each flush atomically (temporary file, then rename), so a
killed run loses at most the episodes still in flight, and both reopen an existing output with
``resume=True`` to continue where it stopped.

LeRobot v3 layout (readable by pyarrow/pandas alone, and by ``lerobot.LeRobotDataset``)::

    DIR/meta/info.json                      codebase_version v3.0, fps, features (dtype, shape, names)
    DIR/meta/stats.json                     per feature min / max / mean / std / count / q01..q99
    DIR/meta/tasks.parquet                  task, task_index
    DIR/meta/episodes/chunk-000/file-K.parquet   episode_index, tasks, length, dataset_from_index,
                                            dataset_to_index, data/chunk_index, data/file_index,
                                            stats/<feature>/{min,max,mean,std,count,q01,..,q99}
    DIR/data/chunk-000/file-K.parquet       one row per control step: observation.state,
                                            observation.environment_state, action, timestamp,
                                            frame_index, episode_index, index, task_index

``action`` is [upper-body joint targets (17), base command vx, vy, yaw_rate, z (4), hand
openings (2)]; ``observation.state`` is [joint positions, joint velocities, base x, y, yaw, z,
left and right hand poses (pos + quat wxyz)]; ``observation.environment_state`` is every prop's
pose. ``info.json`` names every entry. One data file per flush: a flush is one batch of
finished episodes, so files stay large and few; a chunk holds up to 1000 files.

The HDF5 writer keeps the demo format of :mod:`hmg_warp.demos`, robomimic's layout (``/data/demo_k``
with obs, next_obs, actions, rewards, dones; robomimic's ``train.py`` reads it with rollouts off):
every flush is one durable part file under ``DIR/hdf5_parts/``, merged into ``DIR/demos.hdf5``
when the writer closes.
"""

from __future__ import annotations

import concurrent.futures
import importlib
import json
import os
import pathlib
from typing import NamedTuple

import numpy as np

from hmg_warp.demos import Demo, action_names, joint_names, load, save

__all__ = ["LeRobotWriter", "HDF5Writer", "make_writer", "feature_names", "read_lerobot", "read_episode", "merge",
           "ShardMerge", "OutputError", "FORMATS", "CHUNK_SIZE", "MERGE_IGNORED"]

FORMATS = ("lerobot", "hdf5")
CHUNK_SIZE = 1000
_FILE = "chunk-{chunk:03d}/file-{file:03d}.parquet"


class OutputError(ValueError):
    """An output folder that cannot be written or resumed; the message says what to change."""


def feature_names(embodiment: str, props: list[str]) -> dict[str, list[str]]:
    """The names of every entry of the vector features, in order."""
    joints = [j.removesuffix("_joint") for j in joint_names(embodiment)]
    pose = ("x", "y", "z", "qw", "qx", "qy", "qz")
    return {
        "observation.state": [f"{j}.pos" for j in joints] + [f"{j}.vel" for j in joints]
        + ["base.x", "base.y", "base.yaw", "base.z"]
        + [f"{h}.{c}" for h in ("left_hand", "right_hand") for c in pose],
        "observation.environment_state": [f"{p}.{c}" for p in props for c in pose],
        "action": action_names(),
    }


def _columns(d: Demo, props: list[str]) -> dict[str, np.ndarray]:
    state = np.concatenate([d.joint_pos, d.joint_vel, d.base_pose, d.eef["left_hand"], d.eef["right_hand"]], 1)
    env = np.concatenate([d.objects[p] for p in props], 1) if props else np.zeros((d.num_samples, 0))
    action = np.concatenate([d.upper_body, d.base_command, d.hands], 1)
    return {"observation.state": state.astype(np.float32), "observation.environment_state": env.astype(np.float32),
            "action": action.astype(np.float32)}


def _write_atomic(path: pathlib.Path, write):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def _tasks_table(tasks: list[str]):
    """meta/tasks.parquet: the task strings as the pandas index (LeRobotDataset reads an item's task
    string as ``tasks.iloc[task_index].name``), task_index the one column. The pandas metadata is
    written here, so no pandas is needed; pyarrow readers see the columns task_index and task."""
    import pyarrow as pa

    cols = [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}]
    meta = {"index_columns": ["task"], "column_indexes": [], "columns": cols, "attributes": {},
            "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    return pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())},
                    metadata={"pandas": json.dumps(meta)})


def _check_writable(root: pathlib.Path):
    try:
        root.mkdir(parents=True, exist_ok=True)
        probe = root / ".write_probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise OutputError(f"--out {root}: not writable ({e.strerror or e}); choose a folder you can write") from e


# LeRobot's quantiles (stats q01 ... q99; pi0.5 normalises state and action with q01 / q99).
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_QKEYS = tuple(f"q{round(100 * q):02d}" for q in QUANTILES)


_FEATURES = ("observation.state", "observation.environment_state", "action", "timestamp")


_STATS = ("min", "max", "mean", "std", "count") + _QKEYS


def _episode_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """One episode's stats of a feature (T, D), as its episodes file row holds them."""
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    mean = x.mean(0)
    q = np.quantile(x, QUANTILES, axis=0)
    return {"min": x.min(0), "max": x.max(0), "mean": mean, "std": np.sqrt(((x - mean) ** 2).sum(0) / len(x)),
            "count": np.array([len(x)]), **dict(zip(_QKEYS, q))}


def _list_column(col, n: int) -> np.ndarray:
    """A list column of ``n`` rows of equal length (an episodes file's stats) as an (n, D) array."""
    import pyarrow as pa

    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    return col.flatten().to_numpy(zero_copy_only=False).reshape(n, -1)


def _split_episodes(table) -> tuple[dict, object]:
    """An episodes file's table as (its columns but the stats, as lists; its stats columns, a table)."""
    stats = [c for c in table.column_names if c.startswith("stats/")]
    return table.drop_columns(stats).to_pydict(), table.select(stats)


def _running_sum(start: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``start`` plus the rows of ``x`` added one at a time in order (not pairwise), so a sum split
    anywhere into blocks gives the same bits."""
    return np.add.accumulate(np.concatenate([start[None], x]), 0)[-1]


class _Stats:
    """A dataset's stats of its vector features from its episodes' (min / max / mean / std /
    count and quantiles, as the episodes files hold them): min and max over the episodes; mean and
    std from the count-weighted sums of the episodes' means and second moments; the quantiles
    the count-weighted mean of the episodes', as LeRobot aggregates them. The sums add one
    episode at a time in episode order (``np.add.accumulate``), so however the episodes were split
    into files (one process's flushes, a merge's groups) the figures are the same to the bit."""

    def __init__(self):
        self.s: dict[str, dict] = {}

    def add_table(self, t):
        """Adds the episodes of an episodes table (its ``stats/<feature>/<stat>`` columns)."""
        n = t.num_rows
        if not n:
            return
        for name in _FEATURES:
            if f"stats/{name}/mean" not in t.column_names:
                continue
            col = {k: _list_column(t.column(f"stats/{name}/{k}"), n) for k in _STATS
                   if f"stats/{name}/{k}" in t.column_names}
            cnt = col["count"][:, 0].astype(np.float64)[:, None]
            mean, std = col["mean"], col["std"]
            q = np.stack([col[k] for k in _QKEYS], 1) * cnt[:, None] if all(k in col for k in _QKEYS) else None
            a = self.s.get(name)
            if a is None:
                z = np.zeros_like(mean[0])
                a = self.s[name] = {"n": 0, "s1": z, "s2": z, "min": col["min"].min(0), "max": col["max"].max(0),
                                    "qn": None if q is None else np.zeros_like(q[0])}
            a["n"] += int(col["count"][:, 0].sum())
            a["s1"] = _running_sum(a["s1"], cnt * mean)
            a["s2"] = _running_sum(a["s2"], cnt * (std ** 2 + mean ** 2))
            a["min"], a["max"] = np.minimum(a["min"], col["min"].min(0)), np.maximum(a["max"], col["max"].max(0))
            # a block without quantiles (datasets before them): the dataset has none
            a["qn"] = None if a["qn"] is None or q is None else _running_sum(a["qn"], q)

    def as_json(self) -> dict:
        out = {}
        for k, a in self.s.items():
            n = max(a["n"], 1)
            mean = a["s1"] / n
            out[k] = {"min": a["min"].tolist(), "max": a["max"].tolist(), "mean": mean.tolist(),
                      "std": np.sqrt(np.maximum(a["s2"] / n - mean ** 2, 0.0)).tolist(), "count": [int(a["n"])]}
            if a["qn"] is not None:
                out[k].update({qk: (a["qn"][i] / n).tolist() for i, qk in enumerate(_QKEYS)})
        return out


class _Resumable:
    """What a writer holds of each generator batch: the episodes found on resume, and the count
    and frames of those found and written (where a Ray shard's next batch starts)."""

    _written: dict[int, set[int]]  # generator batch -> its episodes (``hmg/episode``)
    _held: dict[int, list[int]]  # generator batch -> [episodes, frames] of it held (found and written)

    def last_batch(self) -> int | None:
        """The highest generator batch (``hmg/batch``) among the episodes found on resume."""
        return max(self._written, default=None)

    def episodes_of(self, batch: int) -> set[int]:
        """The episodes (``hmg/episode``) of generator batch ``batch`` found on resume."""
        return set(self._written.get(batch, ()))

    def frames_of(self, batch: int) -> int:
        """The frames of generator batch ``batch``'s episodes this dataset holds."""
        return self._held.get(batch, [0, 0])[1]

    def place(self, batch: int, episodes: int, frames: int):
        """Where generator batch ``batch`` starts in the dataset its shards merge into (the
        episodes and frames of the batches before it); HDF5 parts carry no indices."""

    def _count(self, batches, lengths):
        """Counts in episodes of generator batches ``batches`` (one each) of ``lengths`` frames."""
        if batches is None or not len(batches):
            return
        b, inv, n = np.unique(np.asarray(batches, dtype=np.int64), return_inverse=True, return_counts=True)
        f = np.bincount(inv, weights=np.asarray(lengths, dtype=np.float64))
        for g, ng, fg in zip(b.tolist(), n.tolist(), f.tolist()):
            h = self._held.setdefault(g, [0, 0])
            h[0], h[1] = h[0] + ng, h[1] + int(fg)


class LeRobotWriter(_Resumable):
    """Writes a LeRobot v3 dataset in ``root``, one data file per :meth:`write`."""

    format = "lerobot"

    def __init__(self, root, task: str, embodiment: str, props: list[str], fps: float, resume: bool = False,
                 robot_type: str = "unitree_g1", config: dict | None = None):
        try:
            importlib.import_module("pyarrow.parquet")
        except ImportError as e:
            raise OutputError("--format lerobot needs pyarrow: pip install pyarrow (or pass --format hdf5)") from e
        self.root = pathlib.Path(root)
        self.task, self.embodiment, self.props, self.fps = task, embodiment, list(props), float(fps)
        self.robot_type, self.config = robot_type, dict(config or {})
        self.names = feature_names(embodiment, self.props)
        info = self.root / "meta" / "info.json"
        if info.exists() and not resume:
            raise OutputError(f"--out {self.root}: already holds a dataset; pass --resume to continue it or "
                              "choose an empty folder")
        _check_writable(self.root)
        self.num_episodes, self.num_frames, self.next_file = 0, 0, 0
        self._written, self._held, self._placed = {}, {}, {}
        self.stats = _Stats()
        if info.exists():
            self._reopen(json.loads(info.read_text()))

    # -- resume -----------------------------------------------------------------------------
    def _reopen(self, info: dict):
        import pyarrow.parquet as pq

        feats = info.get("features", {})
        for k, names in self.names.items():
            have = feats.get(k, {}).get("names")
            if have != names:
                raise OutputError(f"--out {self.root}: meta/info.json: feature {k!r} has names {have}, this run "
                                  f"writes {names} (another task or embodiment?); choose another folder")
        ep_files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        for f in ep_files:
            t, stats = _split_episodes(pq.read_table(f))
            self.num_episodes += len(t["episode_index"])
            self.num_frames += int(sum(t["length"]))
            batches = t.get("hmg/batch") or []
            for g, e in zip(batches, t.get("hmg/episode") or t.get("hmg/env") or [None] * len(batches)):
                eps = self._written.setdefault(int(g), set())
                if e is not None:
                    eps.add(int(e))
            self._count(batches, t["length"])
            self.stats.add_table(stats)
            self.next_file = max(self.next_file, self._file_index(f) + 1)
        # A data file whose episodes file never landed (killed between the two) holds no counted
        # episode: remove it so the next flush can take its place.
        for f in (self.root / "data").glob("chunk-*/file-*.parquet"):
            if self._file_index(f) >= self.next_file:
                f.unlink()
        for f in self.root.rglob("*.tmp"):
            f.unlink()

    @staticmethod
    def _file_index(f: pathlib.Path) -> int:
        return int(f.parent.name.split("-")[1]) * CHUNK_SIZE + int(f.stem.split("-")[1])

    def _path(self, kind: str, k: int) -> pathlib.Path:
        rel = _FILE.format(chunk=k // CHUNK_SIZE, file=k % CHUNK_SIZE)
        return self.root / ("data" if kind == "data" else "meta/episodes") / rel

    # -- writing ----------------------------------------------------------------------------
    def write(self, demos: list[Demo], extra: dict[str, list] | None = None) -> int:
        """Append ``demos`` as one data file (+ its episodes file); ``extra``: more per-episode
        columns for the episodes file (e.g. the generator's batch and env index). Returns how
        many were written."""
        episodes = []
        for d in demos:
            c = _columns(d, self.props)
            c["timestamp"] = d.time.astype(np.float32)
            episodes.append(c)
        return self.write_columns(episodes, extra)

    def write_columns(self, episodes: list[dict[str, np.ndarray]], extra: dict[str, list] | None = None) -> int:
        """Append episodes given as their feature columns (observation.state,
        observation.environment_state, action, timestamp: (T, ...) each) as one data file."""
        import pyarrow as pa

        if not episodes:
            return 0
        arrays = {}
        for name in _FEATURES:
            a = np.concatenate([c[name] for c in episodes])
            arrays[name] = (pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1]) if a.ndim == 2
                            else pa.array(a))
        stats: dict[str, list] = {}
        for c in episodes:
            for name in _FEATURES:
                for stat, v in _episode_stats(c[name]).items():
                    stats.setdefault(f"stats/{name}/{stat}", []).append(v.tolist())
        self.append(pa.table(arrays), np.array([len(c["timestamp"]) for c in episodes]), pa.table(stats), extra)
        return len(episodes)

    def append(self, features, lengths: np.ndarray, stats, extra: dict[str, list] | None = None, pool=None):
        """Append ``len(lengths)`` episodes as one data file: ``features`` a pyarrow table of their
        rows (the columns of ``_FEATURES``), ``stats`` a table of their ``stats/<feature>/<stat>``
        columns (one row each, as an episodes file holds them), ``extra`` more per-episode columns
        for the episodes file (e.g. the generator's batch and env index). With ``pool`` (an
        executor) the files are written there, the data file before its episodes file, and the
        metadata waits for :meth:`close` (what the pool's caller must call once it is done)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        E = len(lengths)
        if not E:
            return
        for key, v in (extra or {}).items():
            if len(v) != E:
                raise ValueError(f"extra[{key!r}]: {len(v)} values for {E} episodes")
        lengths = np.asarray(lengths, dtype=np.int64)
        ends = np.cumsum(lengths)
        rows = int(ends[-1])
        ep0, start = self._first(extra)
        table = features.select(list(_FEATURES))
        for name, col in (("frame_index", np.arange(rows, dtype=np.int64) - np.repeat(ends - lengths, lengths)),
                          ("episode_index", np.repeat(ep0 + np.arange(E, dtype=np.int64), lengths)),
                          ("index", start + np.arange(rows, dtype=np.int64)),
                          ("task_index", np.zeros(rows, dtype=np.int64))):
            table = table.append_column(name, pa.array(col))
        k, ep_table = self._add_episodes(ep0, start, lengths, stats, extra)

        def write():
            # No dictionary pages: generated episodes never repeat a float, so pyarrow's attempt
            # at one per column only costs (256 distinct push_button episodes on 2 CPU cores,
            # alternated against the writer with them: 2.4-3.4 vs 4.3-4.7 ms an episode, 44 vs
            # 49 MB; bench/dataset_write.py).
            _write_atomic(self._path("data", k), lambda p: pq.write_table(table, p, use_dictionary=False))
            _write_atomic(self._path("episodes", k), lambda p: pq.write_table(ep_table, p))

        return self._run(write, pool)

    def adopt(self, src, lengths: np.ndarray, stats, extra: dict[str, list] | None = None, pool=None):
        """Append the episodes of ``src``, another LeRobot dataset's data file whose rows already
        carry this dataset's next episode and frame indices (a shard's batch written where the
        merge places it, :meth:`place`), as this dataset's next data file: hard-linked (copied
        where the filesystem has no links), not read or written again. The caller vouches for
        the indices; ``lengths``, ``stats``, ``extra`` and ``pool`` as in :meth:`append`."""
        import shutil

        import pyarrow.parquet as pq

        lengths = np.asarray(lengths, dtype=np.int64)
        if not len(lengths):
            return
        k, ep_table = self._add_episodes(self.num_episodes, self.num_frames, lengths, stats, extra)

        def write():
            dst = self._path("data", k)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.unlink(missing_ok=True)
            try:
                os.link(src, dst)
            except OSError:  # no hard links here (or another filesystem): a plain copy, still no re-encoding
                _write_atomic(dst, lambda p: shutil.copyfile(src, p))
            _write_atomic(self._path("episodes", k), lambda p: pq.write_table(ep_table, p))

        return self._run(write, pool)

    def _first(self, extra: dict[str, list] | None) -> tuple[int, int]:
        """The first episode and frame index of the next episodes: this dataset's next, or where
        :meth:`place` put their generator batch (in the dataset the shards merge into)."""
        b = (extra or {}).get("hmg/batch")
        if b is not None and len(b) and int(b[0]) in self._placed and all(int(x) == int(b[0]) for x in b):
            g = int(b[0])
            e0, f0 = self._placed[g]
            return e0 + self._held.get(g, [0, 0])[0], f0 + self.frames_of(g)
        return self.num_episodes, self.num_frames

    def place(self, batch: int, episodes: int, frames: int):
        """Number generator batch ``batch``'s episodes and rows from ``episodes`` and ``frames`` on,
        where the merge of the shards puts them, so the merge links its data files instead of
        rewriting them (:meth:`adopt`); such a shard dataset's indices are the merged one's."""
        self._placed[int(batch)] = (int(episodes), int(frames))

    def _add_episodes(self, ep0: int, start: int, lengths: np.ndarray, stats, extra) -> tuple[int, object]:
        """The next data file's index and its episodes table (episodes from ``ep0``, rows from
        ``start``); counts them in."""
        import pyarrow as pa

        E = len(lengths)
        k = self.next_file
        ends = np.cumsum(lengths)
        chunk, file = k // CHUNK_SIZE, k % CHUNK_SIZE
        eps = {"episode_index": pa.array(ep0 + np.arange(E, dtype=np.int64)),
               "tasks": pa.array([[self._task_string()]] * E),
               "length": pa.array(lengths), "dataset_from_index": pa.array(start + ends - lengths),
               "dataset_to_index": pa.array(start + ends)}
        for key, v in (("data/chunk_index", chunk), ("data/file_index", file), ("meta/episodes/chunk_index", chunk),
                       ("meta/episodes/file_index", file)):
            eps[key] = pa.array(np.full(E, v, dtype=np.int64))
        ep_table = pa.table(eps)
        for name in stats.column_names:
            ep_table = ep_table.append_column(name, stats.column(name))
        for key, v in (extra or {}).items():
            ep_table = ep_table.append_column(key, pa.array(v))
        self.stats.add_table(stats)
        self._count((extra or {}).get("hmg/batch"), lengths)
        self.next_file += 1
        self.num_episodes += E
        self.num_frames += int(ends[-1])
        return k, ep_table

    def _run(self, write, pool):
        if pool is not None:
            return pool.submit(write)
        write()
        self._write_meta()

    def _task_string(self) -> str:
        return self.task.replace("_", " ")

    def _write_meta(self):
        import pyarrow.parquet as pq

        feats = {k: {"dtype": "float32", "shape": [len(v)], "names": v} for k, v in self.names.items()}
        feats.update({"timestamp": {"dtype": "float32", "shape": [1], "names": None},
                      **{k: {"dtype": "int64", "shape": [1], "names": None}
                         for k in ("frame_index", "episode_index", "index", "task_index")}})
        info = {"codebase_version": "v3.0", "robot_type": self.robot_type, "total_episodes": self.num_episodes,
                "total_frames": self.num_frames, "total_tasks": 1, "chunks_size": CHUNK_SIZE,
                "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": self.fps,
                "splits": {"train": f"0:{self.num_episodes}"},
                "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
                "features": feats,
                "hmg_warp": {"task": self.task, "embodiment": self.embodiment, "config": self.config}}
        meta = self.root / "meta"
        _write_atomic(meta / "info.json", lambda p: p.write_text(json.dumps(info, indent=2)))
        _write_atomic(meta / "stats.json", lambda p: p.write_text(json.dumps(self.stats.as_json(), indent=2)))
        _write_atomic(meta / "tasks.parquet", lambda p: pq.write_table(_tasks_table([self._task_string()]), p))

    def close(self):
        if self.num_episodes:
            self._write_meta()


class HDF5Writer(_Resumable):
    """robomimic-style HDF5 (the :mod:`hmg_warp.demos` format): durable part files while running,
    ``DIR/demos.hdf5`` (every episode) after :meth:`close`."""

    format = "hdf5"

    def __init__(self, root, task: str, embodiment: str, props: list[str], fps: float, resume: bool = False,
                 config: dict | None = None):
        import h5py

        self.root = pathlib.Path(root)
        self.parts = self.root / "hdf5_parts"
        existing = sorted(self.parts.glob("part-*.hdf5")) if self.parts.exists() else []
        if (existing or (self.root / "demos.hdf5").exists()) and not resume:
            raise OutputError(f"--out {self.root}: already holds demos; pass --resume to continue or choose an "
                              "empty folder")
        _check_writable(self.root)
        for f in self.parts.glob("*.tmp") if self.parts.exists() else []:
            f.unlink()
        self.num_episodes = 0
        self.next_file = 1 + max((int(f.stem.split("-")[1]) for f in existing), default=-1)
        # part-<n>-b<batch>.hdf5: the generator batch of the part; its /data attrs "hmg/episode"
        # (JSON) its episodes, for resume
        self._written, self._held = {}, {}
        for f in existing:
            demos = load(f)
            self.num_episodes += len(demos)
            if "-b" in f.stem:
                self._count([int(f.stem.split("-b")[1])] * len(demos), [len(d.time) for d in demos])
                with h5py.File(f, "r") as h:
                    eps = json.loads(h["data"].attrs.get("hmg/episode", "[]"))
                self._written.setdefault(int(f.stem.split("-b")[1]), set()).update(int(e) for e in eps)

    def write(self, demos: list[Demo], extra: dict[str, list] | None = None) -> int:
        """Append ``demos`` as one part file; of ``extra`` only ``hmg/batch`` (one batch per part,
        in the name) and ``hmg/episode`` (an attribute of ``/data``) are kept."""
        if not demos:
            return 0
        self.parts.mkdir(parents=True, exist_ok=True)
        tag, attrs = "", {}
        if extra and extra.get("hmg/batch"):
            if len(set(extra["hmg/batch"])) != 1:
                raise ValueError(f"hmg/batch {sorted(set(extra['hmg/batch']))}: one generator batch per part")
            tag = f"-b{extra['hmg/batch'][0]}"
            attrs["hmg/episode"] = json.dumps([int(e) for e in extra.get("hmg/episode", [])])
        save(self.parts / f"part-{self.next_file:05d}{tag}.hdf5", demos, attrs=attrs)
        self._count((extra or {}).get("hmg/batch"), [len(d.time) for d in demos])
        self.next_file += 1
        self.num_episodes += len(demos)
        return len(demos)

    def close(self):
        parts = sorted(self.parts.glob("part-*.hdf5")) if self.parts.exists() else []
        if parts:
            save(self.root / "demos.hdf5", [d for f in parts for d in load(f)])


def make_writer(fmt: str, root, task: str, embodiment: str, props: list[str], fps: float, resume: bool,
                config: dict | None = None):
    if fmt == "lerobot":
        return LeRobotWriter(root, task, embodiment, props, fps, resume, config=config)
    if fmt == "hdf5":
        return HDF5Writer(root, task, embodiment, props, fps, resume, config=config)
    raise OutputError(f"--format {fmt!r}: expected one of {FORMATS}")


def read_lerobot(root) -> dict[str, np.ndarray]:
    """Every data column of a LeRobot v3 dataset as numpy arrays (rows in index order)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted(pathlib.Path(root, "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no data/chunk-*/file-*.parquet")
    out = _table_numpy(pa.concat_tables([pq.read_table(f) for f in files]))
    order = np.argsort(out["index"], kind="stable")
    return {k: v[order] for k, v in out.items()}


def read_episode(root, episode: int) -> Demo:
    """Episode ``episode`` of a LeRobot dataset this package wrote, as a :class:`Demo` (for
    :mod:`hmg_warp.render`, or to use as a source demo after adding skills). Only its data file
    is read. LeRobot keeps no initial state: ``init_qpos`` is empty and the static props stand
    where ``objects`` has them; no skills."""
    import pyarrow.parquet as pq

    root = pathlib.Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{root}: no meta/info.json (not a LeRobot dataset)")
    info = json.loads(info_path.read_text())
    h = info.get("hmg_warp") or {}
    if "task" not in h:
        raise OutputError(f"{info_path}: no 'hmg_warp' entry with the task; this reads datasets hmg_warp wrote")
    where = None
    for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        t = pq.read_table(f, columns=["episode_index", "data/chunk_index", "data/file_index", "dataset_from_index",
                                      "dataset_to_index"]).to_pydict()
        if episode in t["episode_index"]:
            i = t["episode_index"].index(episode)
            where = {k: int(v[i]) for k, v in t.items()}
            break
    n = int(info.get("total_episodes", 0))
    if where is None:
        raise IndexError(f"episode {episode}: {root} holds episodes 0..{n - 1}")
    d = _table_numpy(pq.read_table(root / "data" / _FILE.format(chunk=where["data/chunk_index"],
                                                                file=where["data/file_index"])))
    rows = (d["index"] >= where["dataset_from_index"]) & (d["index"] < where["dataset_to_index"])
    order = np.argsort(d["index"][rows], kind="stable")
    col = {k: d[k][rows][order].astype(np.float64) for k in ("observation.state", "observation.environment_state",
                                                            "action", "timestamp")}
    names = info["features"]["observation.environment_state"]["names"]
    props = [n.rsplit(".", 1)[0] for n in names[::7]]
    st, act = col["observation.state"], col["action"]
    nj = len(joint_names(h.get("embodiment", "floating")))
    return Demo(task=h["task"], embodiment=h.get("embodiment", "floating"), time=col["timestamp"].reshape(-1),
                init_qpos=np.zeros(0), joint_pos=st[:, :nj], joint_vel=st[:, nj:2 * nj],
                base_pose=st[:, 2 * nj:2 * nj + 4],
                eef={"left_hand": st[:, 2 * nj + 4:2 * nj + 11], "right_hand": st[:, 2 * nj + 11:2 * nj + 18]},
                objects={p: col["observation.environment_state"][:, 7 * j:7 * j + 7] for j, p in enumerate(props)},
                upper_body=act[:, :17], base_command=act[:, 17:21], hands=act[:, 21:23],
                control_hz=float(info.get("fps", 50.0)))


# Generator options that may differ between the shards of one run.
MERGE_IGNORED = ("out", "resume", "progress", "device", "shard", "num_demos", "max_attempts", "ray", "ray_address",
                 "num_gpus", "num_shards", "ray_retries", "flush_s")


def merge(inputs, out, num_episodes: int | None = None) -> int:
    """Combine the LeRobot shard datasets ``inputs`` (``generate --shard I/N``) into one dataset
    at ``out``: episodes ordered by (generator batch, the step they ended in, episode), the
    order one process writes them in, so N shards give the dataset one process with the same
    seed would; ``num_episodes`` keeps the first ones. Shards of different
    runs are refused, naming the differing field. Returns the number of episodes written."""
    roots = [pathlib.Path(r) for r in inputs]
    if not roots:
        raise OutputError("merge: no input datasets")
    for r in roots:
        if not (r / "meta" / "info.json").is_file():
            raise OutputError(f"merge: {r}: no meta/info.json (not a LeRobot dataset)")
    with ShardMerge(roots, out, num_episodes) as m:
        m.add()
    return m.written


class _Episode(NamedTuple):
    """A shard's episode as a merge orders and finds it: the sort key first (the generator batch,
    the step it ended in, its index in the batch), then where its rows and its stats are."""

    batch: int
    end_step: int
    episode: int
    shard: int
    chunk: int
    file: int
    lo: int  # its rows: dataset_from_index, dataset_to_index of its shard
    hi: int
    source: int
    env: int
    table: int  # its episodes file (ShardMerge.ep_tables) and row there
    row: int
    index: int  # its episode_index in its shard (the merged one's where the shard was placed)


class ShardMerge:
    """:func:`merge` batch by batch, while the shards still run (the Ray launcher's): each
    :meth:`add` writes the episodes of the generator batches below ``upto`` not yet written, in
    the order :func:`merge` writes them, so what a run merged as it went is the dataset one
    merge at the end writes. A shard with no dataset yet (no episode so far) joins when it has one.

    pyarrow's parquet reads and writes run outside the GIL: the shards' files are read and the
    merged ones written on a thread pool, the data files read ahead of their use."""

    def __init__(self, inputs, out, num_episodes: int | None = None):
        self.roots = [pathlib.Path(r) for r in inputs]
        self.out, self.num_episodes = out, num_episodes
        self.threads = max(1, min(8, os.cpu_count() or 1))
        self.pool = concurrent.futures.ThreadPoolExecutor(self.threads)
        self.base, self.base_root, self.shards = None, None, set()
        self.joined: set[int] = set()
        self.seen: set[pathlib.Path] = set()  # the episodes files read (a file, once written, never changes)
        self.records: list[tuple] = []  # episodes read, not yet written
        self.ep_tables: list = []
        self.writer: LeRobotWriter | None = None

    @property
    def written(self) -> int:
        """The episodes written so far."""
        return self.writer.num_episodes if self.writer is not None else 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _join(self, si: int) -> bool:
        """Checks shard ``si``'s info.json against the first shard's once it has one."""
        r = self.roots[si]
        if si in self.joined:
            return True
        f = r / "meta" / "info.json"
        if not f.is_file():
            return False
        inf = json.loads(f.read_text())
        if self.base is None:
            self.base, self.base_root = inf, r
        base, r0 = self.base, self.base_root
        for key in ("fps", "robot_type", "codebase_version"):
            if inf.get(key) != base.get(key):
                raise OutputError(f"merge: {r}: {key} is {inf.get(key)!r}, {r0} has {base.get(key)!r}")
        for k in ("observation.state", "observation.environment_state", "action"):
            if inf["features"].get(k) != base["features"].get(k):
                raise OutputError(f"merge: {r}: feature {k!r} differs from {r0}")
        h0, h = base.get("hmg_warp", {}), inf.get("hmg_warp", {})
        for key in ("task", "embodiment"):
            if h.get(key) != h0.get(key):
                raise OutputError(f"merge: {r}: {key} is {h.get(key)!r}, {r0} has {h0.get(key)!r}")
        c0, c = h0.get("config", {}), h.get("config", {})
        for key in sorted(set(c0) | set(c)):
            if key not in MERGE_IGNORED and c.get(key) != c0.get(key):
                raise OutputError(f"merge: {r}: config field {key!r} is {c.get(key)!r}, {r0} has "
                                  f"{c0.get(key)!r}; merge only the shards of one run")
        shard = c.get("shard") or "0/1"
        if shard in self.shards:
            raise OutputError(f"merge: {r}: shard {shard} given twice")
        self.shards.add(shard)
        self.joined.add(si)
        return True

    def _read_new(self):
        """Every episode of the episodes files not read yet: its sort key, where its rows are and
        its row in its episodes file (its stats are passed through, not computed again)."""
        import pyarrow.parquet as pq

        files = [(si, f) for si, r in enumerate(self.roots) if self._join(si)
                 for f in sorted((r / "meta" / "episodes").glob("chunk-*/file-*.parquet")) if f not in self.seen]
        for (si, f), table in zip(files, self.pool.map(lambda x: pq.read_table(x[1]), files)):
            self.seen.add(f)
            t, stats = _split_episodes(table)
            ti = len(self.ep_tables)
            self.ep_tables.append(stats)
            n = len(t["episode_index"])
            batch = t.get("hmg/batch", [0] * n)
            env = t.get("hmg/env", t["episode_index"])
            episode = t.get("hmg/episode", env)  # its index in the batch (datasets before it: the env's)
            source = t.get("hmg/source", [0] * n)
            end = t.get("hmg/end_step", [0] * n)  # the generator writes a batch in finish order
            for i in range(n):
                self.records.append(_Episode(int(batch[i]), int(end[i]), int(episode[i]), si, int(t["data/chunk_index"][i]),
                                             int(t["data/file_index"][i]), int(t["dataset_from_index"][i]),
                                             int(t["dataset_to_index"][i]), int(source[i]), int(env[i]), ti, i,
                                             int(t["episode_index"][i])))

    def add(self, upto: int | None = None):
        """Write the episodes of the batches below ``upto`` (None: all) not written yet; the
        caller vouches that those batches have ended in every shard."""
        self._read_new()
        self.records.sort()
        cut = len(self.records) if upto is None else next(
            (j for j, r in enumerate(self.records) if r.batch >= upto), len(self.records))
        if self.num_episodes is not None:
            cut = min(cut, self.num_episodes - self.written)
        records, self.records = self.records[:cut], self.records[cut:]
        if not records:
            return
        if upto is None:
            _check_batches_covered(self.roots, records)
        if self.writer is None:
            h0 = self.base.get("hmg_warp", {})
            props = [n.rsplit(".", 1)[0] for n in self.base["features"]["observation.environment_state"]["names"][::7]]
            cfg = {k: v for k, v in h0.get("config", {}).items() if k != "shard"}
            self.writer = LeRobotWriter(self.out, h0.get("task", "task"), h0.get("embodiment", "floating"), props,
                                        self.base["fps"], robot_type=self.base.get("robot_type", "unitree_g1"),
                                        config=cfg)
        pending: list = []
        for adopt, recs in self._segments(records):
            if adopt:  # a shard's whole data file, its rows already numbered as here: linked
                r0 = recs[0]
                src = self.roots[r0.shard] / "data" / _FILE.format(chunk=r0.chunk, file=r0.file)
                pending.append(self.writer.adopt(src, np.array([r.hi - r.lo for r in recs]), self.ep_tables[r0.table],
                                                 _extra(recs), pool=self.pool))
            else:
                self._rewrite(recs, pending)
        for f in pending:
            f.result()
        self.writer.close()  # the metadata of what is written so far

    def _segments(self, records) -> list[tuple[bool, list]]:
        """``records`` (in merged order) cut into runs to link (True: a shard's whole data file,
        in its order, whose episode and frame indices are those the merged dataset gives them) and
        runs to rewrite (False)."""
        e, f, at = self.writer.num_episodes, self.writer.num_frames, 0
        out: list[tuple[bool, list]] = []
        for ti, row, stop, cnt in _runs(records, lambda r: (r.table, r.row, r.row + 1)):
            recs, at = records[at:at + cnt], at + cnt
            whole = (row == 0 and stop == self.ep_tables[ti].num_rows and recs[0].index == e and recs[0].lo == f
                     and all(b.lo == a.hi for a, b in zip(recs, recs[1:])))
            if whole or not out or out[-1][0]:
                out.append((whole, list(recs)))
            else:
                out[-1][1].extend(recs)
            e, f = e + cnt, f + sum(r.hi - r.lo for r in recs)
        return out

    def _rewrite(self, records, pending):
        """Writes ``records`` anew: one output file per 256 episodes, gathered as zero-copy slices
        of the shards' data files (read ahead on the pool)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        # each source run: ((shard, chunk, file), first row index, stop, episodes)
        groups = [records[g0:g0 + 256] for g0 in range(0, len(records), 256)]
        group_runs = [_runs(g, lambda r: ((r.shard, r.chunk, r.file), r.lo, r.hi)) for g in groups]
        first_use, last_use = {}, {}
        for gi, rs in enumerate(group_runs):
            for key, *_ in rs:
                first_use.setdefault(key, gi)
                last_use[key] = gi
        order = sorted(first_use, key=first_use.get)
        reads: dict = {}

        def read(key):
            si, chunk, file = key
            t = pq.read_table(self.roots[si] / "data" / _FILE.format(chunk=chunk, file=file),
                              columns=["index", *_FEATURES])
            return t, int(t.column("index")[0].as_py()) if t.num_rows else 0

        ahead = 0
        for gi, (group, rs) in enumerate(zip(groups, group_runs)):
            while ahead < len(order) and first_use[order[ahead]] <= gi + self.threads:
                reads[order[ahead]] = self.pool.submit(read, order[ahead])
                ahead += 1
            parts = []
            for key, lo, hi, _ in rs:
                t, first = reads[key].result()
                parts.append(t.slice(lo - first, hi - lo))
                if last_use[key] == gi:
                    del reads[key]
            stats = pa.concat_tables([self.ep_tables[ti].slice(row, cnt) for ti, row, _, cnt
                                      in _runs(group, lambda r: (r.table, r.row, r.row + 1))])
            pending.append(self.writer.append(pa.concat_tables(parts), np.array([r.hi - r.lo for r in group]), stats,
                                              _extra(group), pool=self.pool))
            while len(pending) > 2 * self.threads:  # the slices hold their files' tables until written
                pending.pop(0).result()

    def close(self):
        self.pool.shutdown()


def _extra(records) -> dict[str, list]:
    """The generator's per-episode columns of merged ``records`` (their episodes file's ``hmg/*``)."""
    return {f"hmg/{k}": [getattr(r, k) for r in records] for k in ("batch", "end_step", "episode", "source", "env")}


def _runs(items, at) -> list[list]:
    """Consecutive ``items`` whose ``at`` keys continue one another, as [source, start, stop,
    count] lists (``at(item)``: (source, start, stop))."""
    out = []
    for it in items:
        src, lo, hi = at(it)
        if out and out[-1][0] == src and out[-1][2] == lo:
            out[-1][2], out[-1][3] = hi, out[-1][3] + 1
        else:
            out.append([src, lo, hi, 1])
    return out


def _check_batches_covered(roots, records):
    """A merged prefix must not skip a batch that its shard never ran (a shard stopped early)."""
    if not records:
        return
    ran = {}
    for r in roots:
        st = r / "stats.json"
        if not st.is_file():
            return  # not written by the generator: nothing to check against
        rep = json.loads(st.read_text())
        i, n = (int(x) for x in (rep.get("cfg", {}).get("shard") or "0/1").split("/"))
        ran[i] = (n, int(rep.get("next_batch_k", 0)))
    top = records[-1][0]
    for g in range(top + 1):
        n = next(iter(ran.values()))[0]
        i = g % n
        if i not in ran or g // n >= ran[i][1]:
            raise OutputError(f"merge: batch {g} (shard {i}/{n}) was never run but later batches are kept; resume "
                              f"that shard with --resume and a larger --num-demos, or pass a smaller --num-episodes")


def _table_numpy(t) -> dict[str, np.ndarray]:
    import pyarrow as pa

    out = {}
    for name in t.column_names:
        col = t.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(col.type):
            out[name] = col.flatten().to_numpy().reshape(len(col), col.type.list_size)
        else:
            out[name] = col.to_numpy()
    return out


def main(argv=None):
    """``python -m hmg_warp.datasets merge OUT IN [IN ...] [--num-episodes N]``."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m hmg_warp.datasets")
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("merge", help="combine generator shards into one LeRobot dataset")
    m.add_argument("out")
    m.add_argument("inputs", nargs="+")
    m.add_argument("--num-episodes", type=int, default=None)
    a = ap.parse_args(argv)
    try:
        n = merge(a.inputs, a.out, a.num_episodes)
    except (OutputError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"{a.out}: {n} episodes from {len(a.inputs)} datasets")


if __name__ == "__main__":
    main()
