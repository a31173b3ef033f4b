"""Ray launcher overhead on one GPU: 2 shards through Ray against 1 plain process (issue 10).

    python bench/ray_overhead.py --num-envs 2048 --num-demos 4096 --task push_button

Both runs generate the same dataset (same seed; the Ray run's shards are merged). Each side
first runs a warm-up batch in its own process(es), so kernel compiles are left out. Reports
demos/hour of each and the throughput lost to Ray (target <= 5%), with the merge time apart.
Needs Ray on the GPU machine (bundle it with ../shared/tools/gpu-bundle: pip extra ``ray``).
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import time

from _common import save_json


def main():
    import ray

    from hmg_warp.generate import GenerateCfg, generate

    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="push_button")
    ap.add_argument("--num-envs", type=int, default=2048)
    ap.add_argument("--num-demos", type=int, default=4096)
    ap.add_argument("--shards", type=int, default=2)
    ap.add_argument("--device", default=None)
    ap.add_argument("--work", default="/tmp/bench_ray")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    work = pathlib.Path(a.work)
    shutil.rmtree(work, ignore_errors=True)
    kw = dict(task=a.task, num_envs=a.num_envs, device=a.device, progress=False)
    # Plain process: warm-up batch, then the timed run.
    generate(GenerateCfg(**kw, num_demos=1, max_attempts=a.num_envs, out=str(work / "warm_plain")))
    t0 = time.time()
    plain = generate(GenerateCfg(**kw, num_demos=a.num_demos, out=str(work / "plain")))[a.task]
    plain_s = time.time() - t0
    # Ray: one cluster for both the warm-up and the timed run, so its workers (and their
    # compiled kernels) are warm.
    ray.init(include_dashboard=False, log_to_driver=False)
    try:
        generate(GenerateCfg(**kw, num_demos=a.shards, max_attempts=a.num_envs * a.shards, ray=True,
                             num_shards=a.shards, out=str(work / "warm_ray")))
        t0 = time.time()
        rayrep = generate(GenerateCfg(**kw, num_demos=a.num_demos, ray=True, num_shards=a.shards,
                                      out=str(work / "ray")))[a.task]
        ray_s = time.time() - t0
    finally:
        ray.shutdown()
    plain_rate = plain["written"] / plain_s * 3600
    ray_rate = rayrep["written"] / ray_s * 3600
    res = {"command": "python bench/ray_overhead.py " + " ".join(f"--{k.replace('_', '-')} {v}"
                                                                 for k, v in vars(a).items() if v is not None),
           "device": plain["device"], "plain": {"wall_s": plain_s, "written": plain["written"],
                                                "demos_per_hour": plain_rate, "dgsr": plain["dgsr"]},
           "ray": {"wall_s": ray_s, "written": rayrep["written"], "demos_per_hour": ray_rate,
                   "dgsr": rayrep["dgsr"], "shards": a.shards, "restarts": rayrep.get("restarts")},
           "lost_throughput": 1.0 - ray_rate / plain_rate if plain_rate else None, "target": "<= 0.05"}
    print(f"plain {plain_rate:,.0f} demos/h ({plain_s:.1f} s), Ray x{a.shards} {ray_rate:,.0f} demos/h "
          f"({ray_s:.1f} s incl. merge): lost {100 * res['lost_throughput']:.1f}% on {plain['device']}")
    save_json(res, a.out)


if __name__ == "__main__":
    main()
