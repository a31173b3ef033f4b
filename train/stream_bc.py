"""Behaviour cloning from demonstrations as they are generated, in one process.

    python train/stream_bc.py --task push_button --num-envs 4096 --batches 20

`hmg_warp.generate.stream` yields successful episodes as their envs finish (at least
`--num-envs` at a time), as torch tensors on the generator's device; this trains an MLP policy (state + prop poses -> action) on them with no
dataset on disk and no host round trip. A small run on the CPU:

    python train/stream_bc.py --num-envs 2 --batches 1 --device cpu
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hmg_warp.generate import GenerateCfg, stream


@dataclass
class Args:
    task: str = "push_button"
    num_envs: int = 64
    batches: int = 4
    device: str | None = None
    epochs_per_batch: int = 50
    minibatch: int = 4096
    lr: float = 1e-3
    seed: int = 0
    save: str | None = None  # write the trained MLP here (torch.save)


def train(episodes, a: Args):
    """Fit the MLP on an iterable of episode groups (``stream``'s dicts); returns it."""
    torch.manual_seed(a.seed)
    net, opt, norm = None, None, None
    for b, ep in enumerate(episodes):
        n = ep["action"].shape[0]
        if n == 0:
            print(f"group {b}: no successful episode")
            continue
        # Each episode's own frames (past its end the robot only stands).
        own = torch.arange(ep["action"].shape[1], device=ep["action"].device)[None] < ep["episode_length"][:, None]
        x = torch.cat([ep["observation.state"], ep["observation.environment_state"]], -1)[own].float()
        y = ep["action"][own].float()
        if net is None:
            mu, sd = x.mean(0), x.std(0).clamp(min=1e-3)
            norm = (mu, sd)
            net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ELU(), torch.nn.Linear(256, 256),
                                      torch.nn.ELU(), torch.nn.Linear(256, y.shape[1])).to(x.device)
            opt = torch.optim.Adam(net.parameters(), lr=a.lr)
        xn = (x - norm[0]) / norm[1]
        for _ in range(a.epochs_per_batch):
            idx = torch.randint(0, len(xn), (min(a.minibatch, len(xn)),), device=xn.device)
            loss = torch.nn.functional.mse_loss(net(xn[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            full = torch.nn.functional.mse_loss(net(xn), y).item()
        print(f"group {b}: {n} episodes, {len(x)} frames on {x.device}, action MSE {full:.5f}", flush=True)
    if a.save and net is not None:
        torch.save({"model": net.state_dict(), "mean": norm[0], "std": norm[1]}, a.save)
    return net


def main(a: Args):
    cfg = GenerateCfg(task=a.task, num_envs=a.num_envs, device=a.device, seed=a.seed, progress=False)
    return train(stream(cfg, num_batches=a.batches), a)


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
