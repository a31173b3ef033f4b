"""Generator throughput and DGSR on the GPU: HMG and DexMimicGen+ side by side per task.

    python bench/generate.py --num-envs 4096 --num-demos 4096 --tasks push_button push_shelf_forward

For each task (those with a shipped source demo by default) and method it runs
``hmg_warp.generate`` into a fresh folder under --work and records the run's stats.json
(attempts, successes, DGSR, failure histogram, demos/hour, time split, GPU utilisation).
The first batch of a process compiles kernels; ``--warmup`` runs one small batch first so the
timed runs measure steady state (compile time is reported separately).
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import time

from _common import command_line, save_json


def main():
    import hmg_warp.tasks as tasks
    from hmg_warp.demos import shipped
    from hmg_warp.generate import GenerateCfg, generate

    ap = argparse.ArgumentParser()
    ap.add_argument("--num-envs", type=int, default=4096)
    ap.add_argument("--num-demos", type=int, default=4096)
    ap.add_argument("--episodes-per-env", type=int, default=GenerateCfg.episodes_per_env,
                    help="episodes each env runs per batch (1: every env waits for the batch's slowest)")
    ap.add_argument("--max-attempts", type=int, default=None,
                    help="per run; default one batch or 2 x --num-demos, whichever is more (a baseline at 0%% stops)")
    ap.add_argument("--tasks", nargs="*", default=None)
    ap.add_argument("--methods", nargs="*", default=["hmg", "dexmimicgen_plus"])
    ap.add_argument("--device", default=None)
    ap.add_argument("--embodiment", default="floating", choices=["floating", "legged"])
    ap.add_argument("--leg-policy", default=None, help="legged: an exported policy.pt (default: the shipped one)")
    ap.add_argument("--work", default="/tmp/bench_generate")
    ap.add_argument("--warmup", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--base-route", nargs="*", type=int, default=[1],
                    help="GenerateCfg.base_route per run, 1 and/or 0 (0: base paths sampled around the straight line)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    if a.max_attempts is None:
        a.max_attempts = max(a.episodes_per_env * a.num_envs, 2 * a.num_demos)
    have = [t for t in tasks.names() if f"{t}_floating" in shipped()]
    todo = a.tasks or have
    work = pathlib.Path(a.work)
    shutil.rmtree(work, ignore_errors=True)
    res = {"command": command_line("generate.py", a), "runs": {}}
    runs = [(t, m, r) for t in todo for m in a.methods for r in (a.base_route if m == "hmg" else [1])]
    warmed = set()
    for t, m, route in runs:
        key = f"{t}/{m}" + ("" if route else "/no_route")
        if a.warmup and (t, m) not in warmed:
            warmed.add((t, m))
            t0 = time.time()
            generate(GenerateCfg(task=t, num_envs=a.num_envs, num_demos=1, max_attempts=a.num_envs,
                                 episodes_per_env=1, device=a.device, method=m, out=str(work / f"warm_{t}_{m}"),
                                 embodiment=a.embodiment, leg_policy=a.leg_policy,
                                 progress=False))
            res.setdefault("warmup_s", {})[key] = time.time() - t0
        rep = generate(GenerateCfg(task=t, num_envs=a.num_envs, num_demos=a.num_demos,
                                   episodes_per_env=a.episodes_per_env, max_attempts=a.max_attempts,
                                   device=a.device, method=m, embodiment=a.embodiment, base_route=bool(route),
                                   leg_policy=a.leg_policy, out=str(work / key.replace("/", "_")),
                                   progress=False))[t]
        res["runs"][key] = rep
        print(f"{key:38s} DGSR {100 * rep['dgsr']:5.1f}% ({rep['successes']}/{rep['attempts']}) "
              f"{rep['demos_per_hour']:10.0f} demos/h  GPU {rep.get('gpu_util_mean')}  "
              f"split {({k: round(v, 1) for k, v in rep['time_split_s'].items()})}  "
              f"failures {({k: v for k, v in rep['failures'].items() if v})}", flush=True)
        save_json(res, a.out)  # after every run: a call cut short keeps the runs it finished


if __name__ == "__main__":
    main()
