"""Policy learning: dataset reader, a few training steps lower the loss, closed-loop eval runs."""

import importlib.util
import json
import sys

import numpy as np
import pytest
import torch

from hmg_warp.bc import PolicyCfg, load_dataset, policy_obs, train, wilson_interval
from hmg_warp.datasets import LeRobotWriter
from hmg_warp.demos import load


def _cli():
    spec = importlib.util.spec_from_file_location("train_policy", "train/policy.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["train_policy"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The shipped push_button source demo (a recorded, successful episode) and a shifted
    copy, written as a LeRobot dataset."""
    import copy

    root = tmp_path_factory.mktemp("ds")
    d = load("demos/push_button_floating.hdf5")[0]
    e = copy.deepcopy(d)
    e.upper_body = e.upper_body + 0.01
    w = LeRobotWriter(root, "push_button", "floating", ["button_panel"], 50.0)
    w.write([d, e])
    return root, d


def test_policy_obs_is_in_the_heading_frame():
    """Moving and turning the whole scene about z leaves the features unchanged."""
    rng = np.random.default_rng(0)
    state = torch.as_tensor(rng.normal(size=(4, 52)), dtype=torch.float32)
    env = torch.as_tensor(rng.normal(size=(4, 14)), dtype=torch.float32)
    for k in (38, 45):
        state[:, k + 3:k + 7] /= state[:, k + 3:k + 7].norm(dim=1, keepdim=True)
    for k in (0, 7):
        env[:, k + 3:k + 7] /= env[:, k + 3:k + 7].norm(dim=1, keepdim=True)
    a, dx, dy = 0.7, 1.5, -2.0
    c, s = np.cos(a), np.sin(a)
    qz = torch.tensor([np.cos(a / 2), 0, 0, np.sin(a / 2)], dtype=torch.float32).expand(4, 4)
    from hmg_warp.poses import quat_mul

    def move(p):  # (4, 7) world pose
        x, y = p[:, 0].clone(), p[:, 1].clone()
        out = p.clone()
        out[:, 0], out[:, 1] = c * x - s * y + dx, s * x + c * y + dy
        out[:, 3:] = quat_mul(qz, p[:, 3:])
        return out

    s2, e2 = state.clone(), env.clone()
    bx, by = state[:, 34].clone(), state[:, 35].clone()
    s2[:, 34], s2[:, 35] = c * bx - s * by + dx, s * bx + c * by + dy
    s2[:, 36] = state[:, 36] + a
    for k in (38, 45):
        s2[:, k:k + 7] = move(state[:, k:k + 7])
    for k in (0, 7):
        e2[:, k:k + 7] = move(env[:, k:k + 7])
    f1, f2 = policy_obs(state, env), policy_obs(s2, e2)
    assert f1.shape == (4, 35 + 7 * 4)
    torch.testing.assert_close(f1, f2, atol=1e-4, rtol=1e-4)


def test_dataset_reader_chunks(dataset):
    root, d = dataset
    data = load_dataset(root, horizon=4)
    T = d.num_samples
    assert data["num_episodes"] == 2 and data["obs"].shape[0] == 2 * T and data["max_len"] == T
    act = np.c_[d.upper_body, d.base_command, d.hands].astype(np.float32)
    np.testing.assert_array_equal(data["chunk"][0], act[0:4])
    np.testing.assert_array_equal(data["chunk"][T - 1], np.repeat(act[T - 1:T], 4, 0))  # padded inside its episode
    np.testing.assert_allclose(data["chunk"][T, 0, :17], act[0, :17] + 0.01, atol=1e-6)


@pytest.mark.parametrize("arch", ["mlp", "flow"])
def test_training_lowers_the_loss(dataset, tmp_path, arch):
    root, _ = dataset
    rep = train(PolicyCfg(data=str(root), out=str(tmp_path / arch), arch=arch, steps=150, batch_size=256, width=128,
                          depth=2, horizon=8, device="cpu", lr=1e-3))
    # Flow matching's loss has a floor (the noise it starts from); regression goes towards zero.
    assert rep["last_loss"] < (0.7 if arch == "flow" else 0.6) * rep["first_loss"], rep
    assert (tmp_path / arch / "policy.pt").is_file() and any((tmp_path / arch).glob("events.out.tfevents.*"))


def test_eval_runs_end_to_end(dataset, tmp_path, capsys):
    root, _ = dataset
    cli = _cli()
    cli.main(["--data", str(root), "--out", str(tmp_path / "p"), "--arch", "mlp", "--steps", "30", "--width", "64",
              "--depth", "1", "--horizon", "8", "--device", "cpu"])
    ck = tmp_path / "p" / "policy.pt"
    rep = cli.main(["eval", "--checkpoint", str(ck), "--num-envs", "2", "--device", "cpu", "--max-steps", "40",
                    "--json-out", str(tmp_path / "eval.json")])
    assert rep["trials"] == 2 and 0 <= rep["success_rate"] <= 1 and rep["steps"] == 40
    assert json.loads((tmp_path / "eval.json").read_text())["ci95"] == rep["ci95"]
    assert "95% CI" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        cli.main(["eval", "--checkpoint", str(ck), "--task", "box_lift", "--device", "cpu"])


def test_wilson_interval():
    lo, hi = wilson_interval(89, 100)
    assert 0.81 < lo < 0.82 and 0.93 < hi < 0.95
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0


def test_table1_runs_resumes_and_writes_the_table(tmp_path):
    from hmg_warp.experiments import Table1Cfg, main, table1

    cfg = Table1Cfg(out=str(tmp_path), tasks=("push_button",), cells=("source", "hmg"), num_demos=1, num_envs=2,
                    train_steps=20, batch_size=128, eval_envs=2, device="cpu", arch="mlp")
    res = table1(cfg)
    assert set(res["push_button"]) == {"source", "hmg"} and res["push_button"]["hmg"]["trials"] == 2
    md = (tmp_path / "table1.md").read_text()
    assert "| push_button |" in md and "average" in md
    rows = (tmp_path / "table1.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("task,cell")
    stamp = (tmp_path / "push_button" / "hmg" / "eval.json").stat().st_mtime_ns
    table1(cfg)  # every cell done: nothing is recomputed
    assert (tmp_path / "push_button" / "hmg" / "eval.json").stat().st_mtime_ns == stamp
    with pytest.raises(SystemExit) as e:
        main(["table1", "--out", str(tmp_path), "--tasks", "box_lift_floor", "--embodiment", "legged"])  # no legged demo
    assert e.value.code == 2
