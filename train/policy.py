"""Train a behaviour-cloning policy on a generated dataset, and evaluate it closed-loop.

    python train/policy.py --data data/push_button --out runs/pb_flow --arch flow
    python train/policy.py eval --checkpoint runs/pb_flow/policy.pt --num-envs 100 [--video pb.mp4]

The dataset is read from its files (LeRobot v3, as written by `python -m hmg_warp.generate`);
see `hmg_warp.bc` for the observation, the action chunks and the two policies (flow, mlp).
Evaluation runs every trial at once on the sim's device and prints the success rate with a
95% confidence interval (a JSON report with --json-out).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass

import tyro

from hmg_warp.bc import PolicyCfg, evaluate, train


@dataclass
class Eval:
    checkpoint: str
    task: str | None = None  # default: the checkpoint's task
    num_envs: int = 100
    device: str | None = None
    seed: int = 0
    replan: int = 8  # actions executed per predicted chunk
    max_steps: int | None = None  # default: 1.25 x the longest training episode
    video: str | None = None  # mp4 of env 0 (MUJOCO_GL=egl on a headless machine)
    json_out: str | None = None


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "eval":
        cmd = tyro.cli(Eval, args=argv[1:])
    else:
        cmd = tyro.cli(PolicyCfg, args=argv[1:] if argv and argv[0] == "train" else argv)
    try:
        if isinstance(cmd, Eval):
            if cmd.num_envs < 1:
                raise ValueError(f"--num-envs {cmd.num_envs}: must be >= 1")
            rep = evaluate(cmd.checkpoint, cmd.task, cmd.num_envs, cmd.device, cmd.seed, cmd.replan, cmd.max_steps,
                           cmd.video)
            lo, hi = rep["ci95"]
            print(f"{rep['task']}: {rep['successes']}/{rep['trials']} successful = {100 * rep['success_rate']:.1f}% "
                  f"(95% CI {100 * lo:.1f}-{100 * hi:.1f}%) in {rep['seconds']:.1f}s on {rep['device']}")
            if cmd.json_out:
                with open(cmd.json_out, "w") as f:
                    json.dump(rep, f, indent=2)
        else:
            rep = train(cmd)
            print(f"trained {cmd.arch} on {rep['num_episodes']} episodes ({rep['num_frames']} frames): loss "
                  f"{rep['first_loss']:.4f} -> {rep['last_loss']:.4f} in {rep['seconds']:.0f}s on {rep['device']}; "
                  f"{rep['checkpoint']}")
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    return rep


if __name__ == "__main__":
    main()
