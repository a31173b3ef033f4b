"""Dataset writers: LeRobot v3 layout read back with pyarrow alone, durable flushes, resume."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from hmg_warp.datasets import HDF5Writer, LeRobotWriter, OutputError, feature_names, read_lerobot
from hmg_warp.demos import load

SRC = "demos/push_button_floating.hdf5"


@pytest.fixture(scope="module")
def demo():
    return load(SRC)[0]


def _short(d, T, shift):
    """A T-step copy of ``d`` with its streams offset by ``shift`` (distinct episodes)."""
    import copy

    e = copy.deepcopy(d)
    for name in ("time", "joint_pos", "joint_vel", "base_pose", "upper_body", "base_command", "hands"):
        setattr(e, name, getattr(e, name)[:T] + (0 if name == "time" else shift))
    e.eef = {k: v[:T] for k, v in e.eef.items()}
    e.objects = {k: v[:T] for k, v in e.objects.items()}
    e.skills = []
    return e


def _writer(root, resume=False):
    return LeRobotWriter(root, "push_button", "floating", ["button_panel"], 50.0, resume=resume)


def test_lerobot_layout_round_trip(tmp_path, demo):
    eps = [_short(demo, 30, 0.0), _short(demo, 20, 1.0), _short(demo, 25, 2.0)]
    w = _writer(tmp_path)
    w.write(eps[:2])
    w.write(eps[2:])
    w.close()
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50.0
    assert info["total_episodes"] == 3 and info["total_frames"] == 75
    names = feature_names("floating", ["button_panel"])
    assert info["features"]["action"]["names"] == names["action"] and info["features"]["action"]["shape"] == [23]
    assert len(names["observation.state"]) == 17 * 2 + 4 + 14
    data = read_lerobot(tmp_path)
    np.testing.assert_array_equal(data["index"], np.arange(75))
    np.testing.assert_array_equal(data["episode_index"], np.repeat([0, 1, 2], [30, 20, 25]))
    np.testing.assert_array_equal(data["frame_index"][30:50], np.arange(20))
    want = np.concatenate([np.c_[e.upper_body, e.base_command, e.hands] for e in eps]).astype(np.float32)
    np.testing.assert_array_equal(data["action"], want)
    np.testing.assert_allclose(data["observation.state"][:30, :17], eps[0].joint_pos, atol=1e-6)
    np.testing.assert_allclose(data["observation.environment_state"][:30], eps[0].objects["button_panel"], atol=1e-6)
    # Episodes metadata points at the rows; stats are those of all rows.
    ep = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-001.parquet").to_pydict()
    assert ep["episode_index"] == [2] and ep["dataset_from_index"] == [50] and ep["dataset_to_index"] == [75]
    stats = json.loads((tmp_path / "meta/stats.json").read_text())
    np.testing.assert_allclose(stats["action"]["mean"], want.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], want.std(0), rtol=1e-4, atol=1e-6)
    assert stats["action"]["count"] == [75]
    # Quantiles as LeRobot keeps them: exact per episode, the dataset's their count-weighted mean.
    per_ep = [np.quantile(want[a:b].astype(np.float64), 0.99, axis=0) for a, b in ((0, 30), (30, 50), (50, 75))]
    np.testing.assert_allclose(stats["action"]["q99"], (30 * per_ep[0] + 20 * per_ep[1] + 25 * per_ep[2]) / 75,
                               rtol=1e-5, atol=1e-6)
    assert set(stats["observation.state"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    np.testing.assert_allclose(ep["stats/action/q01"][0], np.quantile(want[50:75].astype(np.float64), 0.01, axis=0),
                               rtol=1e-6, atol=1e-6)
    tasks = pq.read_table(tmp_path / "meta/tasks.parquet")
    assert tasks.to_pydict() == {"task_index": [0], "task": ["push button"]}
    # LeRobotDataset reads an item's task string from the pandas index of this table.
    assert tasks.schema.pandas_metadata["index_columns"] == ["task"]


def test_lerobot_resume_continues_without_duplicates(tmp_path, demo):
    w = _writer(tmp_path)
    w.write([_short(demo, 10, 0.0), _short(demo, 12, 1.0)], extra={"hmg/batch": [4, 4], "hmg/episode": [7, 2]})
    with pytest.raises(OutputError, match="--resume"):
        _writer(tmp_path)
    # A kill between the data file and its episodes file leaves an orphan; resume drops it.
    orphan = tmp_path / "data/chunk-000/file-001.parquet"
    orphan.write_bytes((tmp_path / "data/chunk-000/file-000.parquet").read_bytes())
    w2 = _writer(tmp_path, resume=True)
    assert (w2.num_episodes, w2.num_frames) == (2, 22) and not orphan.exists()
    # The generator's batch and episodes, so a resumed batch skips what it wrote.
    assert (w2.last_batch(), w2.episodes_of(4), w2.episodes_of(3)) == (4, {2, 7}, set())
    w2.write([_short(demo, 8, 2.0)])
    data = read_lerobot(tmp_path)
    np.testing.assert_array_equal(data["index"], np.arange(30))
    assert sorted(set(data["episode_index"].tolist())) == [0, 1, 2]
    stats = json.loads((tmp_path / "meta/stats.json").read_text())
    np.testing.assert_allclose(stats["action"]["mean"], data["action"].mean(0), rtol=1e-5, atol=1e-6)
    assert stats["action"]["count"] == [30]


def test_lerobot_rejects_another_embodiment_and_unwritable(tmp_path, demo):
    _writer(tmp_path).write([_short(demo, 10, 0.0)])
    with pytest.raises(OutputError, match="names"):
        LeRobotWriter(tmp_path, "push_button", "legged", ["button_panel"], 50.0, resume=True)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="not writable"):
        _writer(blocker / "sub")


def test_hdf5_writer_parts_merge_and_resume(tmp_path, demo):
    w = HDF5Writer(tmp_path, "push_button", "floating", ["button_panel"], 50.0)
    w.write([_short(demo, 10, 0.0)], extra={"hmg/batch": [1], "hmg/episode": [5]})
    w.write([_short(demo, 11, 1.0)], extra={"hmg/batch": [1], "hmg/episode": [0]})
    with pytest.raises(ValueError, match="one generator batch per part"):
        w.write([_short(demo, 9, 0.0)] * 2, extra={"hmg/batch": [1, 2], "hmg/episode": [3, 3]})
    assert not (tmp_path / "demos.hdf5").exists()  # parts are durable; the merge comes at close
    w2 = HDF5Writer(tmp_path, "push_button", "floating", ["button_panel"], 50.0, resume=True)
    assert w2.num_episodes == 2 and w2.frames_of(1) == 21  # a resumed batch's frames, for the Ray merge
    assert (w2.last_batch(), w2.episodes_of(1), w2.episodes_of(0)) == (1, {0, 5}, set())
    w2.write([_short(demo, 12, 2.0)])
    w2.close()
    got = load(tmp_path / "demos.hdf5")
    assert [d.num_samples for d in got] == [10, 11, 12]
    with pytest.raises(OutputError, match="--resume"):
        HDF5Writer(tmp_path, "push_button", "floating", ["button_panel"], 50.0)


def _shard(root, demo, batch, lengths, shift, shard, place=None, files=(2, 1)):
    """A shard's dataset as the generator writes it: batch ``batch``'s episodes in finish order,
    ``files`` episodes a data file, placed in the merged dataset at ``place``."""
    w = LeRobotWriter(root, "push_button", "floating", ["button_panel"], 50.0, config={"shard": shard})
    if place is not None:
        w.place(batch, *place)
    i = 0
    for n in files:
        eps = list(range(i, i + n))
        w.write([_short(demo, lengths[e], shift + e) for e in eps],
                extra={"hmg/batch": [batch] * n, "hmg/episode": eps, "hmg/env": eps, "hmg/source": [0] * n,
                       "hmg/end_step": [10 * (e + 1) for e in eps]})
        i += n
    w.close()
    return w


def test_a_placed_shard_merges_by_links_into_the_same_dataset(tmp_path, demo):
    """Shards whose batches were written where the merge puts them (``place``: the Ray launcher's
    shards once the batches before theirs have ended) are merged by linking their data files:
    the dataset is the one a merge of unplaced shards rewrites, to the bit; a file whose indices
    do not fit (a wrong place), or cut by num_episodes, is rewritten instead."""
    import os

    from hmg_warp.datasets import ShardMerge, merge

    def files(root):
        return sorted((root / "data").rglob("*.parquet"))

    def episodes(root):
        t = pq.read_table(sorted((root / "meta/episodes").rglob("*.parquet"))).to_pydict()
        return {k: v for k, v in t.items() if not k.startswith(("data/", "meta/"))}

    b0, b1 = [12, 9, 14], [11, 8, 10]
    s0 = _shard(tmp_path / "s0", demo, 0, b0, 0.0, "0/2", place=(0, 0))
    _shard(tmp_path / "s1", demo, 1, b1, 5.0, "1/2")
    w1 = _shard(tmp_path / "p1", demo, 1, b1, 5.0, "1/2", place=(3, sum(b0)))
    assert (s0.frames_of(0), w1.frames_of(1), w1.frames_of(0)) == (35, 29, 0)
    # a placed shard's rows carry the merged dataset's indices, its own counts stay its own
    got = read_lerobot(tmp_path / "p1")
    np.testing.assert_array_equal(got["index"], sum(b0) + np.arange(29))
    assert (w1.num_episodes, w1.num_frames) == (3, 29) and sorted(set(got["episode_index"].tolist())) == [3, 4, 5]
    assert merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "rewritten") == 6
    assert merge([tmp_path / "s0", tmp_path / "p1"], tmp_path / "linked") == 6
    want, have = read_lerobot(tmp_path / "rewritten"), read_lerobot(tmp_path / "linked")
    for k in want:
        np.testing.assert_array_equal(want[k], have[k], err_msg=k)
    assert episodes(tmp_path / "linked") == episodes(tmp_path / "rewritten")
    for k in ("stats.json", "info.json"):
        assert (tmp_path / "linked/meta" / k).read_text() == (tmp_path / "rewritten/meta" / k).read_text()
    shard_files = files(tmp_path / "s0") + files(tmp_path / "p1")
    linked = files(tmp_path / "linked")
    assert len(linked) == 4 and all(os.path.samefile(a, b) for a, b in zip(linked, shard_files))
    # unplaced, shard 1's files were rewritten (shard 0's batch 0 starts at 0 either way)
    assert not any(os.path.samefile(a, b) for a in files(tmp_path / "rewritten")[2:] for b in files(tmp_path / "s1"))
    # placed one frame off: its files are rewritten, the dataset the same
    _shard(tmp_path / "off", demo, 1, b1, 5.0, "1/2", place=(3, sum(b0) + 1))
    merge([tmp_path / "s0", tmp_path / "off"], tmp_path / "from_off")
    np.testing.assert_array_equal(read_lerobot(tmp_path / "from_off")["action"], want["action"])
    assert not any(os.path.samefile(a, b) for a in files(tmp_path / "from_off") for b in files(tmp_path / "off"))
    # merged in two steps, the second cut inside shard 1's first file: linked up to the cut
    with ShardMerge([tmp_path / "s0", tmp_path / "p1"], tmp_path / "cut", num_episodes=4) as m:
        m.add(upto=1)
        m.add()
    cut = read_lerobot(tmp_path / "cut")
    for k in want:
        np.testing.assert_array_equal(want[k][:sum(b0) + b1[0]], cut[k], err_msg=k)
    assert [os.path.samefile(a, b) for a, b in zip(files(tmp_path / "cut"), shard_files)] == [True, True, False]
    # a placed shard resumed keeps numbering its batch from where it stopped
    w = LeRobotWriter(tmp_path / "p1", "push_button", "floating", ["button_panel"], 50.0, resume=True)
    w.place(1, 3, sum(b0))
    assert w.frames_of(1) == 29
    w.write([_short(demo, 7, 9.0)], extra={"hmg/batch": [1], "hmg/episode": [3]})
    np.testing.assert_array_equal(read_lerobot(tmp_path / "p1")["index"], sum(b0) + np.arange(36))
    # the shards deleted after the merge: the linked dataset keeps its rows
    import shutil

    for d in ("s0", "p1"):
        shutil.rmtree(tmp_path / d)
    have = read_lerobot(tmp_path / "linked")
    for k in want:
        np.testing.assert_array_equal(want[k], have[k], err_msg=k)


def test_read_episode_gives_back_the_demo_and_renders(tmp_path, demo):
    """A LeRobot episode read back as a Demo: the streams it was written from (float32), the
    static props at their recorded poses; hmg_warp.render draws it from the dataset folder."""
    from hmg_warp.datasets import read_episode
    from hmg_warp.render import render_demo

    w = _writer(tmp_path)
    w.write([_short(demo, 10, 0.0), _short(demo, 40, 0.5)])
    e = read_episode(tmp_path, 1)
    src = _short(demo, 40, 0.5)
    assert (e.task, e.embodiment, e.num_samples) == ("push_button", "floating", 40)
    for name in ("joint_pos", "joint_vel", "base_pose", "upper_body", "base_command", "hands"):
        np.testing.assert_allclose(getattr(e, name), getattr(src, name), rtol=1e-6, atol=1e-5, err_msg=name)
    for k in ("left_hand", "right_hand"):
        np.testing.assert_allclose(e.eef[k], src.eef[k], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(e.objects["button_panel"], src.objects["button_panel"], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(e.time, src.time, atol=1e-6)
    with pytest.raises(IndexError, match="episodes 0..1"):
        read_episode(tmp_path, 2)
    n = render_demo(tmp_path, tmp_path / "ep1.mp4", demo_index=1, width=160, height=96, every=20)
    assert n == 2 and (tmp_path / "ep1.mp4").stat().st_size > 1000
    # The same frames as the HDF5 demo (which keeps the initial layout) it was written from.
    import imageio.v2 as imageio

    from hmg_warp.demos import save

    save(tmp_path / "src.hdf5", [src])
    render_demo(tmp_path / "src.hdf5", tmp_path / "src.mp4", width=160, height=96, every=20)
    a, b = (np.stack([x for x in imageio.get_reader(str(tmp_path / f))]).astype(float) for f in ("ep1.mp4", "src.mp4"))
    assert a.shape == b.shape and np.abs(a - b).mean() < 1.0


def test_robomimic_reads_the_hdf5_output(tmp_path, demo):
    """robomimic's own SequenceDataset (what its train.py builds) on the HDF5 writer's file:
    actions, obs, next_obs and dones where robomimic looks for them."""
    pytest.importorskip("robomimic", reason="the Makefile installs robomimic (no deps) for this test")
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.utils.dataset import SequenceDataset

    eps = [_short(demo, 30, 0.0), _short(demo, 20, 1.0)]
    w = HDF5Writer(tmp_path, "push_button", "floating", ["button_panel"], 50.0)
    w.write(eps)
    w.close()
    path = str(tmp_path / "demos.hdf5")
    keys = ["joint_pos", "base_pose", "left_hand_pose", "button_panel_pose"]
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {"low_dim": keys, "rgb": []}})
    ds = SequenceDataset(hdf5_path=path, obs_keys=keys, dataset_keys=("actions", "rewards", "dones"),
                         load_next_obs=True, frame_stack=1, seq_length=10, pad_frame_stack=True,
                         pad_seq_length=True, get_pad_mask=False, goal_mode=None, hdf5_cache_mode="all",
                         hdf5_use_swmr=True, hdf5_normalize_obs=False, filter_by_attribute=None)
    assert len(ds) == 50
    x = ds[45]  # episode 1, frames 15..19, then padded with the last
    e = eps[1]
    want = np.c_[e.upper_body, e.base_command, e.hands][[15, 16, 17, 18, 19, 19, 19, 19, 19, 19]]
    np.testing.assert_allclose(x["actions"], want, rtol=1e-6)
    np.testing.assert_allclose(x["obs"]["button_panel_pose"][0], e.objects["button_panel"][15], rtol=1e-6)
    np.testing.assert_allclose(x["next_obs"]["joint_pos"][0], e.joint_pos[16], rtol=1e-6)
    assert x["dones"][:4].tolist() == [0, 0, 0, 0] and x["dones"][4] == 1
