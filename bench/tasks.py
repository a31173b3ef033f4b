"""Benchmark: env-steps/s of every task scene (robot standing, props, contacts), issue 7.

    python bench/tasks.py [--num-envs 4096] [--steps 200] [--embodiment legged] [--out results.json]

Each scene steps in a CUDA graph of 10 physics steps (Sim substeps); the G1 alone is the
baseline in the same run. Target: >= 1M env-steps/s per scene on an H100/H200.
"""

from __future__ import annotations

import argparse
import time

import warp as wp
from _common import save_json


def rate(sim, steps: int) -> float:
    sim.step()  # capture + warm up
    wp.synchronize_device(sim.device)
    t0 = time.perf_counter()
    for _ in range(steps // sim.cfg.substeps):
        sim.step()
    wp.synchronize_device(sim.device)
    return sim.nworld * (steps // sim.cfg.substeps) * sim.cfg.substeps / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--num-envs", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--embodiment", default="legged")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    import hmg_warp.tasks as tasks
    from hmg_warp.robot import G1
    from hmg_warp.scene import g1_scene
    from hmg_warp.sim import Sim, SimCfg

    robot = G1(a.embodiment)
    dev = wp.get_device(a.device)
    cfg = lambda: SimCfg(nworld=a.num_envs, device=str(dev), substeps=10, nconmax=128, njmax=512)  # noqa: E731
    rows = {"device": dev.name if dev.is_cuda else "cpu", "num_envs": a.num_envs, "embodiment": a.embodiment}
    base = Sim(g1_scene(robot), cfg())
    base.reset()
    rows["g1_alone"] = rate(base, a.steps)
    del base
    for name in tasks.names():
        env = tasks.make(name, a.num_envs, str(dev), a.embodiment, robot=robot, sim_cfg=cfg())
        env.reset()
        rows[name] = rate(env.sim, a.steps)
        print(f"{name:24s} {rows[name]:12,.0f} env-steps/s  ({rows[name] / rows['g1_alone']:.2f} x G1 alone)",
              flush=True)
        del env
    save_json(rows, a.out, show=True)


if __name__ == "__main__":
    main()
