"""A fresh machine's first generator run: how much of it is kernel compiles, and how much of
that threads take off (``wp.load_module(..., max_workers=N)`` compiles modules side by side).

    WARP_CACHE_PATH=/tmp/fresh python bench/cold_start.py --workers 16 --out cold.json

Run it with an empty kernel cache. It first compiles every kernel module of hmg_warp and
mujoco_warp on N threads (``--workers 0`` skips that step). Then it times the warm-up that
bench/ray_overhead.py runs, one batch stopped at its first demo. That batch still compiles what
the first step did not reach, such as kernels built for a model at run time. Nothing else is
timed, so the run doubles as the ``warm`` step of bench/gpu_next.sh.

On this project's CPU machine (2 cores, ``--device cpu --num-envs 2``, empty caches) the
compiles took 75.3 s with 2 threads and 75.1 s serially
(``bench/results/cold_start_cpu_2cores.json``): the threads compiled modules the run never
loads, and the run's own model-specialised kernels still compile one after another.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from _common import command_line, save_json


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="push_button")
    ap.add_argument("--num-envs", type=int, default=4096)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    import importlib
    import pkgutil

    import mujoco_warp
    import warp as wp

    import hmg_warp.kernels
    from hmg_warp.generate import GenerateCfg, generate

    for m in pkgutil.iter_modules(hmg_warp.kernels.__path__):  # the generator imports some only when used
        importlib.import_module(f"hmg_warp.kernels.{m.name}")

    device = wp.get_device(a.device)
    res = {"command": command_line("cold_start.py", a), "device": device.name,
           "cache": wp.config.kernel_cache_dir, "workers": a.workers}
    t0 = time.time()
    if a.workers:
        for pkg in (mujoco_warp, hmg_warp.kernels):
            wp.load_module(pkg, device=device, recursive=True, max_workers=a.workers)
    res["load_modules_s"] = time.time() - t0
    print(f"modules compiled on {a.workers} threads: {res['load_modules_s']:.1f} s", flush=True)
    t0 = time.time()
    with tempfile.TemporaryDirectory() as out:
        generate(GenerateCfg(task=a.task, num_envs=a.num_envs, device=a.device, progress=False, num_demos=1,
                             max_attempts=a.num_envs, out=out))
    res["first_batch_s"] = time.time() - t0
    res["total_s"] = res["load_modules_s"] + res["first_batch_s"]
    print(f"first batch (one demo) {res['first_batch_s']:.1f} s; total {res['total_s']:.1f} s", flush=True)
    if a.out:
        save_json(res, a.out)


if __name__ == "__main__":
    main()
