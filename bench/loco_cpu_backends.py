"""The locomotion env on a CPU: env-steps/s of the two physics backends, stepped by the shipped
policy (the states training sees), in one process, warp (mujoco-warp on Warp's CPU device) as the
baseline of rollout (MuJoCo C through mujoco.rollout's threads).

    python bench/loco_cpu_backends.py --num-envs 512 --steps 20

A CPU benchmark by nature: it says what training without a GPU gets, not what a GPU does.
"""

from __future__ import annotations

import argparse
import os
import time

import torch
from _common import save_json


def _step(env, policy):
    targets = policy.act(env.qpos, env.qvel, env.command)
    _, _, done, _ = env.step((targets - env.layout.leg_default) / env.layout.action_scale)
    policy.reset(done)


def main():
    from hmg_warp.locomotion import LocomotionPolicy
    from hmg_warp.tasks.locomotion import LocomotionCfg, LocomotionEnv

    ap = argparse.ArgumentParser()
    ap.add_argument("--num-envs", type=int, default=512)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warp-envs", type=int, default=None, help="the warp backend's env count (default: the same)")
    ap.add_argument("--backends", default="warp,rollout", help="which, in this order")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    res = {"command": f"python bench/loco_cpu_backends.py --num-envs {a.num_envs} --steps {a.steps}",
           "cpu_cores": os.cpu_count(), "torch_threads": torch.get_num_threads(), "backends": {}}
    for backend in a.backends.split(","):
        n = a.warp_envs or a.num_envs if backend == "warp" else a.num_envs
        env = LocomotionEnv(LocomotionCfg(num_envs=n, device="cpu", backend=backend))
        policy = LocomotionPolicy(env.robot, n, "cpu")

        for _ in range(3):  # compile (warp) and warm up
            _step(env, policy)
        t0 = time.perf_counter()
        for _ in range(a.steps):
            _step(env, policy)
        dt = (time.perf_counter() - t0) / a.steps
        res["backends"][backend] = {"num_envs": n, "ms_per_step": dt * 1e3, "env_steps_per_s": n / dt}
        print(f"{backend:8s} {n:5d} envs: {dt * 1e3:8.1f} ms per policy step, {n / dt:8.0f} env-steps/s", flush=True)
        del env, policy
    b = res["backends"]
    if len(b) == 2:
        res["speedup"] = b["rollout"]["env_steps_per_s"] / b["warp"]["env_steps_per_s"]
        print(f"rollout / warp: x{res['speedup']:.1f}")
    if a.out:
        save_json(res, a.out)


if __name__ == "__main__":
    main()
