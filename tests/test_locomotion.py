"""The locomotion task, its training script and the shipped leg policy (CPU device, 4 envs)."""

import json
import sys

import numpy as np
import pytest
import torch

from hmg_warp.locomotion import FRAME_DIM, SHIPPED_POLICY, LocomotionPolicy
from hmg_warp.poses import yaw_of
from hmg_warp.robot import STAND_HEIGHT_M
from hmg_warp.tasks.locomotion import LocomotionCfg, LocomotionEnv

CPU = "cpu"


@pytest.fixture(scope="module")
def env(g1_legged):
    return LocomotionEnv(LocomotionCfg(num_envs=4, device=CPU, seed=3), robot=g1_legged)


def test_step_shapes_and_auto_reset(env):
    obs = env.get_observations()
    assert obs["policy"].shape == (4, FRAME_DIM * env.cfg.history)
    assert obs["critic"].shape[0] == 4
    obs, rew, done, extras = env.step(torch.zeros(4, 12))
    assert rew.shape == (4,) and done.shape == (4,) and extras["time_outs"].shape == (4,)
    assert torch.isfinite(obs["policy"]).all() and torch.isfinite(rew).all()
    assert env.episode_length_buf.tolist() == [1, 1, 1, 1]
    # Knock world 2 over: the next step ends its episode as a fall and resets it to the stand pose.
    env.qpos[2, 3:7] = torch.tensor([0.7071068, 0.7071068, 0.0, 0.0])  # lying on its side
    obs, rew, done, extras = env.step(torch.zeros(4, 12))
    assert done.tolist() == [False, False, True, False]
    assert not bool(extras["time_outs"][2])
    assert int(env.episode_length_buf[2]) == 0 and int(env.episode_length_buf[0]) == 2
    assert abs(float(env.qpos[2, 2]) - 0.76) < 1e-5
    assert rew[2] < rew[0]  # the fall penalty
    # A fresh episode's history holds its first frame only.
    hist = obs["policy"][2].view(env.cfg.history, FRAME_DIM)
    assert torch.allclose(hist[0], hist[-1])
    # Timeouts are reported as such, not as falls.
    env.episode_length_buf[1] = env.max_episode_length - 1
    _, _, done, extras = env.step(torch.zeros(4, 12))
    assert bool(done[1]) and bool(extras["time_outs"][1])


def test_rollout_backend_steps_as_mujoco_warp(env, g1_legged):
    """backend='rollout' (MuJoCo C on the CPU's threads): from the warp env's state, model draws
    and commands, five policy steps give the same state, rewards and contact features."""
    other = LocomotionEnv(LocomotionCfg(num_envs=4, device=CPU, seed=3, backend="rollout", threads=2),
                          robot=g1_legged)
    assert other.mjm.ngeom < env.mjm.ngeom  # its model has no visual meshes
    env.reset_all()
    for name in ("qpos", "qvel", "ctrl", "body_mass", "gainprm", "biasprm", "forcerange", "xfrc", "command",
                 "ub_from", "ub_to", "ub_t", "ub_T", "delay", "friction", "foot_pos_prev"):
        getattr(other, name).copy_(getattr(env, name))
    other.geom_friction[:, :, 0] = env.friction[:, None]
    other.hist.copy_(env.hist)
    action = 0.3 * torch.sin(torch.arange(48.0)).view(4, 12)
    for _ in range(5):
        obs_w, rew_w, done_w, _ = env.step(action)
        obs_r, rew_r, done_r, _ = other.step(action)
        assert torch.equal(done_w, done_r)
        assert (env.qpos - other.qpos).abs().max() < 1e-3
        assert (rew_w - rew_r).abs().max() < 1e-2 * rew_w.abs().max() + 1e-3
    for a, b in zip(env._contacts(), other._contacts()):
        assert torch.equal(a.float(), b.float())
    assert (env.act_force - other.act_force).abs().max() < 0.5  # N m, of effort limits 25-139
    with pytest.raises(ValueError, match="LocomotionCfg.backend='physx'"):
        LocomotionEnv(LocomotionCfg(num_envs=1, device=CPU, backend="physx"), robot=g1_legged)


def test_commands_and_randomisation_stay_in_range(env):
    c = env.cfg
    env._sample_commands(torch.ones(4, dtype=torch.bool))
    cmd = env.command
    assert ((cmd[:, 0] >= c.vx[0]) & (cmd[:, 0] <= c.vx[1])).all()
    assert ((cmd[:, 3] >= c.z[0]) & (cmd[:, 3] <= c.z[1] + 1e-6)).all()
    # Per-world model fields differ between worlds and stay within their ranges.
    fr = env.geom_friction[:, 0, 0]
    assert fr.unique().numel() == 4 and ((fr >= c.friction[0]) & (fr <= c.friction[1])).all()
    hand = env.body_mass[:, env.hand_body] - env.nom_mass[env.hand_body] * 1.1
    assert (hand <= c.payload_kg[1] + 1e-5).all()
    with pytest.raises(ValueError, match="LocomotionCfg.z"):
        LocomotionEnv(LocomotionCfg(num_envs=1, device=CPU, z=(0.5, 0.9)), robot=env.robot)


def test_drawn_commands_and_gains_follow_their_rules(env):
    """Commands: still ones have zero velocity, nominal ones the standing height, the rest fill
    the box. Gains: each body actuator's kp and kd are its nominal ones times strength times
    their scale (a position actuator's bias stays -kp), force limits times strength, the hand
    actuators keep theirs."""
    c = env.cfg
    rows = []
    for _ in range(100):
        env._sample_commands(torch.ones(4, dtype=torch.bool))
        rows.append(env.command.clone())
    cmd = torch.cat(rows)
    still = (cmd[:, :3] == 0).all(1)
    assert 0.05 < float(still.float().mean()) < 0.3
    z_nom = cmd[:, 3] == STAND_HEIGHT_M
    assert 0.15 < float(z_nom.float().mean()) < 0.45
    for i, (lo, hi) in enumerate((c.vx, c.vy, c.yaw_rate, c.z)):
        v = cmd[~still if i < 3 else ~z_nom, i]
        assert float(v.min()) >= lo - 1e-6 and float(v.max()) <= hi + 1e-6 and float(v.max() - v.min()) > 0.5 * (hi - lo)
    env._randomise_model(torch.ones(4, dtype=torch.bool))
    a = env.body_act
    kp = env.gainprm[:, a, 0] / env.nom_gain[a, 0]
    kd = env.biasprm[:, a, 2] / env.nom_bias[a, 2]
    s = env.forcerange[:, a, 1] / env.nom_force[a, 1]
    assert ((s >= c.strength[0] - 1e-6) & (s <= c.strength[1] + 1e-6)).all() and s.std() > 0
    for ratio, (lo, hi) in ((kp / s, c.kp_scale), (kd / s, c.kd_scale)):
        assert ((ratio >= lo - 1e-5) & (ratio <= hi + 1e-5)).all() and ratio.std() > 0
    assert torch.allclose(env.biasprm[:, a, 1], -env.gainprm[:, a, 0])
    hands = torch.ones(env.gainprm.shape[1], dtype=torch.bool)
    hands[a] = False
    assert hands.any() and torch.equal(env.gainprm[:, hands], env.nom_gain[hands].expand(4, -1, -1))


def test_yaw_reward_scores_the_low_passed_yaw_rate(env):
    """The yaw terms score a first-order low-pass of the pelvis' world yaw rate (the raw rate
    twists with every step); the filter starts at zero in a fresh episode."""
    from hmg_warp.poses import quat_rotate

    env.reset_all()
    assert float(env.yaw_rate_filt.abs().max()) == 0.0
    w = env.cfg.rewards
    a = env.dt / (w.yaw_filter_s + env.dt)
    ref = torch.zeros(env.num_envs)
    torch.manual_seed(0)
    for _ in range(4):
        env.step(0.3 * torch.randn(env.num_envs, 12))
        rate = quat_rotate(env.qpos[:, 3:7], env.qvel[:, 3:6])[:, 2]
        ref = ref + a * (rate - ref)
    assert torch.allclose(env.yaw_rate_filt, ref, atol=1e-6)
    assert float(ref.abs().max()) > 1e-4  # the test moved the pelvis
    e = (ref - env.command[:, 2]) ** 2
    assert float(env._reward_sums["yaw_rate"]) == pytest.approx(float((w.yaw_rate * torch.exp(-e / 0.25)).mean()),
                                                                 rel=1e-5)
    assert torch.allclose(env.errors_signed[:, 2], rate - env.command[:, 2])  # reported errors stay raw


def test_hand_forces_are_bounded_and_push_the_robot(g1_legged):
    """Sustained wrist forces: drawn only on the two wrist bodies, at most hand_force_n times the
    curriculum level, none with probability 1 - hand_force_prob; and MuJoCo's convention (force
    first, world frame): a forward pull at both wrists moves the pelvis forward, a backward one
    backward, against the same robot without one."""
    env = LocomotionEnv(LocomotionCfg(num_envs=3, device=CPU, seed=5, hand_force_prob=1.0, noise=False,
                                      push_s=(1e9, 1e9), upper_body_s=(1e9, 1e9), delay_prob=0.0),
                        robot=g1_legged)
    everyone = torch.ones(3, dtype=torch.bool)
    env.level.fill_(0.5)
    env._sample_hand_forces(everyone)
    f = env.xfrc[:, env.hand_body, :3].norm(dim=2)
    assert (f > 0).all() and (f <= 0.5 * env.cfg.hand_force_n + 1e-4).all()
    others = torch.ones(env.xfrc.shape[1], dtype=torch.bool)
    others[env.hand_body] = False
    assert (env.xfrc[:, others] == 0).all() and (env.xfrc[:, env.hand_body, 3:] == 0).all()
    env.cfg.hand_force_prob = 0.0
    env._sample_hand_forces(torch.tensor([True, False, False]))
    assert (env.xfrc[0] == 0).all() and (env.xfrc[1, env.hand_body, :3].norm(dim=1) > 0).all()
    # Pull both wrists 60 N along the pelvis' heading (env 1), against it (env 2), none (env 0).
    yaw = yaw_of(env.qpos[:, 3:7])
    head = torch.stack([torch.cos(yaw), torch.sin(yaw), torch.zeros(3)], 1)
    start = env.qpos[:, :2].clone()
    env.xfrc[:, env.hand_body, :3] = (60.0 * torch.tensor([0.0, 1.0, -1.0])[:, None] * head)[:, None]
    for _ in range(10):
        env.step(torch.zeros(3, 12))
    moved = ((env.qpos[:, :2] - start) * head[:, :2]).sum(1)
    assert moved[1] > moved[0] + 0.02 and moved[2] < moved[0] - 0.02, moved


def test_curriculum_widens_on_tracked_episodes_and_narrows_on_falls(env):
    """Episodes that time out with a mean velocity error under the threshold raise the level
    by curriculum_step per num_envs episodes; falls lower it; poorly tracked ones leave it."""
    saved = (env.level.clone(), env.episode_length_buf.clone(), env.ep_vel_err.clone())
    try:
        T, n = env.max_episode_length, env.num_envs
        env.level.fill_(0.5)
        env.episode_length_buf[:] = T
        env.ep_vel_err[:] = (env.cfg.curriculum_vel_err - 0.05) * T
        all_, none = torch.ones(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
        env._update_curriculum(all_, none)
        assert float(env.level) == pytest.approx(0.5 + env.cfg.curriculum_step)
        env.ep_vel_err[:] = (env.cfg.curriculum_vel_err + 0.05) * T
        env._update_curriculum(all_, none)
        assert float(env.level) == pytest.approx(0.5 + env.cfg.curriculum_step)
        env._update_curriculum(none, all_)
        assert float(env.level) == pytest.approx(0.5)
    finally:
        env.level.copy_(saved[0])
        env.episode_length_buf.copy_(saved[1])
        env.ep_vel_err.copy_(saved[2])


def test_policy_frame_matches_env(env, tmp_path):
    """LocomotionPolicy computes the observation exactly as the training env does."""
    from hmg_warp.locomotion import ObsLayout

    layout = ObsLayout(env.robot, CPU)
    frame = layout.frame(env.qpos, env.qvel, env.actions, env.command)
    env._observe(torch.zeros(4, dtype=torch.bool))
    assert torch.allclose(frame, env.clean_frame)


def test_observation_noise_has_its_widths(env):
    """The policy's newest frame is the clean one plus uniform noise of each entry's half width
    (angular velocity, gravity, joint positions, joint velocities; none on actions and command)."""
    c = env.cfg
    env._observe(torch.zeros(4, dtype=torch.bool))
    noise = env.hist[:, -1] - env.clean_frame
    widths = [(3, c.noise_ang_vel), (3, c.noise_gravity), (29, c.noise_joint_pos), (29, c.noise_joint_vel),
              (FRAME_DIM - 64, 0.0)]
    at = 0
    for n, half in widths:
        part = noise[:, at:at + n].abs()
        assert float(part.max()) <= half * (1 + 1e-5) + 1e-6 and (half == 0 or float(part.max()) > 0.3 * half)
        at += n


def test_has_fallen_matches_the_rotated_vertical():
    from hmg_warp.locomotion import has_fallen
    from hmg_warp.poses import quat_rotate_inv

    g = torch.Generator().manual_seed(0)
    q = torch.randn(2000, 7, generator=g)
    q[:, 3:7] /= q[:, 3:7].norm(dim=1, keepdim=True)
    q[:, 2] = torch.rand(2000, generator=g)
    tilt = -quat_rotate_inv(q[:, 3:7], torch.tensor([0.0, 0.0, -1.0]).expand(2000, 3))[:, 2]
    ref = (q[:, 2] < 0.3) | (tilt < 0.5)
    assert 0 < int(ref.sum()) < 2000
    assert torch.equal(has_fallen(q, 0.3, 0.5), ref)


def test_episode_stats_on_device_match_rsl_rl():
    """The training script's sync-free replacement of rsl-rl's Logger.process_env_step fills the
    same return and length buffers, in the same order, as rsl-rl's own (run on a twin)."""
    from collections import deque
    from types import SimpleNamespace

    from rsl_rl.utils.logger import Logger

    script = _script()
    n = 5

    def twin():
        return SimpleNamespace(writer=object(), ep_extras=[], rewbuffer=deque(maxlen=100), lenbuffer=deque(maxlen=100),
                               cur_reward_sum=torch.zeros(n), cur_episode_length=torch.zeros(n))

    ours, ref = twin(), twin()
    ours.process_env_step = lambda *a: pytest.fail("rsl-rl's own was called")
    flush = script._episode_stats_on_device(ours)
    g = torch.Generator().manual_seed(1)
    for t in range(30):
        rew, dones = torch.randn(n, generator=g), (torch.rand(n, generator=g) < 0.2).float()
        extras = {"log": {"x": torch.tensor(float(t))}}
        ours.process_env_step(rew, dones, extras)
        Logger.process_env_step(ref, rew, dones, extras)
    flush()
    assert len(ref.rewbuffer) > 3
    assert list(ours.lenbuffer) == list(ref.lenbuffer)
    np.testing.assert_allclose(list(ours.rewbuffer), list(ref.rewbuffer), rtol=1e-6)
    assert torch.allclose(ours.cur_reward_sum, ref.cur_reward_sum) and len(ours.ep_extras) == 30


def _script():
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "train"))
    import locomotion as script

    return script


def _train(args):
    script = _script()
    return script, script.train(script.Train(**args))


def test_ppo_iteration_and_exact_resume(tmp_path):
    script, ckpt = _train(dict(num_envs=4, max_iterations=1, device=CPU, log_dir=str(tmp_path / "run"),
                               seed=1, chunk=1, export=True, steps_per_env=8, curriculum_vel_err=0.3))
    with pytest.raises(ValueError, match="--steps-per-env"):
        script.train(script.Train(num_envs=4, device=CPU, log_dir=str(tmp_path / "bad"), steps_per_env=0))
    with pytest.raises(ValueError, match="--entropy-coef"):
        script.train(script.Train(num_envs=4, device=CPU, log_dir=str(tmp_path / "bad"), entropy_coef=-1.0))
    state = torch.load(ckpt, weights_only=False)
    level = state["infos"]["env"]["curriculum_level"]
    assert state["iter"] == 0 and 0.0 <= level <= 1.0
    assert state["infos"]["env"]["cfg"]["curriculum_vel_err"] == 0.3  # --curriculum-vel-err reached the env
    spec = json.loads((tmp_path / "run" / "exported" / "policy.json").read_text())
    assert spec["obs_dim"] == FRAME_DIM * 5 and len(spec["action_scale"]) == 12
    # Resume: the iteration count and the weights come back, then training goes on from there.
    env = script.LocomotionEnv(script.LocomotionCfg(num_envs=4, device=CPU, seed=1))
    runner = script._Runner(env, script.ppo_cfg(entropy_coef=0.002), tmp_path / "resumed", CPU)
    runner.load(str(ckpt))
    assert runner.iteration == 0 and float(env.level) == pytest.approx(level)
    assert runner.runner.alg.entropy_coef == 0.002  # a resumed run's bonus is the one it is given
    for k, v in state["actor_state_dict"].items():
        assert torch.equal(runner.runner.alg.actor.state_dict()[k].cpu(), v.cpu()), k
    # The action std: training holds it at or below max_std (0.5 by default; rsl-rl starts it at
    # 1.0), and a resumed policy's is cut to a lower cap on loading, the joints below it kept.
    saved_std = state["actor_state_dict"]["distribution.std_param"]
    assert float(saved_std.max()) <= 0.5
    capped = script._Runner(env, script.ppo_cfg(), tmp_path / "capped", CPU, max_std=0.49)
    capped.load(str(ckpt))
    std = capped.runner.alg.actor.distribution.std_param.detach()
    assert torch.equal(std, saved_std.clamp(max=0.49))
    _, ckpt2 = _train(dict(num_envs=4, max_iterations=2, device=CPU, resume=str(ckpt), seed=1, chunk=1,
                           export=False))
    assert torch.load(ckpt2, weights_only=False)["iter"] == 1


def _rollout(robot, command, seconds):
    """The shipped policy on a CPU G1 without disturbances; returns (fell, mean vx)."""
    cfg = LocomotionCfg(num_envs=4, device=CPU, seed=0, curriculum=False, curriculum_start=0.0,
                        payload_kg=(0.0, 0.0), push_s=(1e9, 1e9), delay_prob=0.0, command_s=(1e9, 1e9),
                        friction=(0.8, 0.8), mass_scale=(1, 1), kp_scale=(1, 1), kd_scale=(1, 1),
                        strength=(1, 1), init_joint_noise=0.0, noise=False)
    env = LocomotionEnv(cfg, robot=robot)
    policy = LocomotionPolicy(robot, 4, CPU)
    cmd = torch.tensor(command, dtype=torch.float32).expand(4, 4).clone()
    fell = torch.zeros(4, dtype=torch.bool)
    vx = []
    for _ in range(int(seconds / env.dt)):
        env.command = cmd.clone()
        targets = policy.act(env.qpos, env.qvel, env.command)
        _, _, done, extras = env.step((targets - env.layout.leg_default) / env.layout.action_scale)
        fell |= done & ~extras["time_outs"]
        vx.append(float((env.errors_signed[:, 0] + cmd[:, 0]).mean()))
    return fell, float(np.mean(vx[len(vx) // 2:]))


@pytest.mark.skipif(not SHIPPED_POLICY.is_file(), reason="no shipped policy")
def test_shipped_policy_stands_and_walks(g1_legged):
    fell, _ = _rollout(g1_legged, [0.0, 0.0, 0.0, 0.76], 10.0)
    assert not fell.any(), "the shipped policy fell at zero command"
    fell, vx = _rollout(g1_legged, [0.5, 0.0, 0.0, 0.76], 5.0)
    assert not fell.any(), "the shipped policy fell walking at 0.5 m/s"
    assert vx > 0.25, f"the shipped policy walked at {vx:.2f} m/s for a 0.5 m/s command"


def test_policy_loader_errors(g1_legged, tmp_path):
    with pytest.raises(FileNotFoundError, match="train/locomotion.py"):
        LocomotionPolicy(g1_legged, 4, CPU, tmp_path / "missing.pt")


def test_play_reports_the_grid_by_command_and_height(tmp_path):
    """The eval (train/locomotion.py play) on the shipped policy, 6 envs for 1 s: every env gets
    the grid's command in order, and the report has the per-command and per-height errors."""
    script = _script()
    out = tmp_path / "eval.json"
    rep = script.play(script.Play(num_envs=6, device=CPU, seconds=1.0, settle_s=0.2, window_s=0.2,
                                  json_out=str(out), backend="rollout"))
    assert json.loads(out.read_text())["num_envs"] == 6
    grid = script.command_grid()
    assert grid.shape == (108, 4)
    assert [r["command"]["z"] for r in rep["per_command"][:3]] == pytest.approx(grid[:3, 3].tolist())
    assert set(rep["by_height"]) == {"0.45", "0.60", "0.76"}  # the first 6 commands hold every height
    assert rep["fall_rate"] == 0.0  # (1 s from the stand)
    for h in rep["by_height"].values():
        assert all(0.0 <= e < 5.0 for e in h["mean_abs_err_window"].values())
