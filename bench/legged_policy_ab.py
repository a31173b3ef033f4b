"""Legged generator, one leg policy against another on the same batches (CPU is fine): each
task's ``Generator.run_batch(default_rng([0, r]))`` with each policy, successes and failure
reasons per cell. ``--demo-dirs`` pairs each policy with the folder of the legged source demos
recorded with it (``shipped``: hmg_warp's demos/).

    python bench/legged_policy_ab.py --policies shipped train/checkpoints/it2349/policy.pt \
        --tasks push_button box_lift drill_lift push_shelf_forward drill_lift_obstacle
"""

from __future__ import annotations

import argparse
import collections
import time

import numpy as np

from _common import command_line, save_json


def main():
    from hmg_warp.generate import FAILURES, GenerateCfg, Generator

    ap = argparse.ArgumentParser()
    ap.add_argument("--policies", nargs="+", default=["shipped", "train/checkpoints/it2349/policy.pt"])
    ap.add_argument("--demo-dirs", nargs="+", default=None, help="one per policy: <dir> or shipped (default: shipped)")
    ap.add_argument("--tasks", nargs="+", default=["push_button", "box_lift", "drill_lift"])
    ap.add_argument("--num-envs", type=int, default=4)
    ap.add_argument("--episodes-per-env", type=int, default=2)
    ap.add_argument("--rng", type=int, default=0, help="the batch: default_rng([0, rng])")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    names = ["success", *FAILURES]
    dirs = a.demo_dirs or ["shipped"] * len(a.policies)
    if len(dirs) != len(a.policies):
        ap.error(f"--demo-dirs: {len(dirs)} given for {len(a.policies)} policies; give one per policy (or shipped)")
    res = {"command": command_line("legged_policy_ab.py", a), "cells": []}
    for task in a.tasks:
        for pol, ddir in zip(a.policies, dirs):  # alternated per task, the same batch each
            cfg = GenerateCfg(task=task, embodiment="legged", num_envs=a.num_envs, episodes_per_env=a.episodes_per_env,
                              device=a.device, seed=0, progress=False,
                              leg_policy=None if pol == "shipped" else pol,
                              demo=None if ddir == "shipped" else f"{ddir}/{task}_legged.hdf5")
            gen = Generator(cfg)
            t0 = time.time()
            b = gen.run_batch(np.random.default_rng([0, a.rng]))
            why = collections.Counter(names[int(r)] for r in np.asarray(b.reason).reshape(-1))
            cell = {"task": task, "policy": pol, "demos": ddir, "successes": int(np.asarray(b.success).sum()),
                    "attempts": int(np.asarray(b.reason).size), "reasons": dict(why), "wall_s": time.time() - t0}
            print(f"{task:<22}{pol:<40}{cell['successes']}/{cell['attempts']}  {dict(why)}", flush=True)
            res["cells"].append(cell)
    save_json(res, a.out)


if __name__ == "__main__":
    main()
