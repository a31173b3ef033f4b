"""The paper's benchmark table as one command: per task and data source, generate, train, evaluate.

    python -m hmg_warp.experiments table1 --out runs/table1 [--tasks push_button ...] [--cells ...]

Cells (columns): ``source`` (the single source demo), ``hmg`` (HumanoidMimicGen), ``dexmimicgen_plus``
(the baseline), ``no_motion_noise`` and ``no_init_noise`` (the ablations: HMG with that
randomisation off during generation). Every cell writes ``OUT/<task>/<cell>/`` (``data/``,
``policy/``, ``eval.json``) and is skipped when its ``eval.json`` exists, so a stopped run resumes
per cell (generation itself resumes inside a cell). The table goes to ``OUT/table1.md`` and
``OUT/table1.csv`` (success rate and 95% interval per cell, an average row) and, with
matplotlib installed, a bar plot ``OUT/table1.png``.
"""

from __future__ import annotations

import csv
import json
import pathlib
import sys
from dataclasses import dataclass

__all__ = ["Table1Cfg", "table1", "CELLS"]

CELLS = ("source", "hmg", "dexmimicgen_plus", "no_motion_noise", "no_init_noise")


@dataclass
class Table1Cfg:
    out: str = "runs/table1"
    tasks: tuple[str, ...] = ()  # default: every task with a shipped source demo for the embodiment
    cells: tuple[str, ...] = CELLS
    embodiment: str = "floating"
    num_demos: int = 1000
    num_envs: int = 1024
    arch: str = "flow"
    train_steps: int = 20000
    batch_size: int = 1024
    eval_envs: int = 100
    eval_seed: int = 1
    device: str | None = None
    seed: int = 0


def _tasks(cfg: Table1Cfg) -> list[str]:
    import hmg_warp.tasks as tasks
    from hmg_warp.demos import shipped

    known = tasks.names()
    for t in cfg.tasks:
        if t not in known:
            raise ValueError(f"--tasks {t!r}: unknown; tasks are {known}")
    for c in cfg.cells:
        if c not in CELLS:
            raise ValueError(f"--cells {c!r}: unknown; cells are {list(CELLS)}")
    have = [t for t in known if f"{t}_{cfg.embodiment}" in shipped()]
    chosen = list(cfg.tasks) or have
    missing = [t for t in chosen if t not in have]
    if missing:
        raise FileNotFoundError(f"--tasks {missing}: no shipped {cfg.embodiment} source demo; tasks with one: {have}")
    return chosen


def _data(cfg: Table1Cfg, task: str, cell: str, root: pathlib.Path) -> pathlib.Path:
    from hmg_warp.datasets import LeRobotWriter
    from hmg_warp.demos import load
    from hmg_warp.generate import GenerateCfg, generate, source_demo
    from hmg_warp.tasks.benchmark import TASKS

    data = root / "data"
    if cell == "source":
        if not (data / "meta" / "info.json").exists():
            w = LeRobotWriter(data, task, cfg.embodiment, [p.name for p in TASKS[task].placements], 50.0)
            w.write(load(source_demo(task, cfg.embodiment)))
            w.close()
        return data
    gcfg = GenerateCfg(task=task, num_envs=cfg.num_envs, num_demos=cfg.num_demos, out=str(data), device=cfg.device,
                       seed=cfg.seed, embodiment=cfg.embodiment, resume=True,
                       method="dexmimicgen_plus" if cell == "dexmimicgen_plus" else "hmg")
    if cell == "no_motion_noise":
        gcfg.motion_noise = 0.0
    if cell == "no_init_noise":
        gcfg.init_noise = False
    rep = generate(gcfg)[task]
    (root / "generation.json").write_text(json.dumps(rep, indent=2))
    if rep["written"] == 0:
        raise RuntimeError(f"{task}/{cell}: the generator wrote no demo in {rep['attempts']} attempts "
                           f"(failures {rep['failures']})")
    return data


def _cell(cfg: Table1Cfg, task: str, cell: str, root: pathlib.Path) -> dict:
    from hmg_warp.bc import PolicyCfg, evaluate, train

    done = root / "eval.json"
    if done.exists():
        return json.loads(done.read_text())
    root.mkdir(parents=True, exist_ok=True)
    try:
        data = _data(cfg, task, cell, root)
    except RuntimeError as e:  # no data: the policy cannot be trained; the cell scores 0
        rep = {"task": task, "cell": cell, "trials": 0, "successes": 0, "success_rate": 0.0, "ci95": [0.0, 0.0],
               "note": str(e)}
        done.write_text(json.dumps(rep, indent=2))
        return rep
    pol = root / "policy"
    if not (pol / "train.json").exists():
        train(PolicyCfg(data=str(data), out=str(pol), arch=cfg.arch, steps=cfg.train_steps, batch_size=cfg.batch_size,
                        seed=cfg.seed, device=cfg.device))
    rep = evaluate(pol / "policy.pt", task, cfg.eval_envs, cfg.device, seed=cfg.eval_seed)
    rep.update(cell=cell, train=json.loads((pol / "train.json").read_text()))
    done.write_text(json.dumps(rep, indent=2))
    return rep


def table1(cfg: Table1Cfg) -> dict:
    """Run (or resume) every cell; write the table; returns {task: {cell: eval report}}."""
    out = pathlib.Path(cfg.out)
    tasks_ = _tasks(cfg)
    res = {t: {} for t in tasks_}
    for t in tasks_:
        for c in cfg.cells:
            res[t][c] = _cell(cfg, t, c, out / t / c)
            r = res[t][c]
            print(f"{t} / {c}: {r['successes']}/{r['trials']} = {100 * r['success_rate']:.0f}%", flush=True)
    _write_table(out, res, list(cfg.cells))
    return res


def _write_table(out: pathlib.Path, res: dict, cells: list[str]):
    fmt = lambda r: f"{r['success_rate']:.2f} ({r['ci95'][0]:.2f}-{r['ci95'][1]:.2f})"  # noqa: E731
    lines = ["| task | " + " | ".join(cells) + " |", "| --- |" + " --- |" * len(cells)]
    for t, row in res.items():
        lines.append(f"| {t} | " + " | ".join(fmt(row[c]) for c in cells) + " |")
    avg = {c: sum(res[t][c]["success_rate"] for t in res) / max(len(res), 1) for c in cells}
    lines.append("| **average** | " + " | ".join(f"**{avg[c]:.2f}**" for c in cells) + " |")
    trials = sorted({r["trials"] for row in res.values() for r in row.values()})
    lines += ["", f"Policy success rate (95% Wilson interval), {trials} closed-loop trials per cell."]
    (out / "table1.md").write_text("\n".join(lines) + "\n")
    with open(out / "table1.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "cell", "successes", "trials", "success_rate", "ci95_lo", "ci95_hi"])
        for t, row in res.items():
            for c in cells:
                r = row[c]
                w.writerow([t, c, r["successes"], r["trials"], r["success_rate"], r["ci95"][0], r["ci95"][1]])
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("table1: matplotlib is not installed; no bar plot (pip install matplotlib)", file=sys.stderr)
        return
    import numpy as np

    x = np.arange(len(res))
    wdt = 0.8 / len(cells)
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(res)), 3.5))
    for i, c in enumerate(cells):
        ax.bar(x + i * wdt, [res[t][c]["success_rate"] for t in res], wdt, label=c)
    ax.set_xticks(x + 0.4 - wdt / 2, list(res), rotation=20)
    ax.set_ylabel("policy success")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "table1.png", dpi=120)


def main(argv=None):
    import tyro

    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] != "table1":
        print("usage: python -m hmg_warp.experiments table1 [--out DIR] [--tasks ...] [--cells ...]", file=sys.stderr)
        raise SystemExit(2)
    cfg = tyro.cli(Table1Cfg, args=argv[1:])
    try:
        table1(cfg)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print((pathlib.Path(cfg.out) / "table1.md").read_text())


if __name__ == "__main__":
    main()
