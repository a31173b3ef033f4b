"""Behaviour cloning on generated datasets and batched closed-loop evaluation in the task scenes.

Observation (from the dataset files only): upper-body joint positions and velocities, base
height, and the hand and prop poses in the robot's heading frame (x, y and yaw of the base
removed, so a policy sees where things are relative to it). Action: chunks of H hybrid actions
[upper-body joint targets (17), base command (4), hand openings (2)], executed receding-horizon.

Two policies share one interface (``loss(obs, chunk)``, ``act(obs) -> chunk``, normalised):

- ``mlp``: a residual MLP regressing the chunk (the BC baseline);
- ``flow``: flow matching (a conditional velocity field from noise to the action chunk,
  integrated with a few Euler steps), the paper's strongest non-VLA policy class.

:func:`evaluate` rolls a checkpoint out in N environments at once on the sim's device, from
fresh initial states drawn with a seed stream disjoint from the generator's, and reports the
success rate with a 95% Wilson interval.
"""

from __future__ import annotations

import json
import math
import pathlib
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from hmg_warp.demos import ACTION_DIM
from hmg_warp.poses import quat_conj, quat_mul, quat_rotate_inv

__all__ = ["PolicyCfg", "policy_obs", "load_dataset", "make_policy", "train", "load_policy", "evaluate",
           "wilson_interval"]

EVAL_SEED_TAG = 0xE7A1  # evaluation layouts: default_rng([seed, EVAL_SEED_TAG]), never the generator's streams


def _yaw_quat_t(yaw: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(yaw)
    return torch.stack([torch.cos(yaw / 2), z, z, torch.sin(yaw / 2)], -1)


def policy_obs(state: torch.Tensor, env_state: torch.Tensor) -> torch.Tensor:
    """(..., 52) observation.state and (..., 7P) observation.environment_state -> (..., 35 + 7 (2 + P))
    policy features, poses in the base heading frame."""
    lead = state.shape[:-1]
    s = state.reshape(-1, state.shape[-1])
    e = env_state.reshape(s.shape[0], -1, 7)
    base = s[:, 34:38]  # x, y, yaw, z
    poses = torch.cat([s[:, 38:52].reshape(-1, 2, 7), e], 1)  # hands, props
    n, k = poses.shape[:2]
    hq = _yaw_quat_t(base[:, 2])[:, None].expand(n, k, 4).reshape(-1, 4)
    rel = poses[..., :3].clone()
    rel[..., :2] -= base[:, None, :2]
    pos = quat_rotate_inv(hq, rel.reshape(-1, 3))
    quat = quat_mul(quat_conj(hq), poses[..., 3:].reshape(-1, 4))
    quat = quat * torch.where(quat[:, :1] < 0, -1.0, 1.0)  # one hemisphere: q and -q are one rotation
    feats = torch.cat([s[:, :34], base[:, 3:4], torch.cat([pos, quat], -1).reshape(n, -1)], 1)
    return feats.reshape(*lead, -1)


def load_dataset(root, horizon: int) -> dict:
    """A LeRobot dataset written by the generator -> policy features, action chunks (N, H, 23)
    and the episode of every frame (numpy, host)."""
    from hmg_warp.datasets import read_lerobot

    root = pathlib.Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"--data {root}: no meta/info.json (not a LeRobot dataset written by hmg_warp.generate)")
    info = json.loads(info_path.read_text())
    d = read_lerobot(root)
    ep = d["episode_index"].astype(np.int64)
    if len(ep) == 0:
        raise ValueError(f"--data {root}: no frames")
    obs = policy_obs(torch.as_tensor(d["observation.state"], dtype=torch.float32),
                     torch.as_tensor(d["observation.environment_state"], dtype=torch.float32)).numpy()
    act = d["action"].astype(np.float32)
    # Chunk targets: actions t .. t+H-1 of the same episode (the last one repeated at its end).
    change = np.r_[np.nonzero(np.diff(ep))[0], len(ep) - 1]  # last frame of every episode
    starts = np.r_[0, change[:-1] + 1]
    last = change[np.cumsum(np.r_[0, np.diff(ep) != 0])]  # each frame's episode end
    idx = np.minimum(np.arange(len(ep))[:, None] + np.arange(horizon)[None], last[:, None])
    return {"obs": obs, "chunk": act[idx], "episode": ep, "fps": float(info.get("fps", 50.0)),
            "task": info.get("hmg_warp", {}).get("task"), "max_len": int(np.max(change - starts + 1)),
            "num_episodes": int(len(starts))}


# -- models -------------------------------------------------------------------------------------
class _ResMLP(nn.Module):
    def __init__(self, d_in: int, d_out: int, width: int, depth: int):
        super().__init__()
        self.inp = nn.Linear(d_in, width)
        self.blocks = nn.ModuleList(nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width), nn.GELU(),
                                                  nn.Linear(width, width)) for _ in range(depth))
        self.out = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, d_out))

    def forward(self, x):
        h = self.inp(x)
        for b in self.blocks:
            h = h + b(h)
        return self.out(h)


class MLPPolicy(nn.Module):
    def __init__(self, obs_dim: int, horizon: int, width: int = 512, depth: int = 3):
        super().__init__()
        self.h = horizon
        self.net = _ResMLP(obs_dim, horizon * ACTION_DIM, width, depth)

    def loss(self, obs, chunk):
        return nn.functional.mse_loss(self.net(obs).view_as(chunk), chunk)

    @torch.no_grad()
    def act(self, obs):
        return self.net(obs).view(-1, self.h, ACTION_DIM)


class FlowPolicy(nn.Module):
    """Conditional flow matching: x_t = (1 - t) x0 + t x1, x0 ~ N(0, I), x1 the (normalised)
    chunk; the net predicts x1 - x0 from (x_t, t, obs); sampling integrates it from t = 0 to 1."""

    def __init__(self, obs_dim: int, horizon: int, width: int = 512, depth: int = 3, steps: int = 10):
        super().__init__()
        self.h, self.steps = horizon, steps
        self.freqs = nn.Parameter(torch.exp(torch.linspace(0, math.log(1000.0), 16)), requires_grad=False)
        self.net = _ResMLP(obs_dim + horizon * ACTION_DIM + 32, horizon * ACTION_DIM, width, depth)

    def _v(self, x, t, obs):
        te = t[:, None] * self.freqs[None]
        return self.net(torch.cat([obs, x.flatten(1), torch.sin(te), torch.cos(te)], 1)).view_as(x)

    def loss(self, obs, chunk):
        x0 = torch.randn_like(chunk)
        t = torch.rand(chunk.shape[0], device=chunk.device)
        xt = (1 - t[:, None, None]) * x0 + t[:, None, None] * chunk
        return nn.functional.mse_loss(self._v(xt, t, obs), chunk - x0)

    @torch.no_grad()
    def act(self, obs, generator: torch.Generator | None = None):
        x = torch.randn(obs.shape[0], self.h, ACTION_DIM, device=obs.device, generator=generator)
        dt = 1.0 / self.steps
        for k in range(self.steps):
            t = torch.full((obs.shape[0],), k * dt, device=obs.device)
            x = x + dt * self._v(x, t, obs)
        return x


@dataclass
class PolicyCfg:
    data: str = "data/generated"  # a LeRobot dataset folder written by hmg_warp.generate
    out: str = "runs/policy"  # checkpoints (policy.pt) and tensorboard logs
    arch: str = "flow"  # flow | mlp
    horizon: int = 16  # action chunk length
    width: int = 512  # hidden units per layer
    depth: int = 3  # residual blocks (two layers each)
    steps: int = 2000  # optimiser steps
    batch_size: int = 1024  # frames per step
    lr: float = 3e-4
    weight_decay: float = 1e-4
    seed: int = 0
    device: str | None = None  # torch device; default: cuda if present, else cpu
    save_every: int = 500  # steps between checkpoints
    log_every: int = 50  # steps between log lines


def make_policy(arch: str, obs_dim: int, horizon: int, width: int, depth: int) -> nn.Module:
    if arch == "mlp":
        return MLPPolicy(obs_dim, horizon, width, depth)
    if arch == "flow":
        return FlowPolicy(obs_dim, horizon, width, depth)
    raise ValueError(f"--arch {arch!r}: expected 'flow' or 'mlp'")


def _save(path: pathlib.Path, model, norm, cfg: PolicyCfg, meta: dict, step: int):
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"model": model.state_dict(), "norm": {k: v.cpu() for k, v in norm.items()}, "cfg": asdict(cfg),
                "meta": meta, "step": step}, tmp)
    tmp.replace(path)


def train(cfg: PolicyCfg) -> dict:
    """Train a policy on ``cfg.data``; writes checkpoints and tensorboard logs to ``cfg.out``.
    Returns {"first_loss", "last_loss", "checkpoint", ...}."""
    from torch.utils.tensorboard import SummaryWriter

    from hmg_warp.distributed import torchrun_rank

    if cfg.horizon < 1 or cfg.steps < 1 or cfg.batch_size < 1:
        raise ValueError("--horizon, --steps and --batch-size must be >= 1")
    rank, world, dev = torchrun_rank(cfg.device)
    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
    data = load_dataset(cfg.data, cfg.horizon)
    obs = torch.as_tensor(data["obs"], device=dev)
    chunk = torch.as_tensor(data["chunk"], device=dev)
    norm = {"obs_mean": obs.mean(0), "obs_std": obs.std(0).clamp(min=1e-3),
            "act_mean": chunk.reshape(-1, ACTION_DIM).mean(0), "act_std": chunk.reshape(-1, ACTION_DIM).std(0).clamp(min=1e-3)}
    obs_n = (obs - norm["obs_mean"]) / norm["obs_std"]
    chunk_n = (chunk - norm["act_mean"]) / norm["act_std"]
    model = make_policy(cfg.arch, obs.shape[1], cfg.horizon, cfg.width, cfg.depth).to(dev)
    step_loss = _Loss(model)
    if world > 1:  # torchrun: DDP, each rank samples its own share of the frames
        step_loss = nn.parallel.DistributedDataParallel(step_loss, device_ids=[dev.index] if dev.type == "cuda" else None)
        obs_n, chunk_n = obs_n[rank::world], chunk_n[rank::world]
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    out = pathlib.Path(cfg.out)
    main_rank = rank == 0
    out.mkdir(parents=True, exist_ok=True)
    tb = SummaryWriter(str(out)) if main_rank else None
    meta = {"task": data["task"], "obs_dim": int(obs.shape[1]), "fps": data["fps"], "max_len": data["max_len"],
            "num_episodes": data["num_episodes"], "num_frames": int(len(obs))}
    amp = dev.type == "cuda"
    losses, t0 = [], time.time()
    for step in range(1, cfg.steps + 1):
        idx = torch.randint(0, len(obs_n), (min(cfg.batch_size, len(obs_n)),), device=dev)
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=amp):
            loss = step_loss(obs_n[idx], chunk_n[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))  # small model: the sync is cheap next to the step
        if main_rank and (step % cfg.log_every == 0 or step == 1):
            tb.add_scalar("loss", losses[-1], step)
            tb.add_scalar("lr", sched.get_last_lr()[0], step)
        if main_rank and (step % cfg.save_every == 0 or step == cfg.steps):
            _save(out / "policy.pt", model, norm, cfg, meta, step)
    k = max(1, min(50, len(losses) // 10))
    rep = {"first_loss": float(np.mean(losses[:k])), "last_loss": float(np.mean(losses[-k:])),
           "checkpoint": str(out / "policy.pt"), "steps": cfg.steps, "seconds": time.time() - t0,
           "device": str(dev), "world_size": world, **meta}
    if main_rank:
        tb.close()
        (out / "train.json").write_text(json.dumps(rep, indent=2))
    if world > 1:
        torch.distributed.barrier()
    return rep


class _Loss(nn.Module):
    """The policy's training loss as a forward pass (what DDP hooks its gradient all-reduce on)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, obs, chunk):
        return self.model.loss(obs, chunk)


def load_policy(path, device=None):
    """(model, norm, ckpt) from a checkpoint written by :func:`train`."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    c = ck["cfg"]
    model = make_policy(c["arch"], ck["meta"]["obs_dim"], c["horizon"], c["width"], c["depth"])
    model.load_state_dict(ck["model"])
    dev = torch.device(device) if device is not None else torch.device("cpu")
    return model.to(dev).eval(), {k: v.to(dev) for k, v in ck["norm"].items()}, ck


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, c - h), min(1.0, c + h)


def evaluate(checkpoint, task: str | None = None, num_envs: int = 100, device=None, seed: int = 0,
             replan: int = 8, max_steps: int | None = None, video: str | None = None) -> dict:
    """Closed-loop rollouts of ``checkpoint`` in ``num_envs`` environments at once (floating G1,
    the generator's controllers); success is latched at the first step the task predicate holds."""
    import warp as wp

    import hmg_warp.tasks as tasks
    from hmg_warp.observe import HybridActuator, StateReader
    from hmg_warp.sim import SimCfg

    wp.config.log_level = wp.LOG_WARNING
    ck_task = torch.load(checkpoint, map_location="cpu", weights_only=False)["meta"]["task"]
    task = task or ck_task
    if task != ck_task:
        raise ValueError(f"--task {task}: the checkpoint was trained on {ck_task!r}")
    env = tasks.make(task, num_envs, device, "floating", seed=seed,
                     sim_cfg=SimCfg(nworld=num_envs, device=device, substeps=4, nconmax=128, njmax=512))
    model, norm, ck = load_policy(checkpoint, env.device)
    reader, act = StateReader(env), HybridActuator(env)
    env.rng = np.random.default_rng([seed, EVAL_SEED_TAG])
    env.reset()
    act.reset()
    horizon = ck["cfg"]["horizon"]
    replan = max(1, min(replan, horizon))
    T = max_steps or int(ck["meta"]["max_len"] * 1.25)
    success = torch.zeros(num_envs, dtype=torch.bool, device=env.device)
    gen = torch.Generator(device=env.device).manual_seed(seed)
    frames, t0 = [], time.time()
    renderer = _Video(env, video) if video else None
    chunk = None
    for t in range(T):
        if t % replan == 0:
            o = policy_obs(reader.state(), reader.env_state())
            o = (o - norm["obs_mean"]) / norm["obs_std"]
            a = model.act(o, generator=gen) if isinstance(model, FlowPolicy) else model.act(o)
            chunk = a * norm["act_std"] + norm["act_mean"]
        act.apply_action(chunk[:, t % replan])
        success |= env.success()
        if renderer is not None and t % 2 == 0:
            frames.append(renderer.frame())
    n_ok = int(success.sum())
    lo, hi = wilson_interval(n_ok, num_envs)
    if renderer is not None:
        renderer.save(frames)
    return {"task": task, "trials": num_envs, "successes": n_ok, "success_rate": n_ok / num_envs,
            "ci95": [lo, hi], "steps": T, "seconds": time.time() - t0, "device": str(env.device),
            "checkpoint": str(checkpoint), "seed": seed}


class _Video:
    """Env 0 rendered offscreen with MuJoCo (MUJOCO_GL=egl on a headless machine)."""

    def __init__(self, env, path: str, size=(480, 640)):
        import mujoco

        from hmg_warp.render import tracking_camera

        self.env, self.path = env, path
        self.m = env.mjm
        self.d = mujoco.MjData(self.m)
        self.r = mujoco.Renderer(self.m, *size)
        self.cam = tracking_camera(self.m)

    def frame(self):
        import mujoco

        self.d.qpos[:] = self.env.sim.d.qpos.numpy()[0]
        if self.m.nmocap:
            self.d.mocap_pos[:] = self.env.sim.d.mocap_pos.numpy()[0]
            self.d.mocap_quat[:] = self.env.sim.d.mocap_quat.numpy()[0]
        mujoco.mj_forward(self.m, self.d)
        self.r.update_scene(self.d, self.cam)
        return self.r.render()

    def save(self, frames):
        import imageio.v2 as imageio

        imageio.mimsave(self.path, frames, fps=25, macro_block_size=1)
        self.r.close()
