"""Scaling past one GPU: sharded generation on Ray, and the process group of torchrun trainers.

    python -m hmg_warp.generate --ray --num-gpus 8 --task push_button --num-demos 100000 --out data/pb
    python -m hmg_warp.generate --ray --ray-address auto ...        # an existing (multi-node) cluster

Shard ``I`` of ``N`` runs the generator's batches ``I, I+N, ...`` (``generate --shard I/N``)
into ``OUT/shards/shard-I``, each batch only what the merged dataset still lacks (so the shards
run the batches one process runs, but for those still running on other GPUs when it fills);
with more shards than GPUs a GPU runs its shards one batch each in turn, in one worker; a shard
whose worker dies is restarted by Ray and resumes from what it already wrote (no batch is
written twice). The shards are merged into ``OUT`` as they go (batch g once every
batch before it has ended; ``hmg_warp.datasets.ShardMerge``) and the rest at the end: the
dataset one process with the same seed writes. A batch that starts once every batch before it
has ended (on one GPU, each) is written with the merged dataset's indices, so the merge links
its files instead of rewriting them.
``OUT`` must be on a filesystem every node sees. Ray is an optional extra: ``pip install
hmg_warp[ray]``.

Trainers (``train/locomotion.py``, ``train/policy.py``) call :func:`torchrun_rank`, which under
``torchrun --nproc-per-node G`` joins the process group (NCCL on CUDA, gloo on the CPU).
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import time
from dataclasses import asdict, replace

import torch

from hmg_warp.generate import FAILURES, GenerateCfg, _progress, _write_json, generate


def torchrun_rank(device: str | torch.device | None = None) -> tuple[int, int, torch.device]:
    """``(rank, world_size, device)`` of this process. Under torchrun (``WORLD_SIZE`` > 1) it joins
    the process group once: NCCL with ``cuda:LOCAL_RANK`` on CUDA, gloo on the CPU."""
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, dev
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if dev.type == "cuda":
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo", rank=rank, world_size=world)
    return rank, world, dev


def all_ranks_agree(flag: bool, device: torch.device) -> bool:
    """True on every rank when ``flag`` is true on any (a stop decision all ranks take together);
    ``flag`` itself without a process group."""
    if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
    return bool(t.item() > 0)


def _ray():
    try:
        import ray
    except ImportError as e:
        raise ImportError("--ray needs Ray: pip install 'hmg_warp[ray]' (or pip install 'ray>=2.40')") from e
    return ray


def shard_dir(out: pathlib.Path, i: int) -> pathlib.Path:
    return out / "shards" / f"shard-{i:03d}"


def _shard_cfg(cfg: GenerateCfg, i: int, n: int, task: str) -> GenerateCfg:
    # Every start of a shard resumes its folder: a retried worker continues where it died.
    out = shard_dir(pathlib.Path(cfg.out), i)
    if cfg.task == "all":
        cfg, out = replace(cfg, task=task, demo=None), out / task
    return replace(cfg, ray=False, shard=f"{i}/{n}", out=str(out), resume=True, progress=False)


def _need(roots: list[pathlib.Path], g: int, num_demos: int) -> int | None:
    """How many episodes of batch g the merged dataset takes, from every shard's ended batches
    (``batch_written`` in its stats.json; shard ``j``'s folder ``roots[j]``): ``num_demos`` less
    those of the batches before g once all of them have ended, 0 once those that have ended up
    to g (g itself, stopped at what it took) hold ``num_demos``, else None (the whole batch:
    what it yields may be needed)."""
    ended, _ = _ended(roots)
    have = sum(v for k, v in ended.items() if k < g)
    if have + ended.get(g, 0) >= num_demos:
        return 0
    return num_demos - have if all(h in ended for h in range(g)) else None


def _ended(roots: list[pathlib.Path]) -> tuple[dict[int, int], dict[int, int]]:
    """The ended batches of every shard (shard ``j``'s folder ``roots[j]``), from their stats.json:
    {batch: episodes written} and {batch: their frames}."""
    written: dict[int, int] = {}
    frames: dict[int, int] = {}
    for r in roots:
        st = _read_json(r / "stats.json") or {}
        written.update((int(k), int(v)) for k, v in st.get("batch_written", {}).items())
        frames.update((int(k), int(v)) for k, v in st.get("batch_frames", {}).items())
    return written, frames


def _offset(roots: list[pathlib.Path], g: int) -> tuple[int, int] | None:
    """Where batch g starts in the merged dataset, (episodes, frames) of the batches before it,
    once all of them have ended (:func:`_ended`); else None."""
    written, frames = _ended(roots)
    if not all(h in written and h in frames for h in range(g)):
        return None
    return sum(written[h] for h in range(g)), sum(frames[h] for h in range(g))


def _starts(root: pathlib.Path) -> pathlib.Path:
    return root / "shards" / "starts"


def _run_slot(cfg_dict: dict, shards: list[int], n: int) -> dict[int, dict]:
    """Body of one Ray task: shards ``shards`` of ``n`` (:func:`shard_slots`), task by task,
    one batch of each in turn (in batch order, as one process runs them), each task's
    Generator built once for all of them; each batch takes what :func:`_need` says the merged
    dataset lacks, so the shards together run the batches one process would, and where the
    batches before it have all ended it is written with the merged dataset's indices
    (:func:`_offset`), so the merge links its files. Returns {shard: {task: stats}}."""
    from hmg_warp.generate import task_list

    slot_start = time.time()
    cfg = GenerateCfg(**cfg_dict)
    out = pathlib.Path(cfg.out)
    with _starts(out).open("a") as f:  # the launcher counts a shard's restarts here
        f.writelines(f"{i} {os.getpid()}\n" for i in shards)
    reports: dict[int, dict] = {i: {} for i in shards}
    keep: dict = {}
    for task, skipped in task_list(cfg):
        if skipped:
            for i in shards:
                reports[i][task] = {"task": task, "skipped": skipped}
            continue
        roots = [pathlib.Path(_shard_cfg(cfg, j, n, task).out) for j in range(n)]
        live = list(shards)
        while live:
            for i in list(live):
                asked: list = []

                def budget(g: int) -> int | None:  # this call runs one batch, the next of shard i
                    asked.append(0 if asked else _need(roots, g, cfg.num_demos))
                    return asked[-1]

                before = reports[i].get(task, {})
                rep = generate(_shard_cfg(cfg, i, n, task), keep=keep, budget=budget,
                               place=lambda g: _offset(roots, g))[task]
                # the launcher's time split: this shard's builds, over all its calls
                reports[i][task] = {**rep, "slot_start": slot_start, "builds_s": before.get("builds_s", 0.0)
                                    + rep["build_s"]}
                if not asked or asked[0] == 0:  # none needed (or its attempts spent): shard i is done
                    live.remove(i)
    return reports


def shard_slots(n: int, num_gpus: int, cpu: bool) -> list[list[int]]:
    """The shards each Ray task runs in turn: one task per GPU, shard i on GPU i mod num_gpus (a
    GPU runs one process at a time: two time-sharing it lost a third); on the CPU device one task
    per shard, side by side on the cluster's cores."""
    slots = n if cpu else min(n, num_gpus)
    return [list(range(j, n, slots)) for j in range(slots)]


def shard_starts(out: pathlib.Path) -> dict[int, list[int]]:
    """The worker pids each shard of the Ray run in ``out`` started in, in order."""
    starts: dict[int, list[int]] = {}
    with contextlib.suppress(FileNotFoundError):
        for line in _starts(out).read_text().splitlines():
            i, pid = (int(v) for v in line.split())
            starts.setdefault(i, []).append(pid)
    return starts


def _read_json(path: pathlib.Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None


def run_ray(cfg: GenerateCfg) -> dict:
    """Run ``cfg`` as ``cfg.num_shards`` (default ``cfg.num_gpus``) shards on Ray and merge them
    into ``cfg.out``; returns ``{task: stats}`` like :func:`hmg_warp.generate.generate`."""
    from hmg_warp import tasks
    from hmg_warp.datasets import OutputError, ShardMerge

    cfg.validate()
    if cfg.format != "lerobot":
        raise ValueError("--ray: --format hdf5 is not merged across shards; use --format lerobot")
    ray = _ray()
    out = pathlib.Path(cfg.out)
    n = cfg.num_shards or cfg.num_gpus
    if (out / "shards").exists() and not cfg.resume:
        raise OutputError(f"--out {out}: holds shards of an earlier run; pass --resume to continue it or choose "
                          "an empty folder")
    started_here = not ray.is_initialized()
    if started_here:
        local = {"include_dashboard": False} if cfg.ray_address is None else {}
        ray.init(address=cfg.ray_address, log_to_driver=False, **local,
                 runtime_env={"env_vars": {k: v for k, v in os.environ.items()
                                           if k.startswith(("HMG_", "WARP_"))}})
    t0 = time.time()
    stack = contextlib.ExitStack()  # the merges' thread pools
    try:
        slots = shard_slots(n, cfg.num_gpus, cfg.device == "cpu")
        gpus = 0.0 if cfg.device == "cpu" else cfg.num_gpus / len(slots)
        have = ray.cluster_resources().get("GPU", 0)
        if gpus and have < cfg.num_gpus:
            raise ValueError(f"--num-gpus {cfg.num_gpus}: the Ray cluster has {have:g} GPUs; pass a smaller "
                             "--num-gpus or --device cpu")
        # What the shards did comes from their folders: stats.json after each batch, and a line
        # in shards/starts each time a task starts (a restarted one again).
        _starts(out).parent.mkdir(parents=True, exist_ok=True)
        _starts(out).unlink(missing_ok=True)
        # max_calls=0: a GPU worker is kept for the next task (Ray's default for a function
        # declared with GPUs starts a new process, imports and CUDA context included, for each).
        task = ray.remote(max_calls=0)(_run_slot).options(num_gpus=gpus, num_cpus=1, max_retries=cfg.ray_retries)
        pending = [task.remote(asdict(cfg), shards, n) for shards in slots]
        refs = list(pending)
        names = tasks.names() if cfg.task == "all" else [cfg.task]

        def sub(p: pathlib.Path, name: str) -> pathlib.Path:  # a task's folder under p
            return p / name if cfg.task == "all" else p

        for name in names:
            if (sub(out, name) / "meta" / "info.json").exists():  # a resumed run merges again
                import shutil

                for d in ("meta", "data"):
                    shutil.rmtree(sub(out, name) / d, ignore_errors=True)
        # Each task's shards are merged as they go: batch g once every batch before it has ended
        # in its shard (what the run waits for at the end is the rest).
        merges = {name: stack.enter_context(ShardMerge([sub(shard_dir(out, i), name) for i in range(n)], sub(out, name),
                                                       cfg.num_demos)) for name in names}
        merged_s = {name: 0.0 for name in names}
        bar = _progress(cfg, cfg.task, 0, total=cfg.num_demos * len(names))
        shown, restarts = 0, 0
        while pending:
            _, pending = ray.wait(pending, timeout=1.0)
            now = {(i, name): r for name in names for i in range(n)
                   if (r := _read_json(sub(shard_dir(out, i), name) / "stats.json")) is not None}
            for name in names:
                # shard i has ended its batches i + n k for k < next_batch_k
                upto = min(i + n * int(now.get((i, name), {}).get("next_batch_k", 0)) for i in range(n))
                t = time.time()
                merges[name].add(upto)
                merged_s[name] += time.time() - t
            rep = {**_combine(now.values(), cfg, t0), "task": cfg.task}
            done = min(rep["written"], bar.total)
            now_restarts = sum(len(v) - 1 for v in shard_starts(out).values())
            if (done, now_restarts) != (shown, restarts):
                if bar.bar is not None:
                    bar.bar.set_description(f"{cfg.task} x{n} shards"
                                            + (f", {now_restarts} restarted" if now_restarts else ""))
                bar.update(done - shown, rep)
                shown, restarts = done, now_restarts
        shard_reports = {i: r for slot in ray.get(refs) for i, r in slot.items()}  # raises once retries are spent
        t_returned = time.time()
        starts = shard_starts(out)
        bar.close()
        reports = {}
        for name in names:
            t_merge, m = time.time(), merges[name]
            early = m.written
            m.add()
            t_merge = time.time() - t_merge
            if not m.written:
                r0 = shard_reports[0][name]
                reports[name] = r0 if "skipped" in r0 else {"task": name, "skipped": "no shard wrote a dataset"}
                continue
            rep = _combine([r[name] for r in shard_reports.values()], cfg, t0)
            # where the launcher's wall time went: the slowest GPU's own runs (its shards' in
            # turn), the merge after them (merge_overlapped_s: merged while they ran), the rest
            # (Ray's task start, the workers' imports and model builds)
            # (launch_s: to the first task's start; builds_s: the slowest GPU's generator and writer
            # builds; return_s: from its last shard's end to the driver's)
            ran = [shard_reports[i][name] for i in range(n)]
            slowest = max(slots, key=lambda shards: sum(shard_reports[i][name].get("wall_s", 0.0) for i in shards))
            shard_wall = sum(shard_reports[i][name].get("wall_s", 0.0) for i in slowest)
            rep.update(task=name, written=m.written, shards=n, ray_address=cfg.ray_address, merge_s=t_merge,
                       merge_overlapped_s=merged_s[name], merged_while_running=early, slowest_shard_s=shard_wall,
                       launch_s=min(r.get("slot_start", t0) for r in ran) - t0,
                       builds_s=sum(shard_reports[i][name].get("builds_s", 0.0) for i in slowest),
                       return_s=t_returned - max(r.get("at", t_returned) for r in ran),
                       restarts={str(i): len(p) - 1 for i, p in sorted(starts.items()) if len(p) > 1},
                       demos_per_hour=m.written / rep["wall_s"] * 3600 if rep["wall_s"] > 0 else 0.0)
            _write_json(sub(out, name) / "stats.json", rep)
            reports[name] = rep
    finally:
        stack.close()
        if started_here:
            ray.shutdown()
    if cfg.task == "all":
        _write_json(out / "stats_all.json", reports)
    return reports


def _combine(reps, cfg: GenerateCfg, t0: float) -> dict:
    """Shard stats summed into one run's (wall time: the launcher's)."""
    reps = [r for r in reps if "skipped" not in r]
    wall = time.time() - t0
    att = sum(r["attempts"] for r in reps)
    suc = sum(r["successes"] for r in reps)
    written = sum(r["written"] for r in reps)
    split: dict[str, float] = {}
    for r in reps:
        for k, v in r["time_split_s"].items():
            split[k] = split.get(k, 0.0) + v
    return {"attempts": att, "successes": suc, "written": written, "dgsr": suc / att if att else 0.0,
            "failures": {f: sum(r["failures"].get(f, 0) for r in reps) for f in FAILURES}, "wall_s": wall,
            "demos_per_hour": written / wall * 3600 if wall > 0 else 0.0, "time_split_s": split,
            "device": sorted({r["device"] for r in reps}), "embodiment": cfg.embodiment, "method": cfg.method,
            "num_envs": cfg.num_envs, "cfg": json.loads(json.dumps(asdict(cfg)))}
