"""Benchmark: where a leg-policy training iteration's collection time goes (issue 3's 150k
env-steps/s target), at the training size.

    python bench/loco_split.py [--num-envs 4096] [--steps 48] [--out loco_split.json]

Times, each synchronised and over ``--steps`` policy steps: the physics alone (``Sim.step``,
4 substeps, one CUDA graph); the env step (physics + observations, rewards, resets in torch);
the env step with the physics stubbed out (torch only); the PPO actor/critic's ``act`` and
``process_env_step``; and one full rsl-rl iteration (collection + update) for the env-steps/s
that training prints. It also counts the env step's torch operators (a kernel launch each on
the GPU) and, with the torch profiler, the device time against the host time of the env step:
a host time well above the device time means the step is bound by launches, not by the GPU.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "train"))

_VIEWS = {"aten::slice", "aten::select", "aten::unsqueeze", "aten::view", "aten::expand", "aten::reshape",
          "aten::t", "aten::as_strided", "aten::alias", "aten::detach", "aten::lift_fresh", "aten::_unsafe_view"}


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time(fn, steps: int, device) -> float:
    """Seconds per call, after two warm-up calls."""
    fn()
    fn()
    _sync(device)
    t = time.perf_counter()
    for _ in range(steps):
        fn()
    _sync(device)
    return (time.perf_counter() - t) / steps


def run(num_envs: int, steps: int, device: str | None) -> dict:
    import locomotion as train_loco  # train/locomotion.py

    from hmg_warp.tasks.locomotion import LocomotionCfg, LocomotionEnv

    dev = device or ("cuda:0" if torch.cuda.is_available() else "cpu")
    env = LocomotionEnv(LocomotionCfg(num_envs=num_envs, device=dev))
    tdev = env.device
    cfg = train_loco.ppo_cfg(save_interval=10**9)
    log = pathlib.Path("/tmp/loco_split_log")
    log.mkdir(exist_ok=True)
    runner = train_loco._Runner(env, cfg, log, dev).runner
    alg = runner.alg
    obs = env.get_observations()
    out: dict = {"device": torch.cuda.get_device_name(tdev) if tdev.type == "cuda" else "cpu",
                 "num_envs": num_envs, "steps_timed": steps}

    with torch.inference_mode():
        actions = alg.act(obs)

        def collect_step():
            nonlocal obs
            a = alg.act(obs)
            obs, rew, dones, extras = env.step(a)
            alg.process_env_step(obs, rew, dones, extras)

        alg.storage.clear()
        out["physics_ms"] = 1e3 * _time(env.sim.step, steps, tdev)
        out["env_step_ms"] = 1e3 * _time(lambda: env.step(actions), steps, tdev)
        out["act_ms"] = 1e3 * _time(lambda: alg.act(obs), steps, tdev)
        alg.storage.clear()
        out["collect_step_ms"] = 1e3 * _time(collect_step, min(steps, cfg["num_steps_per_env"] - 2), tdev)
        alg.storage.clear()
        physics = env.sim.step
        env.sim.step = lambda: None
        try:
            out["env_step_torch_only_ms"] = 1e3 * _time(lambda: env.step(actions), steps, tdev)
            from torch.profiler import ProfilerActivity, profile

            acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if tdev.type == "cuda" else [])
            _sync(tdev)
            with profile(activities=acts) as prof:
                for _ in range(10):
                    env.step(actions)
                _sync(tdev)
            top = [e for e in prof.events() if e.cpu_parent is None and e.name.startswith("aten::")]
            out["env_step_torch_ops"] = sum(e.name not in _VIEWS for e in top) / 10
            if tdev.type == "cuda":
                ka = prof.key_averages()
                dev_us = sum(getattr(e, "self_device_time_total", getattr(e, "self_cuda_time_total", 0)) for e in ka)
                out["env_step_torch_device_ms"] = dev_us / 1e3 / 10
        finally:
            env.sim.step = physics

    # One rsl-rl iteration, as training runs it (collection + PPO update), twice; the second timed.
    runner.learn(1, init_at_random_ep_len=True)
    _sync(tdev)
    t = time.perf_counter()
    runner.current_learning_iteration += 1
    runner.learn(1)
    _sync(tdev)
    it_s = time.perf_counter() - t
    out["iteration_s"] = it_s
    out["env_steps_per_s"] = cfg["num_steps_per_env"] * num_envs / it_s
    n = cfg["num_steps_per_env"]
    out["split_ms_per_iteration"] = {"physics": n * out["physics_ms"],
                                     "env_torch": n * out["env_step_torch_only_ms"],
                                     "act": n * out["act_ms"],
                                     "collect_total": n * out["collect_step_ms"],
                                     "update_and_rest": 1e3 * it_s - n * out["collect_step_ms"]}
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--steps", type=int, default=48)
    p.add_argument("--device", default=None)
    p.add_argument("--out", default=None)
    a = p.parse_args()
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    r = run(a.num_envs, a.steps, a.device)
    print(json.dumps(r, indent=1))
    if a.out:
        pathlib.Path(a.out).write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()
