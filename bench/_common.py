"""Helpers shared by the benchmarks (run as `python bench/<name>.py`, so this imports as _common)."""

from __future__ import annotations

import time

import numpy as np
import warp as wp

UPPER_BODY = ("waist", "left_arm", "right_arm")


def time_graph(fn, device, reps: int) -> float:
    """Seconds per call of ``fn`` (kernel launches only): compiled and warmed up first, replayed
    as a CUDA graph and timed with events on CUDA devices, plain wall clock on the CPU."""
    fn()
    wp.synchronize_device(device)
    run = fn
    if device.is_cuda:
        with wp.ScopedCapture(device=device) as cap:
            fn()
        graph = cap.graph
        run = lambda: wp.capture_launch(graph)  # noqa: E731
    for _ in range(3):
        run()
    wp.synchronize_device(device)
    if device.is_cuda:
        start, end = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
        wp.record_event(start)
        for _ in range(reps):
            run()
        wp.record_event(end)
        wp.synchronize_device(device)
        return wp.get_event_elapsed_time(start, end) / 1e3 / reps
    t0 = time.perf_counter()
    for _ in range(reps):
        run()
    return (time.perf_counter() - t0) / reps


def kernel_profile(fn, device, top: int = 15) -> dict | None:
    """GPU time of each kernel, memcpy and memset that one call of ``fn`` launches, from Warp's
    CUDA activity timing (events around every launch; launches inside a graph capture are not
    seen, so profile an uncaptured call). ``None`` off CUDA. Returns the totals, the call's wall
    time (its sum against the kernels' says whether the host or the GPU sets the pace) and the
    ``top`` entries by time: [name, ms, count]."""
    if not device.is_cuda:
        return None
    wp.synchronize_device(device)
    try:
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_MEMCPY | wp.TIMING_MEMSET)
    except Exception as e:  # noqa: BLE001 - a profile is extra: the call still runs
        fn()
        return {"error": f"{type(e).__name__}: {e}"}
    t0 = time.perf_counter()
    try:
        fn()
    finally:
        results = wp.timing_end()
    wall = time.perf_counter() - t0
    agg: dict[str, list] = {}
    for r in results:
        a = agg.setdefault(r.name, [0.0, 0])
        a[0] += r.elapsed
        a[1] += 1
    kind = {wp.TIMING_KERNEL: "kernel_ms", wp.TIMING_MEMCPY: "memcpy_ms", wp.TIMING_MEMSET: "memset_ms"}
    out = {"wall_ms": 1e3 * wall, "launches": len(results)}
    for flag, key in kind.items():
        out[key] = float(sum(r.elapsed for r in results if r.filter == flag))
    rows = sorted(agg.items(), key=lambda kv: -kv[1][0])[:top]
    out["top"] = [[name, round(ms, 3), n] for name, (ms, n) in rows]
    return out


def timed(fn, device, profile: dict | None = None, key: str = ""):
    """(fn's result, wall seconds of one call after a warm-up call, host work included); on CUDA
    with ``profile`` the warm-up call's kernel times go to profile[key] (kernel_profile; its
    wall_ms includes the first call's compiles)."""
    if profile is not None and device.is_cuda:
        profile[key] = kernel_profile(fn, device)
    else:
        fn()  # compile + warm up
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    out = fn()
    wp.synchronize_device(device)
    return out, time.perf_counter() - t0


def random_upper_body(robot, n: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stand (n, nq), stand with waist and arms uniform within their limits, their qpos addresses)."""
    stand = np.tile(robot.stand_qpos(), (n, 1))
    lo, hi = robot.joint_limits()
    adr = np.concatenate([robot.group_qpos[g] for g in UPPER_BODY])
    q = stand.copy()
    q[:, adr] = rng.uniform(lo[adr], hi[adr], (n, len(adr)))
    return stand, q, adr


def collision_scene(robot, n: int, device):
    """The collision benches' scene: ``n`` random upper-body configurations (qpos (n, nq)) and one
    world of 64 object spheres, 8 boxes and the floor in front of the robot (seed 0)."""
    from hmg_warp.collision import World

    rng = np.random.default_rng(0)
    _, q, _ = random_upper_body(robot, n, rng)
    world = World.make(1, spheres=(rng.uniform([0.1, -0.5, 0.3], [0.8, 0.5, 1.3], (64, 3)), rng.uniform(0.02, 0.08, 64)),
                       boxes=(rng.uniform([0.3, -0.6, 0.2], [0.9, 0.6, 1.0], (8, 3)), np.tile([1.0, 0, 0, 0], (8, 1)),
                              rng.uniform(0.05, 0.2, (8, 3))),
                       planes=World.floor(), device=device)
    return q, world


def command_line(script: str, args, skip: tuple[str, ...] = ()) -> str:
    """The command that reran a benchmark: ``python bench/<script>`` with its parsed ``args``
    (None left out, lists as space-separated values)."""
    parts = [f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
             for k, v in vars(args).items() if v is not None and k not in skip]
    return " ".join([f"python bench/{script}", *parts])


def save_json(rows: dict, out: str | None, show: bool = False):
    """Write a benchmark's figures to ``out`` (when given); ``show`` also prints them."""
    import json

    if show:
        print(json.dumps(rows, indent=1))
    if out:
        with open(out, "w") as f:
            json.dump(rows, f, indent=2)
