"""Scaling out on the CPU: Ray shards with a killed worker, and both trainers under torchrun (gloo)."""

import os
import signal
import subprocess
import sys
import threading
import time
import pathlib

import numpy as np
import pytest

from hmg_warp.generate import GenerateCfg, generate

ROOT = pathlib.Path(__file__).resolve().parents[1]
KW = dict(task="push_button", num_envs=1, episodes_per_env=1, num_demos=4, device="cpu", seed=5, base_samples=32,
          arm_samples=16,
          progress=False)


def _kill_first_shard_after_one_batch(out: pathlib.Path, stop: threading.Event, killed: list):
    """Wait for shard 0's first batch (its stats.json), SIGKILL its worker (shards/starts)."""
    import json

    from hmg_warp.distributed import shard_dir, shard_starts

    while not stop.is_set() and not killed:
        try:
            ended = json.loads((shard_dir(out, 0) / "stats.json").read_text())["next_batch_k"] >= 1
        except (FileNotFoundError, json.JSONDecodeError):
            ended = False
        pids = shard_starts(out).get(0)
        if ended and pids:
            os.kill(pids[-1], signal.SIGKILL)
            killed.append(pids[-1])
        time.sleep(0.2)


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    """The dataset of one process with KW."""
    out = tmp_path_factory.mktemp("one")
    generate(GenerateCfg(out=str(out), **KW))
    return out


def _ray_init(ray):
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {k: v for k, v in os.environ.items() if k.startswith(("HMG_", "WARP_"))}})


def test_ray_shards_with_a_killed_worker_equal_one_process(tmp_path, one_process):
    """2 CPU shards on a local Ray cluster, shard 0's worker killed after its first batch: Ray
    restarts it, it resumes, and the merged dataset is the single-process one (no duplicates)."""
    ray = pytest.importorskip("ray")
    from hmg_warp.datasets import read_lerobot

    _ray_init(ray)
    stop, killed = threading.Event(), []
    killer = threading.Thread(target=_kill_first_shard_after_one_batch, args=(tmp_path / "ray", stop, killed),
                              daemon=True)
    killer.start()
    try:
        rep = generate(GenerateCfg(out=str(tmp_path / "ray"), ray=True, num_shards=2, **KW))["push_button"]
    finally:
        stop.set()
        killer.join(5)
        ray.shutdown()
    assert killed, "the worker of shard 0 was never killed"
    assert rep["restarts"] == {"0": 1}, rep["restarts"]
    # the launcher's time split: the slowest shard's runs (both starts of shard 0) and the merge fit in it
    assert 0.0 < rep["merge_s"] and rep["slowest_shard_s"] + rep["merge_s"] <= rep["wall_s"]
    one, merged = read_lerobot(one_process), read_lerobot(tmp_path / "ray")
    assert rep["written"] == 4 and len(np.unique(merged["episode_index"])) == 4
    for k in ("action", "observation.state", "observation.environment_state", "episode_index", "index"):
        np.testing.assert_array_equal(one[k], merged[k], err_msg=k)
    import pyarrow.parquet as pq

    eps = [pq.read_table(f).to_pydict() for f in sorted((tmp_path / "ray/meta/episodes").rglob("*.parquet"))]
    keys = [(b, e) for t in eps for b, e in zip(t["hmg/batch"], t["hmg/episode"])]
    assert len(keys) == len(set(keys)) == 4


def test_ray_shards_in_turn_merge_while_running(tmp_path, one_process, monkeypatch):
    """Both shards in one Ray task, one after the other, as on a single GPU: the launcher
    merges shard 0's first batch while shard 1 runs, and the dataset is the single-process one."""
    ray = pytest.importorskip("ray")
    import hmg_warp.distributed as dist
    from hmg_warp.datasets import read_lerobot

    monkeypatch.setattr(dist, "shard_slots", lambda n, num_gpus, cpu: [list(range(n))])
    _ray_init(ray)
    try:
        rep = generate(GenerateCfg(out=str(tmp_path / "ray"), ray=True, num_shards=2, **KW))["push_button"]
    finally:
        ray.shutdown()
    assert rep["written"] == 4 and rep["merged_while_running"] > 0, rep
    # where the launcher's time went: disjoint parts of its wall time
    assert min(rep["launch_s"], rep["builds_s"], rep["return_s"]) >= 0, rep
    assert rep["launch_s"] + rep["builds_s"] + rep["slowest_shard_s"] + rep["merge_s"] <= rep["wall_s"], rep
    # one batch of each shard in turn, each taking what the dataset lacks: the batches one process runs
    import json

    assert rep["attempts"] == json.loads((one_process / "stats.json").read_text())["attempts"], rep
    one, merged = read_lerobot(one_process), read_lerobot(tmp_path / "ray")
    for k in ("action", "observation.state", "episode_index", "index"):
        np.testing.assert_array_equal(one[k], merged[k], err_msg=k)
    # each batch ran once the one before it had ended, written where the merge puts it: the
    # merged data files are the shards' own, linked, none rewritten
    from hmg_warp.distributed import shard_dir

    shard_files = [f for i in range(2) for f in (shard_dir(tmp_path / "ray", i) / "data").rglob("*.parquet")]
    out_files = sorted((tmp_path / "ray/data").rglob("*.parquet"))
    assert out_files and all(any(os.path.samefile(f, s) for s in shard_files) for f in out_files)


def test_need_counts_the_ended_batches_of_every_shard(tmp_path):
    """What batch g of a Ray run takes: num_demos less the batches before it, once they have all
    ended; 0 once the ended ones hold num_demos; None (all it yields) while one before it runs."""
    import json

    from hmg_warp.distributed import _need

    roots = [tmp_path / "s0", tmp_path / "s1"]
    for r, ended in zip(roots, ({"0": 3, "2": 2}, {"1": 4})):
        r.mkdir()
        (r / "stats.json").write_text(json.dumps({"batch_written": ended}))
    assert _need(roots, 0, 10) == 10
    assert _need(roots, 2, 10) == 3  # batches 0, 1 ended with 3 + 4
    assert _need(roots, 3, 10) == 1
    assert _need(roots, 4, 9) == 0 and _need(roots, 3, 9) == 0  # 0-2 hold 9
    assert _need(roots, 2, 9) == 0  # batch 2 ended with what it took: it runs no more
    assert _need(roots, 4, 10) is None  # batch 3 (shard 1) has not ended
    assert _need([tmp_path / "none"], 1, 5) is None and _need([tmp_path / "none"], 0, 5) == 5


def test_offset_places_a_batch_once_the_batches_before_it_have_ended(tmp_path):
    """Where batch g starts in the merged dataset: the episodes and frames of batches 0..g-1,
    known once they have all ended (a stats.json without frames, an older run's: not known)."""
    import json

    from hmg_warp.distributed import _offset

    roots = [tmp_path / "s0", tmp_path / "s1", tmp_path / "old"]
    for r, st in zip(roots, ({"batch_written": {"0": 3, "2": 2}, "batch_frames": {"0": 30, "2": 25}},
                             {"batch_written": {"1": 4}, "batch_frames": {"1": 41}},
                             {"batch_written": {"5": 1}})):
        r.mkdir()
        (r / "stats.json").write_text(json.dumps(st))
    assert _offset(roots, 0) == (0, 0) and _offset(roots, 1) == (3, 30)
    assert _offset(roots, 2) == (7, 71) and _offset(roots, 3) == (9, 96)
    assert _offset(roots, 4) is None  # batch 3 has not ended
    assert _offset(roots, 6) is None  # batch 5 ended without its frames


def test_a_slot_stops_once_a_batch_stopped_short_fills_the_dataset(tmp_path, monkeypatch):
    """The body of a GPU's Ray task, in this process: batch 0 (2 episodes) is stopped at
    num_demos=1, shard 1 then needs nothing, and shard 0's next turn runs nothing: the batch
    stopped short stays as it ended (its figures kept), the slot returns."""
    from dataclasses import asdict

    import hmg_warp.distributed as dist

    calls = []

    def counted(cfg, keep=None, budget=None, place=None):
        assert len(calls) < 4, f"the slot keeps running batches: {calls}"
        rep = generate(cfg, keep=keep, budget=budget, place=place)["push_button"]
        calls.append((cfg.shard, rep["attempts"], rep["written"], rep["next_batch_k"], rep["open_batch"]))
        return {"push_button": rep}

    monkeypatch.setattr(dist, "generate", counted)
    cfg = GenerateCfg(out=str(tmp_path / "ray"), **{**KW, "num_envs": 2, "num_demos": 1})
    (tmp_path / "ray" / "shards").mkdir(parents=True)  # the launcher's
    reports = dist._run_slot(asdict(cfg), [0, 1], 2)
    assert [c[0] for c in calls] == ["0/2", "1/2", "0/2"], calls
    assert calls[2][1:] == calls[0][1:] and calls[0][2:4] == (1, 1), calls  # shard 0: one batch, one episode
    assert calls[1][1:4] == (0, 0, 0), calls  # shard 1 ran no batch
    assert reports[0]["push_button"]["written"] == 1


def test_shards_run_in_turn_one_task_per_gpu():
    from hmg_warp.distributed import shard_slots

    assert shard_slots(2, 1, cpu=False) == [[0, 1]]  # one GPU: both shards in one worker, in turn
    assert shard_slots(5, 2, cpu=False) == [[0, 2, 4], [1, 3]]
    assert shard_slots(2, 4, cpu=False) == [[0], [1]]
    assert shard_slots(3, 1, cpu=True) == [[0], [1], [2]]  # the CPU device: side by side


def test_ray_refuses_bad_options(tmp_path):
    with pytest.raises(ValueError, match="--shard"):
        GenerateCfg(ray=True, shard="0/2").validate()
    with pytest.raises(ValueError, match="--num-gpus"):
        GenerateCfg(ray=True, num_gpus=0).validate()


def _torchrun(args, tmp_path, timeout=900):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", *args]
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout + r.stderr


def test_torchrun_trains_both_policies_on_two_cpu_ranks(tmp_path):
    """torchrun --nproc-per-node 2 on the CPU (gloo): one PPO iteration of the leg policy, a few
    DDP steps of the BC policy; rank 0 alone writes checkpoints and the ranks end in step."""
    import torch

    from hmg_warp.datasets import LeRobotWriter
    from hmg_warp.demos import load

    run = tmp_path / "loco"
    out = _torchrun(["train/locomotion.py", "--num-envs", "4", "--max-iterations", "1", "--device", "cpu",
                     "--log-dir", str(run), "--chunk", "1", "--no-export"], tmp_path)
    assert "Synchronizing parameters for rank 1" in out, out[-2000:]
    ckpt = torch.load(run / "model_0.pt", weights_only=False)
    assert ckpt["iter"] == 0 and ckpt["infos"]["env"] is not None
    assert out.count("it     0 |") == 1  # one live line per iteration (rank 0 only)

    data = tmp_path / "ds"
    LeRobotWriter(data, "push_button", "floating", ["button_panel"], 50.0).write(
        load(ROOT / "demos/push_button_floating.hdf5"))
    _torchrun(["train/policy.py", "--data", str(data), "--out", str(tmp_path / "bc"), "--steps", "4",
               "--batch-size", "64", "--width", "64", "--depth", "2", "--horizon", "4", "--device", "cpu",
               "--arch", "mlp"], tmp_path)
    import json

    rep = json.loads((tmp_path / "bc" / "train.json").read_text())
    assert rep["world_size"] == 2 and rep["steps"] == 4
    assert (tmp_path / "bc" / "policy.pt").is_file()
