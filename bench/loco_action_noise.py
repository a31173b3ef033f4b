"""How much training-time action noise disturbs the leg policy's yaw rate (issue 3).

    python bench/loco_action_noise.py [--reps 3] [--steps 600] [--device cpu] [--out noise.json]

The shipped policy and its checkpoint's per-joint action std (the committed result is it849's,
from git history at 7585082; it974's std is capped at 0.5 in training): envs in four groups act
with the mean actions (the baseline of the same run), the std capped at 0.5 and at 0.3, and the
checkpoint's std, under six fixed commands (vx 0 / 0.5, yaw rate 0 / +-0.5 / +-1). After a 2 s
settle, each command reports the mean measured yaw rate, its instantaneous spread and the mean
abs error of 1 s window means.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CMDS = [[0.0, 0.0, -1.0, 0.76], [0.0, 0.0, 1.0, 0.76], [0.0, 0.0, 0.0, 0.76],
        [0.5, 0.0, 0.5, 0.76], [0.5, 0.0, -0.5, 0.76], [0.5, 0.0, 0.0, 0.76]]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--checkpoint", default=str(ROOT / "train/checkpoints/g1_locomotion_it2349.pt"))
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    from hmg_warp.locomotion import SHIPPED_POLICY, LocomotionPolicy
    from hmg_warp.tasks.locomotion import LocomotionCfg, LocomotionEnv

    std = torch.load(args.checkpoint, map_location="cpu", weights_only=False)["actor_state_dict"]["distribution.std_param"]
    conds = {"mean": torch.zeros(12), "cap0.5": std.clamp(max=0.5), "cap0.3": std.clamp(max=0.3), "checkpoint_std": std}
    cmds = torch.tensor(CMDS)
    per = len(cmds) * args.reps
    n = len(conds) * per
    level = json.loads(SHIPPED_POLICY.with_suffix(".json").read_text()).get("curriculum_level", 0.0)
    env = LocomotionEnv(LocomotionCfg(num_envs=n, device=args.device, seed=3, curriculum=False, curriculum_start=level,
                                      payload_kg=(1.0, 1.0), command_s=(1e9, 1e9), episode_s=30.0))
    dev = env.device
    pol = LocomotionPolicy(env.robot, n, dev, SHIPPED_POLICY)
    idx = torch.arange(n, device=dev)
    cond_of, cmd_of = idx // per, idx % len(cmds)
    cmd = cmds.to(dev)[cmd_of]
    noise = torch.stack(list(conds.values())).to(dev)[cond_of]
    g = torch.Generator(device=dev).manual_seed(0)
    fell = torch.zeros(n, dtype=torch.bool, device=dev)
    yaw = []
    pol.reset()
    for t in range(args.steps):
        env.command = cmd.clone()
        a = (pol.act(env.qpos, env.qvel, env.command) - env.layout.leg_default) / env.layout.action_scale
        _, _, done, ex = env.step(a + noise * torch.randn(a.shape, generator=g, device=dev))
        fell |= done & ~ex["time_outs"]
        if t >= 100:
            yaw.append(env.errors_signed[:, 2] + cmd[:, 2])  # the measured world yaw rate
    y = torch.stack(yaw)
    win = y[: y.shape[0] // 50 * 50].reshape(-1, 50, n).mean(1)  # 1 s window means
    res = {"device": str(dev), "checkpoint": args.checkpoint, "envs": n, "seconds_scored": y.shape[0] * env.dt,
           "checkpoint_std": std.tolist(), "conditions": {}}
    for ci, name in enumerate(conds):
        rows = []
        for k, c in enumerate(CMDS):
            s = (cond_of == ci) & (cmd_of == k) & ~fell
            rows.append({"command": c, "mean_yaw_rate": float(y[:, s].mean()), "yaw_rate_spread": float(y[:, s].std()),
                         "window_abs_err": float((win[:, s] - c[2]).abs().mean())} if s.any() else {"command": c})
        res["conditions"][name] = {"falls": int(fell[cond_of == ci].sum()), "per_command": rows}
        print(f"{name}: falls {res['conditions'][name]['falls']}/{per}")
        for r in rows:
            if "mean_yaw_rate" in r:
                print(f"   cmd {r['command']}: yaw rate {r['mean_yaw_rate']:+.3f}, spread {r['yaw_rate_spread']:.3f}, "
                      f"1 s window |err| {r['window_abs_err']:.3f}")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
