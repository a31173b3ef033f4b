"""Ray launcher overhead on one GPU: 2 shards through Ray against 1 plain process (issue 10).

    python bench/ray_overhead.py --num-envs 4096 --num-demos 8192 --task push_button [--same-total]

Both runs generate the same dataset (same seed; the Ray run's shards are merged). Each side
first runs a warm-up batch in its own process(es), so kernel compiles are left out. Reports
demos/hour of each and the throughput lost to Ray (target <= 5%) against a plain process with
the shard's envs (``--same-total``: also one with all the shards' envs together); the Ray time
includes the merge, reported apart with the slowest GPU's own run time (its shards in turn) and
the rest (the launcher: Ray's task start, progress, the generator build); the merge done while
the shards ran is reported too.
Needs Ray on the GPU machine (bundle it with ../shared/tools/gpu-bundle: pip extra ``ray``).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import time

# the plain process runs as `python -m hmg_warp.generate` does (its default; Ray's workers get
# one thread from Ray): set before numpy and torch are imported
os.environ.setdefault("OMP_NUM_THREADS", "1")

from _common import command_line, save_json


def _say(msg: str):
    print(msg, flush=True)  # a call stopped by its time limit still shows how far it got


def main():
    import ray

    from hmg_warp.generate import GenerateCfg, generate

    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="push_button")
    ap.add_argument("--num-envs", type=int, default=4096)
    ap.add_argument("--num-demos", type=int, default=8192)
    ap.add_argument("--same-total", action="store_true", help="also a plain run with num_envs * shards envs")
    ap.add_argument("--shards", type=int, default=2)
    ap.add_argument("--device", default=None)
    ap.add_argument("--work", default="/tmp/bench_ray")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    work = pathlib.Path(a.work)
    shutil.rmtree(work, ignore_errors=True)
    kw = dict(task=a.task, num_envs=a.num_envs, device=a.device, progress=False)
    # Plain process: warm-up batch, then the timed run; and once more with as many envs as the
    # Ray shards hold together (the same load on the GPU: two processes time-share it).
    t_start = time.time()
    generate(GenerateCfg(**kw, num_demos=1, max_attempts=a.num_envs, out=str(work / "warm_plain")))
    _say(f"plain warm-up (kernel compiles on a fresh machine) {time.time() - t_start:.1f} s")
    t0 = time.time()
    plain = generate(GenerateCfg(**kw, num_demos=a.num_demos, out=str(work / "plain")))[a.task]
    plain_s = time.time() - t0
    _say(f"plain {plain_s:.1f} s (build {plain.get('build_s', 0):.1f} s)")
    total = dict(kw, num_envs=a.num_envs * a.shards)
    if a.same_total:
        generate(GenerateCfg(**total, num_demos=1, max_attempts=total["num_envs"], out=str(work / "warm_plain_total")))
        t0 = time.time()
        plain_total = generate(GenerateCfg(**total, num_demos=a.num_demos, out=str(work / "plain_total")))[a.task]
        plain_total_s = time.time() - t0
    # Ray: one cluster for both the warm-up and the timed run, so its workers (and their
    # compiled kernels) are warm.
    ray.init(include_dashboard=False, log_to_driver=False)
    try:
        generate(GenerateCfg(**kw, num_demos=a.shards, max_attempts=a.num_envs * a.shards, ray=True,
                             num_shards=a.shards, out=str(work / "warm_ray")))
        _say("Ray warm-up done")
        t0 = time.time()
        rayrep = generate(GenerateCfg(**kw, num_demos=a.num_demos, ray=True, num_shards=a.shards,
                                      out=str(work / "ray")))[a.task]
        ray_s = time.time() - t0
        _say(f"Ray {ray_s:.1f} s")
    finally:
        ray.shutdown()
    plain_rate = plain["written"] / plain_s * 3600
    total_rate = plain_total["written"] / plain_total_s * 3600 if a.same_total else None
    ray_rate = rayrep["written"] / ray_s * 3600
    res = {"command": command_line("ray_overhead.py", a),
           "device": plain["device"], "plain": {"wall_s": plain_s, "written": plain["written"],
                                                "attempts": plain["attempts"], "demos_per_hour": plain_rate,
                                                "dgsr": plain["dgsr"],
                                                "generator_wall_s": plain.get("wall_s"), "build_s": plain.get("build_s")},
           "plain_same_total_envs": {"num_envs": total["num_envs"], "wall_s": plain_total_s,
                                     "written": plain_total["written"], "demos_per_hour": total_rate,
                                     "dgsr": plain_total["dgsr"]} if a.same_total else None,
           "ray": {"wall_s": ray_s, "written": rayrep["written"], "attempts": rayrep["attempts"],
                   "demos_per_hour": ray_rate,
                   "dgsr": rayrep["dgsr"], "shards": a.shards, "restarts": rayrep.get("restarts"),
                   "merge_s": rayrep.get("merge_s"), "merge_overlapped_s": rayrep.get("merge_overlapped_s"),
                   "slowest_shard_s": rayrep.get("slowest_shard_s"),
                   "rest_s": ray_s - rayrep.get("merge_s", 0.0) - rayrep.get("slowest_shard_s", 0.0),
                   # the rest, in part: to the task's start, the builds in it, its return to the driver
                   **{k: rayrep.get(k) for k in ("launch_s", "builds_s", "return_s")}},
           "lost_throughput": 1.0 - ray_rate / plain_rate if plain_rate else None,
           "lost_throughput_vs_same_total_envs": 1.0 - ray_rate / total_rate if total_rate else None,
           "target": "<= 0.05"}
    print(f"plain {plain_rate:,.0f} demos/h ({plain_s:.1f} s), Ray x{a.shards} {ray_rate:,.0f} demos/h "
          f"({ray_s:.1f} s: slowest GPU's shards {rayrep.get('slowest_shard_s', 0):.1f} s, merge "
          f"{rayrep.get('merge_s', 0):.1f} s after them and {rayrep.get('merge_overlapped_s', 0):.1f} s while they ran, "
          f"the rest {res['ray']['rest_s']:.1f} s, of it task start {rayrep.get('launch_s', 0):.1f} s, builds "
          f"{rayrep.get('builds_s', 0):.1f} s, return {rayrep.get('return_s', 0):.1f} s): "
          f"lost {100 * res['lost_throughput']:.1f}% on {plain['device']}")
    if a.same_total:
        print(f"plain at {total['num_envs']} envs {total_rate:,.0f} demos/h ({plain_total_s:.1f} s): Ray lost "
              f"{100 * res['lost_throughput_vs_same_total_envs']:.1f}% against it")
    save_json(res, a.out)


if __name__ == "__main__":
    main()
