"""Writer cost per episode: the LeRobot and HDF5 writers on copies of a shipped source demo (CPU,
disk-bound; what the generator's writer thread spends per flush, and the files' size).

    python bench/dataset_write.py --demo box_lift_floating --episodes 100 --flushes 4
    PYTHONPATH=<worktree of another commit> python bench/dataset_write.py   # that commit's writers

Run both lines in one session for a same-machine baseline.
"""

from __future__ import annotations

import argparse
import copy
import pathlib
import shutil
import tempfile
import time

import numpy as np

from _common import save_json


def main():
    from hmg_warp.datasets import HDF5Writer, LeRobotWriter
    from hmg_warp.demos import load, resolve

    ap = argparse.ArgumentParser()
    ap.add_argument("--demo", default="box_lift_floating")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--flushes", type=int, default=4)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    d = load(resolve(a.demo))[0]
    # Distinct episodes, as the generator writes: every copy's recorded signals offset by a
    # little noise (identical copies flatter the parquet writer's dictionary pages).
    rng = np.random.default_rng(0)
    eps = [copy.deepcopy(d) for _ in range(a.episodes)]
    for e in eps:
        for name in ("joint_pos", "joint_vel", "base_pose", "upper_body"):
            setattr(e, name, getattr(e, name) + rng.normal(0.0, 1e-3, getattr(e, name).shape))
    per = -(-a.episodes // a.flushes)
    res = {"command": f"python bench/dataset_write.py --demo {a.demo} --episodes {a.episodes} --flushes {a.flushes}",
           "steps_per_episode": d.num_samples}
    for W in (LeRobotWriter, HDF5Writer):
        root = pathlib.Path(tempfile.mkdtemp())
        try:
            w = W(root / "out", d.task, d.embodiment, list(d.objects), d.control_hz)
            t0 = time.perf_counter()
            for k in range(0, a.episodes, per):
                w.write(eps[k:k + per])
            t1 = time.perf_counter()
            w.close()
            t2 = time.perf_counter()
            size = sum(f.stat().st_size for f in (root / "out").rglob("*") if f.is_file())
        finally:
            shutil.rmtree(root, ignore_errors=True)
        res[W.format] = {"write_ms_per_episode": 1e3 * (t1 - t0) / a.episodes, "close_s": t2 - t1,
                         "mb_on_disk": size / 1e6}
        print(f"{W.format}: write {res[W.format]['write_ms_per_episode']:.1f} ms/episode, close "
              f"{t2 - t1:.2f} s, {size / 1e6:.0f} MB on disk (parts and merged file)")
    save_json(res, a.out)


if __name__ == "__main__":
    main()
