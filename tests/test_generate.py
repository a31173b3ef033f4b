"""The generator: pose transforms against MuJoCo, and a small generation run on the CPU."""

import json
import sys

import mujoco
import numpy as np
import pytest
import torch

from hmg_warp.generate import GenerateCfg, generate
from hmg_warp.poses import compose_poses, invert_poses, mats_to_quat, transform_poses


def _pose_mat(p):
    T = np.eye(4)
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, p[3:] / np.linalg.norm(p[3:]))
    T[:3, :3], T[:3, 3] = m.reshape(3, 3), p[:3]
    return T


def test_transform_poses_matches_matrices():
    rng = np.random.default_rng(0)
    s, s0, a = (np.c_[rng.normal(size=(5, 3)), rng.normal(size=(5, 4))] for _ in range(3))
    for x in (s, s0, a):
        x[:, 3:] /= np.linalg.norm(x[:, 3:], axis=1, keepdims=True)
    out = transform_poses(*(torch.as_tensor(x, dtype=torch.float64) for x in (s, s0, a))).numpy()
    for i in range(5):
        T = _pose_mat(s[i]) @ np.linalg.inv(_pose_mat(s0[i])) @ _pose_mat(a[i])
        np.testing.assert_allclose(_pose_mat(out[i]), T, atol=1e-9)


def test_compose_and_invert_poses_match_matrices():
    rng = np.random.default_rng(2)
    a, b = (np.c_[rng.normal(size=(5, 3)), rng.normal(size=(5, 4))] for _ in range(2))
    for x in (a, b):
        x[:, 3:] /= np.linalg.norm(x[:, 3:], axis=1, keepdims=True)
    at, bt = (torch.as_tensor(x, dtype=torch.float64) for x in (a, b))
    ab, inv = compose_poses(at, bt).numpy(), invert_poses(at).numpy()
    seq = compose_poses(at[:, None].expand(5, 3, 7), bt).numpy()  # (N, T, 7) with one b per row
    for i in range(5):
        np.testing.assert_allclose(_pose_mat(ab[i]), _pose_mat(a[i]) @ _pose_mat(b[i]), atol=1e-9)
        np.testing.assert_allclose(_pose_mat(inv[i]), np.linalg.inv(_pose_mat(a[i])), atol=1e-9)
        for t in range(3):
            np.testing.assert_allclose(seq[i, t], ab[i], atol=1e-12)


def test_mats_to_quat_matches_mujoco():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(64, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    mats = np.stack([np.array([mujoco.mju_quat2Mat(m := np.zeros(9), qq), m][1]) for qq in q])
    got = mats_to_quat(mats)
    np.testing.assert_allclose(np.abs((got * q).sum(1)), 1.0, atol=1e-9)  # same rotation (q ~ -q)


def test_generate_push_button_on_cpu(tmp_path):
    """A floating push_button run on the CPU: LeRobot output, stats.json, and every written
    episode re-checked from the file: its recorded actions, replayed from its recorded initial
    state, press the button."""
    from hmg_warp.datasets import read_lerobot
    from hmg_warp.demos import load
    from hmg_warp.teleop import replay

    out = tmp_path / "gen"
    cfg = GenerateCfg(task="push_button", num_envs=2, num_demos=1, device="cpu", out=str(out), base_samples=32,
                      arm_samples=16, seed=1, motion_noise=0.0, format="hdf5", progress=False, episodes_per_env=1)
    rep = generate(cfg)["push_button"]
    # The batch stops at its first success (the other env's episode, unfinished, is no attempt).
    assert rep["written"] == 1 and rep["successes"] >= 1 and rep["attempts"] in (1, 2), rep
    assert sum(rep["failures"].values()) == rep["attempts"] - rep["successes"]
    assert set(rep["time_split_s"]) >= {"physics", "ik", "planning", "bookkeeping", "writing"}
    stats = json.loads((out / "stats.json").read_text())
    assert stats["written"] == 1 and stats["dgsr"] == rep["dgsr"]
    demos = load(out / "demos.hdf5")
    assert len(demos) == 1 and demos[0].task == "push_button" and demos[0].skills
    src = load("demos/push_button_floating.hdf5")[0]
    # A new layout: the panel is not where the source had it.
    assert np.abs(demos[0].objects["button_panel"][0, :2] - src.objects["button_panel"][0, :2]).max() > 1e-3
    assert replay(demos[0])

    # Resume to two demos, LeRobot format this time in a fresh folder. The first run stops its
    # batch at the first success; the resumed one runs that batch again to the new count,
    # skipping what it wrote, and its figures are counted once.
    out2 = tmp_path / "gen2"
    cfg2 = GenerateCfg(**{**cfg.__dict__, "out": str(out2), "format": "lerobot", "num_demos": 1, "seed": 2})
    rep1 = generate(cfg2)["push_button"]
    cfg2.num_demos, cfg2.resume = 2, True
    rep2 = generate(cfg2)["push_button"]
    assert rep2["written"] == 2, rep2
    import pyarrow.parquet as pq

    eps = [pq.read_table(f).to_pydict() for f in sorted((out2 / "meta/episodes").rglob("*.parquet"))]
    batches = [b for t in eps for b in t["hmg/batch"]]
    if rep1["open_batch"] and batches == [0, 0]:  # both of batch 0's episodes succeeded
        assert (rep2["attempts"], rep2["successes"], rep2["open_batch"]) == (2, 2, None), rep2
    # Resumed at the same count, the run is complete: no batch runs again, its figures stay.
    rep3 = generate(cfg2)["push_button"]
    keys = ("written", "attempts", "successes", "next_batch_k", "open_batch", "batch_written")
    assert {k: rep3[k] for k in keys} == {k: rep2[k] for k in keys}, (rep2, rep3)
    data = read_lerobot(out2)
    np.testing.assert_array_equal(data["index"], np.arange(len(data["index"])))
    assert sorted(set(data["episode_index"].tolist())) == [0, 1]
    # Two different episodes (the resumed run drew new layouts).
    env0 = data["observation.environment_state"][data["episode_index"] == 0][0]
    env1 = data["observation.environment_state"][data["episode_index"] == 1][0]
    assert np.abs(env0 - env1).max() > 1e-4


@pytest.mark.parametrize("task, obj, envs", [("drill_lift", "drill", 2), ("box_lift", "box", 4),
                                             ("box_lift_floor", "box", 2)])
def test_generate_grasps_and_lifts(task, obj, envs, tmp_path):
    """drill_lift from its source demo (raise the open hand, walk, grasp the handle, lift): the
    generator takes the source's walking posture before it walks, plans around the table from
    there, leans with the waist to reach. box_lift (the issue's floating-base run, 4 envs): both
    palms squeeze the box where the source commanded them (inside its faces) and lift it.
    box_lift_floor: crouched, the robot squeezes the crate and stands up with it (the IK
    tracks from where the rising pelvis is). The written episode replays to a lift."""
    from hmg_warp.demos import load
    from hmg_warp.teleop import replay

    out = tmp_path / task
    rep = generate(GenerateCfg(task=task, num_envs=envs, episodes_per_env=1, num_demos=1, max_attempts=envs, device="cpu",
                               out=str(out), format="hdf5", progress=False))[task]
    assert rep["written"] == 1, rep
    demo = load(out / "demos.hdf5")[0]
    assert demo.objects[obj][-1, 2] - demo.objects[obj][0, 2] > 0.15
    assert replay(demo)


def test_generate_carries_a_box_in_both_hands_to_the_shelf(tmp_path):
    """box_table_to_shelf: two layers (both picks, then both places); the box squeezed between
    the palms rides on one hand for the place layer's plans and collides with neither, the hands
    release it on the board. The written episode replays to the box in the shelf."""
    from hmg_warp.demos import load
    from hmg_warp.teleop import replay

    out = tmp_path / "shelf"
    rep = generate(GenerateCfg(task="box_table_to_shelf", num_envs=2, episodes_per_env=1, num_demos=1, max_attempts=2,
                               device="cpu",
                               out=str(out), format="hdf5", progress=False))["box_table_to_shelf"]
    assert rep["written"] == 1, rep
    demo = load(out / "demos.hdf5")[0]
    assert [s["name"] for s in demo.skills][:2] == ["pick_left", "pick_right"]
    assert replay(demo)


def test_a_held_drill_rides_on_the_hand_and_leaves_the_world():
    """drill_pnp's place layer: the right hand's last skill grasped the drill; where that hand
    is closed (env 0) the drill's spheres ride on the hand and the drill leaves that env's world,
    where it is open (env 1) nothing changes. Checked with the collision query: in env 0 the
    held spheres overlap the drill's own boxes and clear the world without it."""
    from hmg_warp.generate import Generator

    g = Generator(GenerateCfg(task="drill_pnp", num_envs=2, device="cpu", progress=False))
    env = g.env
    g._reset(np.random.default_rng(0))
    hand = torch.as_tensor(env.sim.d.site_xpos.numpy()[:, env.robot.site_id("right_hand")])
    a = env._free_adr("drill")
    env.qpos[:, a:a + 3] = hand + torch.tensor([0.0, 0.0, -0.11])  # the handle in the palm
    env.sim.kinematics()
    q = env.qpos[:, : env.robot.nq].numpy()
    rows = np.arange(2, dtype=np.int32)
    before = g.col.query(q, g._world(), row_env=rows).min_world
    carried = {}
    g._hold(rows, {"right_hand": "drill", "left_hand": "table2"}, torch.tensor([[0.02, 0.0], [0.02, 0.045]]), carried)
    assert list(carried) == ["drill"] and carried["drill"].tolist() == [True, False]
    held = g.col.query(q, g._world(), row_env=rows).min_world
    free = g.col.query(q, g._world(carried), row_env=rows).min_world
    assert held[0] < -0.01 and held[1] == pytest.approx(before[1], abs=1e-6)
    assert free[0] > held[0] + 0.01
    g._hold(rows, {}, torch.zeros(2, 2), carried)  # nothing carried: the spheres come off again
    assert carried["drill"].tolist() == [False, False]
    np.testing.assert_allclose(g.col.query(q, g._world(), row_env=rows).min_world, before, atol=1e-6)


def test_a_held_drill_goes_where_the_source_put_its_own():
    """drill_pnp's place targets where the hand holds the drill 20 degrees off the source's
    grasp (env 0): the drill pose they imply (target x this env's grasp) is the source drill's
    path; where the hand is open (env 1) the targets are the source hand path, unchanged."""
    from scipy.spatial.transform import Rotation

    from hmg_warp.generate import Generator

    g = Generator(GenerateCfg(task="drill_pnp", num_envs=2, device="cpu", progress=False))
    env, S = g.env, g.sources
    g._reset(np.random.default_rng(0))
    hand = torch.as_tensor(env.sim.d.site_xpos.numpy()[:, env.robot.site_id("right_hand")])
    a = env._free_adr("drill")
    env.qpos[:, a:a + 3] = hand + torch.tensor([0.0, 0.0, -0.11])
    tilt = Rotation.from_euler("y", 20, degrees=True).as_quat()[[3, 0, 1, 2]]
    env.qpos[:, a + 3:a + 7] = torch.as_tensor(tilt, dtype=env.qpos.dtype)
    env.sim.kinematics()
    pick = np.zeros(2, np.int64)
    start, end = S.layer_span(["place"], pick)
    src = torch.as_tensor(S.segment(S.eef["right_hand"], pick, start, end, int((end - start).max())),
                          dtype=torch.float32)
    out = g._regrasp(src, np.arange(2), "right_hand", "drill", torch.tensor([True, False]), pick, start)
    h_now = g.obs.eef()[:, 1]
    g_now = compose_poses(invert_poses(h_now), torch.cat([env.object_pos("drill"), env.object_quat("drill")], 1))
    f32 = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
    g_src = compose_poses(invert_poses(f32(S.eef["right_hand"][pick, start])), f32(S.objects["drill"][pick, start]))
    implied, wanted = compose_poses(out, g_now), compose_poses(src, g_src)  # (2, L, 7): drill poses
    implied, wanted = implied.numpy(), wanted.numpy()
    np.testing.assert_allclose(implied[0, :, :3], wanted[0, :, :3], atol=1e-4)
    np.testing.assert_allclose(np.abs((implied[0, :, 3:] * wanted[0, :, 3:]).sum(-1)), 1.0, atol=1e-5)
    np.testing.assert_allclose(implied[0, 0], S.objects["drill"][0, start[0]], atol=1e-4)
    assert torch.equal(out[1], src[1])
    assert (out[0, :, :3] - src[0, :, :3]).norm(dim=-1).max() > 0.01  # the tilt moved the hand


def test_commanded_hand_poses_are_the_fk_of_the_commanded_joints():
    """The source's commanded hand poses (from its upper-body joint targets) against plain
    MuJoCo FK of those targets at the recorded base; during box_lift's squeeze they sit inside
    the box's side faces, where the achieved palms could not go."""
    from hmg_warp.demos import load
    from hmg_warp.generate import _Sources
    from hmg_warp.observe import StateReader
    from hmg_warp.poses import quat_rotate_inv
    from hmg_warp.robot import G1
    import hmg_warp.tasks as tasks

    d = load("demos/box_lift_floating.hdf5")[0]
    robot = G1("floating")
    env = tasks.make("box_lift", 1, "cpu", "floating", robot=robot)
    qadr = StateReader(env).upper_qadr
    cmd = _Sources([("box_lift", d)]).commanded_eef(robot, qadr, "cpu")
    m = robot.model
    data = mujoco.MjData(m)
    frames = np.linspace(0, d.num_samples - 1, 12).astype(int)
    errs = []
    for t in frames:
        q = robot.stand_qpos().copy()
        q[qadr] = d.upper_body[t]
        for name, v in zip(("base_x", "base_y", "base_yaw", "base_z"), d.base_pose[t]):
            q[m.joint(name).qposadr[0]] = v
        data.qpos[:] = q
        mujoco.mj_kinematics(m, data)
        for e in ("left_hand", "right_hand"):
            want = np.r_[data.site(e).xpos, mats_to_quat(data.site(e).xmat.reshape(1, 9))[0]]
            got = cmd[e][0, t]
            errs.append((np.linalg.norm(got[:3] - want[:3]), 1 - abs(float(np.dot(got[3:], want[3:])))))
    # (the recorded hand poses lag the recorded joints and base by one 5 ms physics step, in
    # which the walking base moves 2 mm: MuJoCo's positions come from the step's start)
    pos_err, rot_err = np.max(errs, 0)
    assert pos_err < 3e-3 and rot_err < 1e-5
    sk = d.skills[0]
    t = (sk["start"] + sk["end"]) // 2  # mid squeeze
    box = torch.as_tensor(d.objects["box"][t:t + 1], dtype=torch.float32)
    local = lambda p: quat_rotate_inv(box[:, 3:], torch.as_tensor(p[None, :3], dtype=torch.float32) - box[:, :3])[0]  # noqa: E731
    for e in ("left_hand", "right_hand"):
        assert abs(float(local(cmd[e][0, t])[1])) < abs(float(local(d.eef[e][t])[1])) - 0.03


def test_dexmimicgen_plus_baseline_runs(tmp_path):
    rep = generate(GenerateCfg(task="push_button", num_envs=2, episodes_per_env=1, num_demos=2, max_attempts=2,
                               device="cpu", out=str(tmp_path / "b"), method="dexmimicgen_plus",
                               progress=False))["push_button"]
    assert rep["attempts"] == 2 and rep["method"] == "dexmimicgen_plus"
    assert rep["failures"]["base_plan_failed"] == 0 and rep["failures"]["arm_plan_failed"] == 0  # it plans nothing


def test_legged_runs_use_the_floating_source_demo():
    """A demo gives the generator hand, object and base paths, which fit both embodiments: a
    legged run without a legged demo takes the floating one, and its own where one is shipped."""
    from hmg_warp.generate import source_demo

    assert source_demo("box_lift_floor", "legged").name == "box_lift_floor_floating.hdf5"
    assert source_demo("push_button", "legged").name == "push_button_legged.hdf5"


@pytest.mark.parametrize("args, match", [
    (["--task", "juggle"], "unknown"),
    (["--num-envs", "0"], "--num-envs 0"),
    (["--episodes-per-env", "0"], "--episodes-per-env 0"),
    (["--plan-wait-s=-1"], "--plan-wait-s -1"),
    (["--flush-s=-1"], "--flush-s -1"),
    (["--base-step-m", "0"], "--base-step-m 0"),
    (["--embodiment", "legged", "--leg-policy", "/no/policy.pt"], "--leg-policy"),
])
def test_cli_bad_input_exits_nonzero(args, match, capsys):
    from hmg_warp.generate import main

    with pytest.raises(SystemExit) as e:
        main(args + ["--device", "cpu"])
    assert e.value.code == 2
    assert match in capsys.readouterr().err


def test_cli_task_without_a_source_demo_names_the_fix(monkeypatch, capsys):
    import hmg_warp.generate as gen

    ship = {k: v for k, v in gen.shipped().items() if k != "drill_lift_floating"}
    monkeypatch.setattr(gen, "shipped", lambda: ship)  # every task has a shipped demo now
    with pytest.raises(SystemExit) as e:
        gen.main(["--task", "drill_lift", "--device", "cpu"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "no shipped floating source demo" in err and "--demo FILE" in err


def test_cli_unwritable_out_and_corrupt_demo(tmp_path, capsys):
    from hmg_warp.generate import main

    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SystemExit) as e:
        main(["--out", str(blocker / "sub"), "--device", "cpu", "--num-envs", "1"])
    assert e.value.code == 2 and "not writable" in capsys.readouterr().err
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(open("demos/push_button_floating.hdf5", "rb").read()[:4096])
    with pytest.raises(SystemExit) as e:
        main(["--demo", str(bad), "--device", "cpu", "--num-envs", "1"])
    assert e.value.code == 2 and "truncated" in capsys.readouterr().err


def test_stream_feeds_a_trainer_on_the_device():
    """stream() hands successful episodes to torch on the generator's device as their envs
    finish (min_episodes=1: in the step they end, each cut to its own length); the example
    trainer learns from them."""
    import importlib.util

    from hmg_warp.generate import stream

    got = list(stream(GenerateCfg(task="push_button", num_envs=2, episodes_per_env=1, device="cpu", seed=1,
                                  base_samples=32, arm_samples=16, progress=False), num_batches=1, min_episodes=1))
    assert got and all(len(e["action"]) >= 1 for e in got) and sum(len(e["action"]) for e in got) <= 2
    ep = got[0]
    n, T = ep["action"].shape[:2]
    assert ep["action"].shape[2] == 23 and ep["observation.state"].shape == (n, T, 17 * 2 + 4 + 14)
    assert (ep["episode_length"] == T).all()  # the episodes of one yield ended in one step
    assert ep["action"].device.type == "cpu" and torch.isfinite(ep["observation.state"]).all()
    spec = importlib.util.spec_from_file_location("stream_bc", "train/stream_bc.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["stream_bc"] = mod
    spec.loader.exec_module(mod)
    net = mod.train([ep], mod.Args(epochs_per_batch=200, minibatch=512))
    x = torch.cat([ep["observation.state"], ep["observation.environment_state"]], -1).flatten(0, 1)
    assert net(((x - x.mean(0)) / x.std(0).clamp(min=1e-3)).float()).shape == (len(x), 23)


def test_shards_merge_into_the_single_process_dataset(tmp_path):
    """Two shards (batches 0 and 1, run in turn on one Generator as a Ray worker runs a GPU's
    shards) merged give exactly what one process with the same seed writes; shards of another
    run are refused, naming the field."""
    import shutil

    from hmg_warp.datasets import OutputError, ShardMerge, merge, read_lerobot

    kw = dict(task="push_button", num_envs=2, num_demos=3, device="cpu", seed=3, base_samples=32, arm_samples=16,
              progress=False)
    generate(GenerateCfg(out=str(tmp_path / "one"), **kw))
    keep, built = {}, []
    for i in range(2):
        generate(GenerateCfg(out=str(tmp_path / f"s{i}"), shard=f"{i}/2", **kw), keep=keep)
        built.append(keep["gen"])
    assert built[0] is built[1]  # the second shard ran on the first one's Generator
    n = merge([tmp_path / "s1", tmp_path / "s0"], tmp_path / "merged", num_episodes=3)
    one, merged = read_lerobot(tmp_path / "one"), read_lerobot(tmp_path / "merged")
    assert n == 3 and len(set(one["episode_index"].tolist())) == 3
    for k in ("action", "observation.state", "observation.environment_state", "episode_index", "index"):
        np.testing.assert_array_equal(one[k], merged[k], err_msg=k)
    # the stats too: the merge passes the shards' episode stats through instead of recomputing them
    assert json.loads((tmp_path / "merged/meta/stats.json").read_text()) == \
        json.loads((tmp_path / "one/meta/stats.json").read_text())
    import pyarrow.parquet as pq

    def episodes(root):
        t = pq.read_table(sorted((root / "meta/episodes").rglob("*.parquet"))).to_pydict()
        return {k: v for k, v in t.items() if k.startswith("stats/")}

    assert episodes(tmp_path / "merged") == episodes(tmp_path / "one")
    # merged as the Ray launcher does while shards run: batch 0 first (shard 1 has not joined:
    # its dataset is hidden), the rest at the end
    (tmp_path / "s1").rename(tmp_path / "s1_later")
    with ShardMerge([tmp_path / "s1", tmp_path / "s0"], tmp_path / "inc", num_episodes=3) as m:
        m.add(upto=1)
        first = m.written
        (tmp_path / "s1_later").rename(tmp_path / "s1")
        m.add()
    inc = read_lerobot(tmp_path / "inc")
    assert first > 0 and m.written == 3
    for k in ("action", "observation.state", "episode_index", "index"):
        np.testing.assert_array_equal(one[k], inc[k], err_msg=k)
    assert json.loads((tmp_path / "inc/meta/stats.json").read_text()) == \
        json.loads((tmp_path / "one/meta/stats.json").read_text())
    other = tmp_path / "other"
    shutil.copytree(tmp_path / "s1", other)
    info = json.loads((other / "meta/info.json").read_text())
    info["hmg_warp"]["config"]["seed"] = 4
    (other / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(OutputError, match="'seed'"):
        merge([tmp_path / "s0", other], tmp_path / "bad")
    with pytest.raises(ValueError, match="--shard"):
        GenerateCfg(shard="2/2").validate()


def test_a_run_killed_inside_a_batch_resumes_to_the_same_dataset(tmp_path, monkeypatch):
    """Episodes are written as their envs finish (flush_s=0: in the step they end); a run killed
    right after its first write, inside its first batch, resumes that batch, skips what it wrote
    and ends with the dataset and the counts of a run never killed (written in finish order,
    the batch stopped once it has num_demos)."""
    import pyarrow.parquet as pq

    from hmg_warp import generate as G
    from hmg_warp.datasets import read_lerobot

    kw = dict(task="push_button", num_envs=2, num_demos=3, device="cpu", seed=3, base_samples=32, arm_samples=16,
              progress=False)
    one = generate(GenerateCfg(out=str(tmp_path / "one"), **kw))["push_button"]
    real = G._Sink.flush

    class Killed(Exception):
        pass

    def flush_then_die(self):
        n = len(self.pending)
        real(self)
        if n:
            self.drain()  # killed once its first write has landed
            raise Killed

    monkeypatch.setattr(G._Sink, "flush", flush_then_die)
    with pytest.raises(Killed):
        generate(GenerateCfg(out=str(tmp_path / "two"), flush_s=0.0, **kw))
    monkeypatch.setattr(G._Sink, "flush", real)
    first = read_lerobot(tmp_path / "two")
    assert 1 <= len(np.unique(first["episode_index"])) < 3 and not (tmp_path / "two/stats.json").exists()
    two = generate(GenerateCfg(out=str(tmp_path / "two"), flush_s=0.0, resume=True, **kw))["push_button"]
    a, b = read_lerobot(tmp_path / "one"), read_lerobot(tmp_path / "two")
    for k in ("action", "observation.state", "observation.environment_state", "episode_index", "index"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert (two["written"], two["attempts"], two["successes"]) == (3, one["attempts"], one["successes"])
    eps = [pq.read_table(f).to_pydict() for f in sorted((tmp_path / "two/meta/episodes").rglob("*.parquet"))]
    keys = [(g, e) for t in eps for g, e in zip(t["hmg/batch"], t["hmg/episode"])]
    assert len(keys) == len(set(keys)) == 3
    ends = [(g, s) for t in eps for g, s in zip(t["hmg/batch"], t["hmg/end_step"])]
    assert ends == sorted(ends)


def test_the_writer_thread_keeps_order_counts_and_raises_its_errors():
    """_Sink hands each flush to one writer thread: writes land in flush order, the batch's
    cutoff at num_demos counts what is in flight, on_flush reports each landed write, and a
    write that fails raises in the generator's thread (at the next call or at close)."""
    import threading
    import types

    from hmg_warp import generate as G

    class Writer:
        def __init__(self, fail_at=None):
            self.num_episodes, self.calls, self.fail_at = 0, [], fail_at
            self.gate = threading.Event()

        def episodes_of(self, g):
            return set()

        def write(self, demos, extra=None):
            self.gate.wait(5.0)
            if len(self.calls) == self.fail_at:
                raise OSError("disk full")
            self.calls.append(list(extra["hmg/episode"]))
            self.num_episodes += len(demos)
            return len(demos)

    gen = types.SimpleNamespace(demos=lambda batch, eps: [f"demo{e}" for e in eps.tolist()])
    batch = types.SimpleNamespace(env=np.arange(8), source=np.zeros(8, int), start=np.zeros(8, int),
                                  length=np.full(8, 5))
    w, seen = Writer(), []
    sink = G._Sink(gen, w, 0, 0.0, 5, on_flush=lambda n, b: seen.append(n))
    assert not sink(batch, np.array([1, 0]))  # flushed at once (flush_s 0), the write held at the gate
    assert sink(batch, np.array([2, 3, 4, 5]))  # 2 in flight + 3 more reach num_demos: the batch stops
    assert w.num_episodes == 0 and seen == []
    w.gate.set()
    sink.close()
    assert w.calls == [[0, 1], [2, 3, 4]] and seen == [2, 3] and sink.written == 5

    bad = Writer(fail_at=1)
    bad.gate.set()
    sink = G._Sink(gen, bad, 0, 0.0, None)
    sink(batch, np.array([0]))
    sink(batch, np.array([1]))
    with pytest.raises(OSError, match="disk full"):
        sink.close()
    assert bad.calls == [[0]]


def _cut(d, T: int):
    """``d`` ending at frame T (its last skill shortened to end there)."""
    import copy

    e = copy.deepcopy(d)
    for k in ("time", "joint_pos", "joint_vel", "base_pose", "upper_body", "base_command", "hands"):
        setattr(e, k, getattr(e, k)[:T])
    e.eef = {k: v[:T] for k, v in e.eef.items()}
    e.objects = {k: v[:T] for k, v in e.objects.items()}
    e.skills = [{**s, "end": min(int(s["end"]), T)} for s in e.skills]
    return e


def test_several_source_demos_drawn_per_episode(tmp_path):
    """Two source demos of different lengths in one file: each env draws one, its skill
    segment has its demo's length, the episodes file records the source; demos with another
    skill graph are refused, naming the file."""
    import pyarrow.parquet as pq

    from hmg_warp.demos import load, save
    from hmg_warp.generate import Generator

    d = load("demos/push_button_floating.hdf5")[0]
    short = _cut(d, len(d.time) - 60)
    save(tmp_path / "two.hdf5", [d, short])
    cfg = GenerateCfg(task="push_button", num_envs=4, episodes_per_env=1, num_demos=4, max_attempts=4, device="cpu",
                      seed=2,
                      base_samples=32, arm_samples=16, progress=False, demo=str(tmp_path / "two.hdf5"),
                      out=str(tmp_path / "out"))
    gen = Generator(cfg)
    batch = gen.run_batch(np.random.default_rng([2, 0]))
    assert set(batch.source.tolist()) == {0, 1}, batch.source
    seg = {s["name"]: s for s in d.skills}["press"]
    ends = batch.skill_end["press"] - batch.skill_start["press"]
    np.testing.assert_array_equal(ends, np.where(batch.source == 0, seg["end"] - seg["start"],
                                                 seg["end"] - seg["start"] - 60))
    assert int(batch.success.sum()) >= 2, batch.reason
    rows = torch.nonzero(batch.success).flatten()
    for dm, r in zip(gen.demos(batch, rows), rows.tolist()):
        assert dm.skills[0]["end"] == int(batch.skill_end["press"][r])
    rep = generate(cfg)["push_button"]
    source = [s for f in sorted((tmp_path / "out/meta/episodes").rglob("*.parquet"))
              for s in pq.read_table(f).to_pydict()["hmg/source"]]
    assert len(source) == rep["written"] and set(source) <= {0, 1}
    other = _cut(d, len(d.time))
    other.skills = [{**other.skills[0], "name": "poke"}]
    save(tmp_path / "other.hdf5", [other])
    from hmg_warp.demos import DemoFormatError

    with pytest.raises(DemoFormatError, match="other.hdf5.*same skill graph"):
        Generator(GenerateCfg(**{**cfg.__dict__, "demo": f"{tmp_path / 'two.hdf5'},{tmp_path / 'other.hdf5'}"}))


def test_envs_that_finish_start_the_next_episode():
    """episodes_per_env=2: resetting one env leaves the other as it was; each env runs two
    episodes back to back, the second from a freshly sampled layout, and an episode that began
    mid-batch replays from its recorded initial state to success."""
    from hmg_warp.generate import Generator
    from hmg_warp.teleop import replay

    gen = Generator(GenerateCfg(task="push_button", num_envs=2, episodes_per_env=2, device="cpu", seed=1,
                                base_samples=32, arm_samples=16, motion_noise=0.0, progress=False))
    env = gen.env
    gen._reset(np.random.default_rng(5))
    q0, mocap0 = env.qpos.clone(), env.sim.d.mocap_pos.numpy().copy()
    for _ in range(3):
        gen._apply(env.qpos[:, gen.upper_qadr_t].clone(), torch.full((2, 2), 0.02), torch.zeros(2, 4))
    q1 = env.qpos.clone()
    gen._reset(np.random.default_rng(6), np.array([1]))
    assert torch.equal(env.qpos[0], q1[0])  # env 0 untouched
    assert not torch.allclose(env.qpos[1], q0[1])  # env 1: a new layout, standing
    assert env.qvel[1].abs().max() == 0
    np.testing.assert_array_equal(env.sim.d.mocap_pos.numpy()[0], mocap0[0])

    batch = gen.run_batch(np.random.default_rng([1, 0]))
    assert len(batch.reason) == 4 and sorted(batch.env.tolist()) == [0, 0, 1, 1]
    for e in (0, 1):
        a, b = np.flatnonzero(batch.env == e)
        assert batch.start[a] == 0 and batch.start[b] == batch.length[a]  # back to back
        assert (batch.init["init_qpos"][b] - batch.init["init_qpos"][a]).abs().max() > 1e-3
    assert batch.data["joint_pos"].shape[1] == int((batch.start + batch.length).max())
    later = torch.nonzero(batch.success & torch.as_tensor(batch.start > 0)).flatten()
    assert len(later) >= 1, batch.reason
    for d in gen.demos(batch, later):
        assert all(0 <= sk["start"] < sk["end"] <= len(d.time) for sk in d.skills)
        assert replay(d)


def test_an_env_due_for_a_plan_waits_for_company():
    """Envs due for a base or arm plan wait up to plan_wait steps for others to share the
    call; they go at once when they waited long enough or no other env is left to join."""
    from types import SimpleNamespace

    from hmg_warp.generate import _CARRY, _DONE, _SETTLE, _TRACK, _Episodes

    def held(phase, k, limit):
        st = SimpleNamespace(phase=torch.tensor(phase), k=torch.tensor(k), limit=torch.tensor(limit), plan_wait=10)
        return _Episodes.held_for_company(st, torch.tensor(k) >= torch.tensor(limit)).tolist()

    # env 0 just settled, env 1 still tracks: env 0 waits; after 10 steps it plans alone.
    assert held([_SETTLE, _TRACK], [50, 3], [50, 100]) == [True, False]
    assert held([_SETTLE, _TRACK], [60, 13], [50, 100]) == [False, False]
    # One env due for a base plan, one for an arm plan, a third still tracking: both wait.
    assert held([_CARRY, _SETTLE, _TRACK], [5, 50, 0], [5, 50, 9]) == [True, True, False]
    # The only env left, or all live envs due in one phase: no wait.
    assert held([_SETTLE, _DONE, _DONE], [50, 0, 0], [50, 0, 0]) == [False, False, False]
    assert held([_SETTLE, _SETTLE, _DONE], [50, 57, 0], [50, 50, 0]) == [False, False, False]


def test_legged_generator_walks_with_the_leg_policy():
    """--embodiment legged: the shipped leg policy walks the G1 towards its base goal in the
    generator's loop; episodes record all 29 joints; every attempt has one outcome."""
    from hmg_warp.generate import FAILURES, Generator

    gen = Generator(GenerateCfg(task="push_button", embodiment="legged", num_envs=2, episodes_per_env=1, device="cpu",
                                seed=0, base_samples=32, arm_samples=16, progress=False, max_walk_s=4.0,
                                settle_s=0.2))
    batch = gen.run_batch(np.random.default_rng([0, 0]))
    base = batch.data["base_pose"]  # (N, T, 4) x, y, yaw, z
    walk = base[:, : int(4.0 * 50)]
    assert (walk[:, -1, 0] - walk[:, 0, 0]).min() > 0.5, walk[:, [0, -1]]  # the panel is ~2 m ahead
    assert walk[..., 3].min() > 0.6  # upright while walking
    assert batch.data["joint_pos"].shape[2] == 29 and "policy" in batch.timing
    assert ((batch.reason >= 0) & (batch.reason <= len(FAILURES))).all()


def test_legged_push_button_episodes_succeed():
    """The legged generator end to end with the shipped leg policy and legged source demo: the
    walk arrives, the arm reaches, the press holds through the check (the hands keep tracking
    the press from the measured base after the skill); the written frames are the robot's."""
    from hmg_warp.generate import Generator

    gen = Generator(GenerateCfg(task="push_button", embodiment="legged", num_envs=2, episodes_per_env=1, device="cpu",
                                seed=0, progress=False))
    batch = gen.run_batch(np.random.default_rng([0, 0]))
    assert int(batch.success.sum()) >= 1, batch.reason
    r = int(torch.nonzero(batch.success).flatten()[0])
    T = int(batch.length[r])
    base = batch.data["base_pose"][r, :T]
    assert float(base[-1, 0] - base[0, 0]) > 0.5 and float(base[:, 3].min()) > 0.6  # walked, upright


def test_legged_drill_lift_episodes_succeed():
    """Legged drill_lift end to end (the shipped policy and demo, whose walk keeps the arm down
    to the stand point): the drill is grasped and lifted, not knocked over in the skill."""
    from hmg_warp.generate import Generator

    gen = Generator(GenerateCfg(task="drill_lift", embodiment="legged", num_envs=2, episodes_per_env=1, device="cpu",
                                seed=0, progress=False))
    batch = gen.run_batch(np.random.default_rng([0, 0]))
    assert int(batch.success.sum()) >= 1, batch.reason


def test_heading_velocity_of_a_base_path():
    """A base path's smoothed velocity in its heading frame: a robot walking a circle at
    constant speed (forward 0.4, sideways 0.1 m/s, turning 0.3 rad/s) reads those values at
    every frame away from the ends, however the path is placed."""
    from hmg_warp.generate import _heading_velocity

    hz, T = 50.0, 400
    t = np.arange(T) / hz
    yaw = 0.7 + 0.3 * t
    # World velocity of (0.4, 0.1) in the heading frame, integrated exactly.
    vx_w = 0.4 * np.cos(yaw) - 0.1 * np.sin(yaw)
    vy_w = 0.4 * np.sin(yaw) + 0.1 * np.cos(yaw)
    x = np.concatenate([[0.0], np.cumsum((vx_w[1:] + vx_w[:-1]) / 2 / hz)]) + 2.0
    y = np.concatenate([[0.0], np.cumsum((vy_w[1:] + vy_w[:-1]) / 2 / hz)]) - 1.0
    v = _heading_velocity(np.stack([x, y, np.angle(np.exp(1j * yaw)), np.full(T, 0.76)], 1), hz)
    inner = slice(50, T - 50)
    np.testing.assert_allclose(v[inner], np.tile([0.4, 0.1, 0.3], (T - 100, 1)), atol=5e-3)


def test_track_base_follows_the_source_motion_from_the_robot_origin():
    """track_base against a reference: the target is the source's relative pose placed at the
    origin; inside the tolerances only the feed-forward is commanded, outside it a P correction
    (heading frame of the measured pose) is added; the result stays in the command box."""
    from hmg_warp.generate import track_base
    from hmg_warp.planning import FollowerCfg

    fc = FollowerCfg()
    origin = torch.tensor([[1.0, 2.0, np.pi / 2], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    rel = torch.tensor([[0.4, 0.0, 0.2], [0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    vel = torch.tensor([[0.3, 0.0, 0.1], [0.2, -0.1, 0.05], [0.0, 0.0, 0.0]])
    # Env 0: 0.4 m along the origin's heading (+y), turned 0.2 more; the robot stands at
    # the origin facing +y. Env 1: on its target (feed-forward only). Env 2: far: clamped.
    pose = torch.tensor([[1.0, 2.0, np.pi / 2, 0.76], [0.02, 0.01, 0.05, 0.76], [0.0, 0.0, 0.0, 0.76]])
    v = track_base(rel, vel, origin, pose, fc).numpy()
    np.testing.assert_allclose(v[0], [0.3 + fc.kp_pos * 0.4, 0.0, 0.1 + fc.kp_yaw * 0.2], atol=1e-5)
    np.testing.assert_allclose(v[1], vel[1].numpy(), atol=1e-6)
    np.testing.assert_allclose(v[2], [fc.vx[1], 0.0, 0.0], atol=1e-6)
    # The integral term: the heading-frame error summed every step (inside the tolerances
    # too), times ki, held within i_max of command.
    integral = torch.zeros(3, 3)
    for _ in range(5):
        w = track_base(rel, vel, origin, pose, fc, integral=integral, ki=2.0, dt=0.02, i_max=0.3).numpy()
    e1 = np.array([-0.02 * np.cos(0.05) - 0.01 * np.sin(0.05), 0.02 * np.sin(0.05) - 0.01 * np.cos(0.05), -0.05])
    np.testing.assert_allclose(integral[1].numpy(), 5 * 0.02 * e1, atol=1e-6)
    np.testing.assert_allclose(w[1], vel[1].numpy() + 2.0 * integral[1].numpy(), atol=1e-6)
    np.testing.assert_allclose(integral[2].numpy(), [0.3 / 2.0, 0.0, 0.0], atol=1e-6)  # 3 m off: clamped


def test_legged_box_squeezed_into_the_next_layer_keeps_its_posture():
    """Legged box_table_to_shelf: going into the place layer, an env whose closed palms squeeze
    the box keeps the arm posture that holds it (the source's carrying posture, taken at another
    place relative to the box, opened the palms and dropped it); an env whose hands opened takes
    the source's walking posture as every other layer does."""
    from hmg_warp.generate import _CARRY, Generator, _Episodes

    gen = Generator(GenerateCfg(task="box_table_to_shelf", embodiment="legged", num_envs=2, episodes_per_env=1,
                                device="cpu", seed=0, progress=False))
    ep = _Episodes(gen, np.random.default_rng([0, 0]))
    assert ep._squeezed(0, ep.t(np.arange(2))) is None  # nothing is held going into the picks
    ep.upper = ep.upper + 0.1  # a posture unlike the source's
    ep.hands = torch.tensor([[0.0, 0.0], [0.03, 0.0]])  # env 0 squeezes, env 1's left hand opened
    ep.layer[:] = 1
    ep.begin_layer(np.arange(2))
    S, start = gen.sources, ep.spans[1][0]
    assert (ep.phase == _CARRY).all()
    assert torch.allclose(ep.traj[0], ep.upper[0].expand_as(ep.traj[0]))  # held still
    last = ep.traj[1, int(ep.traj_len[1]) - 1]
    assert torch.allclose(last, torch.as_tensor(S.upper_body[ep.pick[1], start[1]], dtype=torch.float32), atol=1e-5)
