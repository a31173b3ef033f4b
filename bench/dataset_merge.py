"""Merge cost: two LeRobot shard datasets of synthetic episodes merged into one (CPU,
``hmg_warp.datasets.merge``, what the Ray launcher does after its shards finish).

    python bench/dataset_merge.py --episodes 1024 --frames 250
    python bench/dataset_merge.py --placed      # shards written where the merge puts them: linked
    PYTHONPATH=<worktree of another commit> python bench/dataset_merge.py   # that commit's merge
    git show REV:hmg_warp/datasets.py > /tmp/d.py && python bench/dataset_merge.py --module /tmp/d.py

Run both lines in one session for a same-machine baseline (``--module``: the writer and merge of
another commit's datasets.py, loaded in place of hmg_warp.datasets).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import tempfile
import time

import numpy as np

from _common import command_line, save_json


def _datasets(path: str | None):
    if path is None:
        import hmg_warp.datasets as mod

        return mod
    import importlib.util

    spec = importlib.util.spec_from_file_location("hmg_warp._bench_datasets", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=1024, help="per shard")
    ap.add_argument("--frames", type=int, default=250)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--module", default=None, help="a datasets.py to use instead of hmg_warp.datasets")
    ap.add_argument("--placed", action="store_true",
                    help="each shard's batch written at its place in the merged dataset (the Ray launcher's shards "
                         "once the batches before theirs have ended): the merge links their files")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    mod = _datasets(a.module)
    LeRobotWriter, feature_names, merge = mod.LeRobotWriter, mod.feature_names, mod.merge
    props = ["button_panel"]
    dims = {k: len(v) for k, v in feature_names("floating", props).items()}
    rng = np.random.default_rng(0)
    root = pathlib.Path(tempfile.mkdtemp(prefix="bench_merge_"))
    try:
        shards = []
        for s in range(2):  # shard s holds generator batch s, written 256 episodes a file
            w = LeRobotWriter(root / f"s{s}", "push_button", "floating", props, 50.0, config={"shard": f"{s}/2"})
            if a.placed:
                w.place(s, s * a.episodes, s * a.episodes * a.frames)
            for b0 in range(0, a.episodes, 256):
                n = min(256, a.episodes - b0)
                eps = [{**{k: rng.standard_normal((a.frames, d)).astype(np.float32) for k, d in dims.items()},
                        "timestamp": np.arange(a.frames, dtype=np.float32) / 50} for _ in range(n)]
                idx = list(range(b0, b0 + n))
                w.write_columns(eps, {"hmg/batch": [s] * n, "hmg/end_step": idx, "hmg/episode": idx,
                                      "hmg/source": [0] * n, "hmg/env": idx})
            w.close()
            shards.append(root / f"s{s}")
        times = []
        for r in range(a.repeats):
            t0 = time.perf_counter()
            n = merge(shards, root / f"merged{r}")
            times.append(time.perf_counter() - t0)
        inodes = {f.stat().st_ino for s in shards for f in (s / "data").rglob("*.parquet")}
        linked = sum(f.stat().st_ino in inodes for f in (root / "merged0" / "data").rglob("*.parquet"))
        res = {"command": command_line("dataset_merge.py", a), "module": a.module or "hmg_warp.datasets",
               "placed": a.placed, "linked_files": linked,
               "cpus": os.cpu_count(), "episodes": n, "frames_per_episode": a.frames, "merge_s": times, "merge_s_min": min(times),
               "ms_per_episode": 1e3 * min(times) / n}
        print(f"merged {n} episodes of {a.frames} frames: {min(times):.2f} s (best of {a.repeats}), "
              f"{res['ms_per_episode']:.2f} ms an episode, {linked} data files linked")
        save_json(res, a.out)
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
