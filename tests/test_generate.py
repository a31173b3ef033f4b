"""The generator: pose transforms against MuJoCo, and a small generation run on the CPU."""

import mujoco
import numpy as np
import pytest
import torch

from hmg_warp.generate import GenerateCfg, generate
from hmg_warp.poses import mats_to_quat, transform_poses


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


def test_mats_to_quat_matches_mujoco():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(64, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    mats = np.stack([np.array([mujoco.mju_quat2Mat(m := np.zeros(9), qq), m][1]) for qq in q])
    got = mats_to_quat(mats)
    np.testing.assert_allclose(np.abs((got * q).sum(1)), 1.0, atol=1e-9)  # same rotation (q ~ -q)


def test_generate_push_button_on_cpu(tmp_path):
    from hmg_warp.demos import load

    out = tmp_path / "gen.hdf5"
    rep = generate(GenerateCfg(demo="demos/push_button_floating.hdf5", num_envs=2, device="cpu", out=str(out),
                               base_samples=32, arm_samples=16, seed=1))
    assert rep["kept"] >= 1, rep
    demos = load(out)
    assert len(demos) == rep["kept"] and demos[0].task == "push_button"
    # A new layout: the panel is not where the source had it.
    src = load("demos/push_button_floating.hdf5")[0]
    assert np.abs(demos[0].objects["button_panel"][0, :2] - src.objects["button_panel"][0, :2]).max() > 1e-3


def test_generate_rejects_a_legged_demo(tmp_path):
    from hmg_warp.demos import load, save

    d = load("demos/push_button_floating.hdf5")[0]
    d.embodiment = "legged"
    d.joint_pos = np.zeros((d.num_samples, 29))
    d.joint_vel = np.zeros((d.num_samples, 29))
    save(tmp_path / "legged.hdf5", [d])
    with pytest.raises(NotImplementedError, match="leg policy"):
        generate(GenerateCfg(demo=str(tmp_path / "legged.hdf5"), num_envs=1, device="cpu"))
