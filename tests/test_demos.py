"""The demo format: round trip, validation errors that name the field, robomimic import."""

import json

import h5py
import numpy as np
import pytest

from hmg_warp.demos import Demo, DemoFormatError, import_robomimic, load, save


def _demo(T=20, task="box_lift", embodiment="floating"):
    rng = np.random.default_rng(0)
    nj = 17 if embodiment == "floating" else 29
    pose = lambda: np.c_[rng.normal(size=(T, 3)), np.tile([1.0, 0, 0, 0], (T, 1))]  # noqa: E731
    return Demo(task=task, embodiment=embodiment, time=np.arange(T) / 50.0, init_qpos=rng.normal(size=60),
                joint_pos=rng.normal(size=(T, nj)), joint_vel=rng.normal(size=(T, nj)),
                base_pose=rng.normal(size=(T, 4)), eef={"left_hand": pose(), "right_hand": pose()},
                objects={"table": pose(), "box": pose()}, upper_body=rng.normal(size=(T, 17)),
                base_command=rng.normal(size=(T, 4)), hands=rng.uniform(0, 0.045, (T, 2)),
                skills=[{"name": "grasp_left", "eef": "left_hand", "frame": "box", "start": 2, "end": 15},
                        {"name": "grasp_right", "eef": "right_hand", "frame": "box", "start": 2, "end": 15}],
                concurrency=[("grasp_left", "grasp_right")])


def test_round_trip(tmp_path):
    d = _demo()
    save(tmp_path / "d.hdf5", [d, _demo(T=30)])
    a, b = load(tmp_path / "d.hdf5")
    assert a.task == "box_lift" and a.num_samples == 20 and b.num_samples == 30
    np.testing.assert_array_equal(a.upper_body, d.upper_body)
    np.testing.assert_array_equal(a.objects["box"], d.objects["box"])
    assert a.skills == d.skills and a.concurrency == [("grasp_left", "grasp_right")]
    assert not (tmp_path / "d.hdf5.tmp").exists()


def test_errors_name_the_field(tmp_path):
    d = _demo()
    d.hands = d.hands[:, :1]
    with pytest.raises(DemoFormatError, match=r"hands \(actions\[:, 21:23\]\): expected shape"):
        d.validate()
    d = _demo()
    del d.objects["box"]
    with pytest.raises(DemoFormatError, match="obs/box_pose: missing"):
        d.validate()
    d = _demo(task="fly")
    with pytest.raises(DemoFormatError, match="task: unknown task 'fly'"):
        d.validate()
    d = _demo()
    d.skills[0]["end"] = 99
    with pytest.raises(DemoFormatError, match=r"skills\[0\]: segment"):
        d.validate()
    # A file with a field deleted and a truncated file.
    save(tmp_path / "ok.hdf5", [_demo()])
    with h5py.File(tmp_path / "ok.hdf5", "a") as f:
        del f["data/demo_0/obs/base_pose"]
    with pytest.raises(DemoFormatError, match="obs/base_pose: missing"):
        load(tmp_path / "ok.hdf5")
    save(tmp_path / "t.hdf5", [_demo()])
    raw = (tmp_path / "t.hdf5").read_bytes()
    (tmp_path / "t.hdf5").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(DemoFormatError, match="not a readable HDF5 file"):
        load(tmp_path / "t.hdf5")


def test_robomimic_layout(tmp_path):
    """Saved files are laid out as robomimic's datasets (what its SequenceDataset and train.py
    read); version 1 files (the shipped ones) still load, the same as after a re-save."""
    from hmg_warp.demos import action_names, shipped

    d = _demo()
    save(tmp_path / "d.hdf5", [d, _demo(T=30)])
    with h5py.File(tmp_path / "d.hdf5", "r") as f:
        data, g = f["data"], f["data/demo_0"]
        assert data.attrs["version"] == 2 and data.attrs["total"] == 50
        assert json.loads(data.attrs["env_args"])["env_name"] == "box_lift"
        assert list(g["actions"].attrs["names"]) == action_names()
        np.testing.assert_array_equal(g["actions"][()], np.c_[d.upper_body, d.base_command, d.hands])
        keys = {"joint_pos", "joint_vel", "base_pose", "left_hand_pose", "right_hand_pose", "table_pose", "box_pose"}
        assert set(g["obs"]) == set(g["next_obs"]) == keys
        np.testing.assert_array_equal(g["obs/box_pose"][()], d.objects["box"])
        for k in keys:
            np.testing.assert_array_equal(g["next_obs"][k][:-1], g["obs"][k][1:])
            np.testing.assert_array_equal(g["next_obs"][k][-1], g["obs"][k][-1])
        assert g["rewards"][-1] == 1 and g["rewards"][()].sum() == 1 and g["dones"][()].tolist() == [0] * 19 + [1]
    with h5py.File(tmp_path / "d.hdf5", "a") as f:
        del f["data/demo_1/actions"]
        f["data/demo_1/actions"] = np.zeros((30, 22))
    with pytest.raises(DemoFormatError, match=r"demo_1: actions: expected shape \(T, 23\)"):
        load(tmp_path / "d.hdf5")
    src = shipped()["box_lift_floating"]
    with h5py.File(src, "r") as f:
        assert f["data"].attrs["version"] == 1
    (a,) = load(src)
    save(tmp_path / "v2.hdf5", [a])
    (b,) = load(tmp_path / "v2.hdf5")
    assert b.upper_body.flags.c_contiguous and b.hands.flags.c_contiguous  # own arrays, not views of actions
    for name in ("joint_pos", "base_pose", "upper_body", "base_command", "hands", "init_qpos"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
    assert b.objects.keys() == a.objects.keys() and b.skills == a.skills
    np.testing.assert_array_equal(b.eef["right_hand"], a.eef["right_hand"])


def test_robomimic_import(tmp_path):
    d = _demo()
    p = tmp_path / "rm.hdf5"
    with h5py.File(p, "w") as f:
        g = f.create_group("data/demo_0")
        g["obs/joint_pos"], g["obs/joint_vel"], g["obs/base_pose"] = d.joint_pos, d.joint_vel, d.base_pose
        g["obs/left_hand_pose"], g["obs/right_hand_pose"] = d.eef["left_hand"], d.eef["right_hand"]
        g["obs/box_pose"], g["obs/table_pose"] = d.objects["box"], d.objects["table"]
        g["actions_upper_body"], g["actions_base_command"], g["actions_hands"] = d.upper_body, d.base_command, d.hands
        g["states"] = np.tile(d.init_qpos, (d.num_samples, 1))
    (a,) = import_robomimic(p, "box_lift", "floating", objects={"box": "obs/box_pose", "table": "obs/table_pose"})
    np.testing.assert_array_equal(a.joint_pos, d.joint_pos)
    np.testing.assert_array_equal(a.init_qpos, d.init_qpos)
    with pytest.raises(DemoFormatError, match="obs/table_pose: missing"):
        import_robomimic(p, "box_lift", "floating")


SHIPPED = __import__("pathlib").Path(__file__).resolve().parents[1] / "demos"
SHIPPED_FILES = sorted(SHIPPED.glob("*.hdf5"))


def test_demos_are_shipped():
    assert SHIPPED_FILES, "no shipped demos"


@pytest.mark.parametrize("f", SHIPPED_FILES, ids=lambda f: f.stem)
def test_shipped_source_demos_replay_to_success(f):
    """Every shipped demo loads, starts unsolved and succeeds when replayed open-loop (one test
    per file, so that test workers share them)."""
    from hmg_warp.teleop import replay

    for d in load(f):
        assert d.skills, f"{f.name}: no skill segmentation"
        assert replay(d), f"{f.name}: replay does not succeed"


def test_shipped_names_resolve():
    from hmg_warp.demos import resolve, shipped

    names = shipped()
    assert "push_button_floating" in names
    assert resolve("push_button_floating") == names["push_button_floating"]
    with pytest.raises(FileNotFoundError, match="shipped"):
        resolve("nope")


def test_render_writes_an_mp4(tmp_path):
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from hmg_warp.render import render_demo

    f = SHIPPED_FILES[0]
    T = load(f)[0].num_samples
    n = render_demo(f, tmp_path / "x.mp4", width=160, height=96, every=200)
    assert n == -(-T // 200) and (tmp_path / "x.mp4").stat().st_size > 1000


def test_legged_recorder_holds_its_spot_and_replays():
    """The scripted teleoperator on the legged G1: the shipped leg policy walks it through the
    path follower; between walks every step without a base command takes the hold follower's
    command back to the last goal (at the commanded height); the recorded actions replay
    open-loop to the same state (the policy is deterministic). How well the policy tracks is
    issue 3's evaluation, not this test's."""
    from hmg_warp.teleop import Recorder, _walk_to, replayed

    rec = Recorder("push_button", "legged")
    start = rec.base_pose()
    c, s = np.cos(start[2]), np.sin(start[2])
    goal = np.r_[start[:2] + 0.6 * np.array([c, s]), start[2]]
    _walk_to(rec, goal, max_s=3.0)
    assert rec.hold is not None and rec.base_pose()[0] != start[0]
    for _ in range(25):
        pose = rec.base_pose()
        want = np.asarray(rec.hold.command(pose[None].astype(np.float32))[0], np.float64)[0]
        rec.step()
        np.testing.assert_allclose(rec.rows["base_command"][-1], np.r_[want[:3], rec.command[3]], atol=1e-6)
    assert rec.base_pose()[3] > 0.6  # on its feet
    demo = rec.demo([{"name": "walk", "eef": "right_hand", "frame": "button_panel", "start": 0, "end": rec.t}])
    assert demo.joint_pos.shape == (rec.t, 29)
    again = replayed(demo)
    np.testing.assert_allclose(again.base_pose(), rec.base_pose(), atol=1e-4)
