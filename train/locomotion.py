"""Train, resume, evaluate and export the G1 leg policy (rsl-rl PPO on mujoco-warp).

    python train/locomotion.py                          # train, 4096 envs, GPU
    python train/locomotion.py --resume logs/locomotion/<run>/model_500.pt --max-minutes 9
    python train/locomotion.py play --checkpoint logs/locomotion/<run>/exported/policy.pt --video walk.mp4

Training prints one line per iteration (reward, tracking errors, env-steps/s) and keeps
rsl-rl's full report in ``<log-dir>/train.log`` and tensorboard files in ``<log-dir>``.
``--max-minutes`` stops after the iteration that crosses the budget and saves a checkpoint,
so a long run can be split into several short GPU calls; ``--resume`` continues it exactly
(weights, optimiser, normaliser, iteration count, curriculum level).

Several GPUs: ``torchrun --nproc-per-node G train/locomotion.py --num-envs 4096`` runs rsl-rl's
multi-GPU PPO, every rank with its own ``--num-envs`` envs (seed + rank), gradients all-reduced,
logs and checkpoints from rank 0 (on the CPU the ranks use gloo).
"""

from __future__ import annotations

import contextlib
import datetime
import io
import json
import os
import pathlib
import statistics
import sys
import time
from dataclasses import dataclass

if "--video" in sys.argv:
    os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering; must be set before mujoco loads

import torch  # noqa: E402
import tyro  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import warp as wp  # noqa: E402

wp.config.log_level = wp.LOG_WARNING

from hmg_warp.tasks.locomotion import LocomotionCfg, LocomotionEnv  # noqa: E402


def ppo_cfg(save_interval: int = 50, steps_per_env: int = 24, entropy_coef: float = 0.01) -> dict:
    """rsl-rl 5.x runner configuration of the leg policy."""
    mlp = {"class_name": "MLPModel", "hidden_dims": [512, 256, 128], "activation": "elu",
           "obs_normalization": True}
    return {
        "num_steps_per_env": steps_per_env,
        "save_interval": save_interval,
        "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
        "actor": {**mlp, "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 1.0}},
        "critic": dict(mlp),
        "algorithm": {"class_name": "PPO", "num_learning_epochs": 5, "num_mini_batches": 4,
                      "clip_param": 0.2, "gamma": 0.99, "lam": 0.95, "value_loss_coef": 1.0,
                      "entropy_coef": entropy_coef, "learning_rate": 1.0e-3, "max_grad_norm": 1.0,
                      "schedule": "adaptive", "desired_kl": 0.01},
        "logger": "tensorboard",
        "check_for_nan": False,  # the env never returns NaN (non-finite states are falls); the check syncs
    }


def _default_device() -> str:
    return "cuda:0" if torch.cuda.is_available() else "cpu"


def _episode_stats_on_device(logger):
    """rsl-rl's logger reads the finished episodes' returns and lengths to the host every step
    (``nonzero`` and ``.cpu()``: the host waits for the device's queue, physics included, so it
    cannot queue the next step's launches meanwhile). This replaces its ``process_env_step``
    with one that keeps them on the device; the returned flush() moves them into its buffers
    in the same order, once per iteration (before ``log``)."""
    original = logger.process_env_step
    pending: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def process_env_step(rewards, dones, extras, intrinsic_rewards=None):
        if intrinsic_rewards is not None or logger.writer is None:
            return original(rewards, dones, extras, intrinsic_rewards)
        if "episode" in extras:
            logger.ep_extras.append(extras["episode"])
        elif "log" in extras:
            logger.ep_extras.append(extras["log"])
        logger.cur_reward_sum += rewards
        logger.cur_episode_length += 1
        done = dones > 0
        pending.append((done, logger.cur_reward_sum.clone(), logger.cur_episode_length.clone()))
        logger.cur_reward_sum.masked_fill_(done, 0.0)
        logger.cur_episode_length.masked_fill_(done, 0.0)

    def flush():
        if pending:
            done, ret, length = (torch.stack(x) for x in zip(*pending))
            logger.rewbuffer.extend(ret[done].tolist())
            logger.lenbuffer.extend(length[done].tolist())
            pending.clear()

    logger.process_env_step = process_env_step
    return flush


def _cap_std(alg, max_std: float | None) -> torch.Tensor:
    """Holds the actor's action std (ppo_cfg's GaussianDistribution keeps it in scalar space) at
    or below ``max_std``: a projection after every PPO update, so the std can still fall below
    the cap (rsl-rl's own ``std_range`` clamps inside the forward pass, where a std above the cap
    gets no gradient and stays there). The entropy bonus grew it849's ankle stds to 1.7-2.3
    (0.7-1.0 rad of noise on joints whose range is +-0.26 to 0.9 rad), which doubled the pelvis'
    yaw-rate spread (0.6-1.0 -> 1.3-1.7 rad/s, bench/loco_action_noise.py on the CPU). Returns
    the std parameter (``_project`` it again after loading weights)."""
    std = alg.actor.distribution.std_param
    update = alg.update

    def update_then_project(*a, **kw):
        out = update(*a, **kw)
        _project(std, max_std)
        return out

    alg.update = update_then_project
    _project(std, max_std)
    return std


def _project(std: torch.Tensor, max_std: float | None):
    if max_std is not None:
        with torch.no_grad():
            std.clamp_(max=max_std)


class _Runner:
    """OnPolicyRunner with the env's curriculum in checkpoints, the action std held at or below
    ``max_std`` and a one-line live log (rank 0)."""

    def __init__(self, env: LocomotionEnv, cfg: dict, log_dir: pathlib.Path, device: str,
                 max_std: float | None = None):
        from rsl_rl.runners import OnPolicyRunner

        from hmg_warp.distributed import torchrun_rank

        class Runner(OnPolicyRunner):
            def save(self, path, infos=None):
                super().save(path, {**(infos or {}), "env": env.state_dict()})

            def _configure_multi_gpu(self):
                # rsl-rl's own set-up insists on NCCL; torchrun_rank also gives gloo on the CPU.
                rank, world, _ = torchrun_rank(self.device)
                self.gpu_world_size, self.is_distributed = world, world > 1
                self.gpu_global_rank, self.gpu_local_rank = rank, int(os.environ.get("LOCAL_RANK", "0"))
                self.cfg["multi_gpu"] = ({"global_rank": rank, "local_rank": self.gpu_local_rank, "world_size": world}
                                         if world > 1 else None)

        self.env = env
        self.log_dir = log_dir
        self.runner = Runner(env, cfg, str(log_dir), device)
        self.max_std = max_std
        self.std = std = _cap_std(self.runner.alg, max_std)
        logger = self.runner.logger
        original = logger.log
        self.t0 = time.time()
        flush = _episode_stats_on_device(logger)

        def log(**kw):
            flush()
            if self.runner.logger.disable_logs:
                return original(**kw)
            means = {}
            for key in ("/track/vx_err", "/track/vy_err", "/track/yaw_rate_err", "/track/z_err",
                        "/curriculum/upper_body_level", "/fall_rate_per_step"):
                vals = [e[key] for e in logger.ep_extras if key in e]
                means[key] = float(torch.stack([torch.as_tensor(v).float().mean() for v in vals]).mean()) if vals else 0.0
            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                original(**kw)
            with open(log_dir / "train.log", "a") as f:
                f.write(buf.getvalue())
            steps = cfg["num_steps_per_env"] * env.num_envs * self.runner.gpu_world_size
            fps = steps / max(kw["collect_time"] + kw["learn_time"], 1e-9)
            rew = statistics.mean(logger.rewbuffer) if logger.rewbuffer else float("nan")
            eplen = statistics.mean(logger.lenbuffer) if logger.lenbuffer else float("nan")
            sd = std.detach()
            print(f"it {kw['it']:5d} | reward {rew:8.2f} | ep_len {eplen:6.0f} | "
                  f"err vx {means['/track/vx_err']:.3f} vy {means['/track/vy_err']:.3f} "
                  f"yaw {means['/track/yaw_rate_err']:.3f} z {means['/track/z_err']:.3f} | "
                  f"falls/step {means['/fall_rate_per_step']:.4f} | ub level {means['/curriculum/upper_body_level']:.2f} | "
                  f"std {float(sd.mean()):.2f} max {float(sd.max()):.2f} | "
                  f"{fps:,.0f} env-steps/s (collect {kw['collect_time']:.2f}s, learn {kw['learn_time']:.2f}s) | "
                  f"{time.time() - self.t0:6.0f}s", flush=True)

        logger.log = log

    @property
    def is_main(self) -> bool:
        return self.runner.gpu_global_rank == 0

    def load(self, path: str):
        infos = self.runner.load(path, map_location=str(self.env.device))
        _project(self.std, self.max_std)
        if infos and "env" in infos:
            self.env.load_state_dict(infos["env"])

    @property
    def iteration(self) -> int:
        return self.runner.current_learning_iteration


@dataclass
class Train:
    """Train the leg policy with PPO."""

    num_envs: int = 4096  # parallel G1 worlds (per rank under torchrun)
    max_iterations: int = 1500  # total, counted from iteration 0 (a resumed run does the rest)
    max_minutes: float | None = None  # stop (with a checkpoint) after this much wall time
    device: str | None = None  # default: cuda:0 if present, else cpu
    resume: str | None = None  # checkpoint (model_<it>.pt) to continue from
    log_dir: str | None = None  # default: logs/locomotion/<date_time>, or the resumed run's folder
    seed: int = 0
    save_interval: int = 50  # iterations between checkpoints
    chunk: int = 25  # iterations per rsl-rl learn() call (the time budget is checked between)
    export: bool = True  # export TorchScript + JSON spec to <log-dir>/exported at the end
    max_std: float | None = 0.5  # the action std's cap (per joint, in action units); a resumed policy's is cut to it
    backend: str = "warp"  # physics: "warp" (mujoco-warp) or "rollout" (MuJoCo C on the CPU's cores, no GPU needed)
    threads: int | None = None  # the rollout backend's threads (default: every core)
    # policy steps per env per PPO iteration; with few envs (a CPU run) raise it for larger
    # minibatches (the GPU run's: 4096 x 24 / 4 = 24,576 samples)
    steps_per_env: int = 24
    entropy_coef: float = 0.01  # PPO's entropy bonus (a resumed run takes this one, not the checkpoint's)
    # an episode whose mean planar velocity error is below this (m/s) widens the upper-body
    # disturbance; None = LocomotionCfg's
    curriculum_vel_err: float | None = None


def train(args: Train) -> pathlib.Path:
    from hmg_warp.distributed import all_ranks_agree, torchrun_rank

    if args.steps_per_env < 1:
        raise ValueError(f"--steps-per-env must be >= 1, got {args.steps_per_env}")
    if args.entropy_coef < 0:
        raise ValueError(f"--entropy-coef must be >= 0, got {args.entropy_coef}")
    rank, world, dev = torchrun_rank(args.device or _default_device())
    device = str(dev)
    torch.manual_seed(args.seed + rank)
    if world > 1 and not (args.log_dir or args.resume):
        raise ValueError("torchrun: pass --log-dir (every rank must name the same run folder)")
    if args.log_dir:
        log_dir = pathlib.Path(args.log_dir)
    elif args.resume:
        log_dir = pathlib.Path(args.resume).parent
    else:
        log_dir = ROOT / "logs" / "locomotion" / datetime.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    log_dir.mkdir(parents=True, exist_ok=True)
    extra = {} if args.curriculum_vel_err is None else {"curriculum_vel_err": args.curriculum_vel_err}
    env = LocomotionEnv(LocomotionCfg(num_envs=args.num_envs, device=device, seed=args.seed + rank,
                                      backend=args.backend, threads=args.threads, **extra))
    cfg = ppo_cfg(args.save_interval, args.steps_per_env, args.entropy_coef)
    runner = _Runner(env, cfg, log_dir, device, args.max_std)
    fresh = True
    if args.resume:
        runner.load(args.resume)
        fresh = False
        if runner.is_main:
            print(f"resumed {args.resume} at iteration {runner.iteration}, "
                  f"curriculum level {float(env.level):.2f}", flush=True)
    start = time.time()
    while True:
        done_it = runner.iteration + (0 if fresh else 1)
        left = args.max_iterations - done_it
        if left <= 0:
            break
        over = args.max_minutes is not None and time.time() - start > 60 * args.max_minutes
        if all_ranks_agree(over, dev):  # every rank stops after the same iteration
            if runner.is_main:
                print(f"time budget of {args.max_minutes} min reached at iteration {runner.iteration}", flush=True)
            break
        # A resumed runner's current_learning_iteration is the last finished one; go on after it.
        if not fresh:
            runner.runner.current_learning_iteration += 1
        runner.runner.learn(min(args.chunk, left), init_at_random_ep_len=fresh)
        fresh = False
    final = log_dir / f"model_{runner.iteration}.pt"
    if runner.is_main:
        runner.runner.save(str(final))
        print(f"saved {final}", flush=True)
        if args.export:
            export(runner.runner, env, log_dir / "exported")
    if world > 1:
        torch.distributed.barrier()
    return final


def export(runner, env: LocomotionEnv, folder: pathlib.Path):
    """TorchScript policy (normaliser included) + its observation/action spec as JSON."""
    folder.mkdir(parents=True, exist_ok=True)
    runner.export_policy_to_jit(str(folder), "policy.pt")
    spec = env.layout.spec(env.cfg.history)
    spec.update({"iteration": runner.current_learning_iteration, "num_envs": env.num_envs,
                 "policy_dt_s": env.dt, "curriculum_level": float(env.level),
                 "commands": {"vx": env.cfg.vx, "vy": env.cfg.vy, "yaw_rate": env.cfg.yaw_rate, "z": env.cfg.z}})
    (folder / "policy.json").write_text(json.dumps(spec, indent=1))
    print(f"exported {folder / 'policy.pt'} and policy.json", flush=True)


@dataclass
class Play:
    """Evaluate a policy over a fixed command grid with disturbances and a payload."""

    checkpoint: str | None = None  # exported policy.pt (with policy.json beside it); default: the shipped one
    num_envs: int = 1080
    device: str | None = None
    seconds: float = 20.0
    settle_s: float = 2.0  # after each command change, not scored
    payload_kg: float = 2.0
    hand_force_n: float = 0.0  # sustained wrist forces up to this (times the level), as in training; 0 = none
    upper_body_level: float | None = None  # default: the level the policy's training curriculum reached
    window_s: float = 1.0  # velocity and yaw-rate errors also reported on means over this window (a gait cycle:
    # the pelvis sways and twists within a step, so its instantaneous velocities oscillate around the mean)
    video: str | None = None  # render env 0 to this mp4
    json_out: str | None = None
    seed: int = 1
    backend: str = "warp"  # physics: "warp" (mujoco-warp) or "rollout" (MuJoCo C on the CPU's cores)


def command_grid() -> torch.Tensor:
    """The evaluation commands: the corners, edges and centre of the command box."""
    vx = (-0.6, 0.0, 0.5, 1.0)
    vy = (-0.4, 0.0, 0.4)
    yaw = (-1.0, 0.0, 1.0)
    z = (0.45, 0.6, 0.76)
    g = torch.cartesian_prod(torch.tensor(vx), torch.tensor(vy), torch.tensor(yaw), torch.tensor(z))
    return g.float()


def play(args: Play) -> dict:
    from hmg_warp.locomotion import LocomotionPolicy

    from hmg_warp.locomotion import SHIPPED_POLICY

    device = args.device or _default_device()
    path = pathlib.Path(args.checkpoint) if args.checkpoint else SHIPPED_POLICY
    level = args.upper_body_level
    if level is None:
        spec = path.with_suffix(".json")
        level = json.loads(spec.read_text()).get("curriculum_level", 1.0) if spec.is_file() else 1.0
    cfg = LocomotionCfg(num_envs=args.num_envs, device=device, seed=args.seed, curriculum=False,
                        curriculum_start=level, payload_kg=(args.payload_kg, args.payload_kg),
                        hand_force_n=args.hand_force_n, command_s=(1e9, 1e9), episode_s=args.seconds + 1.0,
                        backend=args.backend)
    env = LocomotionEnv(cfg)
    policy = LocomotionPolicy(env.robot, env.num_envs, env.device, path)
    grid = command_grid().to(env.device)
    cell = torch.arange(env.num_envs, device=env.device) % grid.shape[0]  # each env's grid command
    cmds = grid[cell]
    env.command = cmds.clone()
    policy.reset()
    steps = int(round(args.seconds / env.dt))
    settle = int(round(args.settle_s / env.dt))
    win = max(1, int(round(args.window_s / env.dt)))
    renderer = _Video(env, args.video) if args.video else None
    fallen = torch.zeros(env.num_envs, dtype=torch.bool, device=env.device)
    err_sum = torch.zeros(env.num_envs, 4, device=env.device)
    win_err = torch.zeros(env.num_envs, 3, device=env.device)
    n_win = 0
    vel_hist = []
    for t in range(steps):
        env.command = cmds.clone()
        targets = policy.act(env.qpos, env.qvel, env.command)
        action = (targets - env.layout.leg_default) / env.layout.action_scale
        _, _, done, extras = env.step(action)
        fell = done & ~extras["time_outs"]
        fallen |= fell
        policy.reset(done)
        if t >= settle:
            err_sum += env.errors
            vel_hist.append(env.errors_signed[:, :3].clone())
            if len(vel_hist) == win:
                win_err += torch.stack(vel_hist).mean(0).abs()
                n_win += 1
                vel_hist.clear()
        if renderer:
            renderer.frame()
    if renderer:
        renderer.close()
    scored = steps - settle
    per_env = err_sum / scored
    alive = ~fallen
    report = {"device": torch.cuda.get_device_name(env.device) if env.device.type == "cuda" else "cpu",
              "num_envs": env.num_envs, "seconds": args.seconds, "payload_kg_each_hand": args.payload_kg,
              "hand_force_n": args.hand_force_n,
              "upper_body_level": level, "fall_rate": float(fallen.float().mean()),
              "mean_abs_err": dict(zip(("vx", "vy", "yaw_rate", "z"), per_env[alive].mean(0).tolist())),
              "mean_abs_err_window": dict(zip(("vx", "vy", "yaw_rate"), (win_err[alive] / max(n_win, 1)).mean(0).tolist())),
              "window_s": args.window_s, "per_command": []}
    def window_err(ok):  # the alive envs' mean window errors (vx, vy, yaw rate)
        return (win_err[ok] / max(n_win, 1)).mean(0).tolist() if ok.any() else None

    for i, c in enumerate(grid.tolist()):
        sel = cell == i
        ok = sel & alive
        report["per_command"].append({
            "command": dict(zip(("vx", "vy", "yaw_rate", "z"), c)),
            "fall_rate": float(fallen[sel].float().mean()),
            "mean_abs_err": per_env[ok].mean(0).tolist() if ok.any() else None,
            "mean_abs_err_window": window_err(ok)})
    # By height: below ~0.6 m the G1's ankle pitch is at its limit with the feet flat
    # (hmg_warp.ik.leg_height_table), which bounds how fast a crouched robot can step.
    report["by_height"] = {}
    for z in sorted(set(grid[:, 3].tolist())):
        sel = (cmds[:, 3] - z).abs() < 1e-4
        if sel.any():
            e = window_err(sel & alive)
            report["by_height"][f"{z:.2f}"] = {"fall_rate": float(fallen[sel].float().mean()),
                                               "mean_abs_err_window": dict(zip(("vx", "vy", "yaw_rate"), e)) if e else None}
    print(json.dumps({k: v for k, v in report.items() if k != "per_command"}, indent=1))
    print(f"per command [vx vy yaw z] -> fall rate, |err| vx vy yaw z | over {args.window_s:g} s windows: vx vy yaw")
    for row in report["per_command"]:
        e, ew = row["mean_abs_err"], row["mean_abs_err_window"]
        c = row["command"]
        es = " ".join(f"{x:.3f}" for x in e) + " | " + " ".join(f"{x:.3f}" for x in ew) if e else "-"
        print(f"  [{c['vx']:+.1f} {c['vy']:+.1f} {c['yaw_rate']:+.1f} {c['z']:.2f}] -> {row['fall_rate']:.3f}, {es}")
    if args.json_out:
        pathlib.Path(args.json_out).write_text(json.dumps(report, indent=1))
    return report


class _Video:
    """Renders env 0 on the host with MuJoCo's offscreen renderer into an mp4."""

    def __init__(self, env: LocomotionEnv, path: str, width: int = 640, height: int = 360):
        import imageio.v2 as imageio
        import mujoco

        from hmg_warp.scene import g1_scene

        self.env, self.mj = env, mujoco
        self.model = g1_scene(env.robot)  # (with its visual meshes, which the rollout backend strips)
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, height=height, width=width)
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self.cam.trackbodyid = 1
        self.cam.distance, self.cam.elevation, self.cam.azimuth = 3.0, -15.0, 135.0
        self.writer = imageio.get_writer(path, fps=int(round(1 / env.dt)), macro_block_size=1)

    def frame(self):
        self.data.qpos[:] = self.env.qpos[0].double().cpu().numpy()
        self.mj.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, self.cam)
        self.writer.append_data(self.renderer.render())

    def close(self):
        self.writer.close()
        self.renderer.close()


def main(argv: list[str] | None = None):
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "play":
        play(tyro.cli(Play, args=argv[1:]))
    else:
        train(tyro.cli(Train, args=argv[1:] if argv and argv[0] == "train" else argv))


if __name__ == "__main__":
    main()
