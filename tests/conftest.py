"""Shared fixtures. Every Warp test runs on the CPU device; GPU tests skip without CUDA."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering (Mesa's software EGL); before mujoco loads

import numpy as np
import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no banner, no module-load lines
wp.init()

CPU = "cpu"


def has_cuda() -> bool:
    return wp.get_cuda_device_count() > 0


requires_cuda = pytest.mark.skipif(not has_cuda(), reason="needs a CUDA device")


@pytest.fixture(scope="session")
def g1_legged():
    from hmg_warp.robot import G1

    return G1("legged")


@pytest.fixture(scope="session")
def g1_floating():
    from hmg_warp.robot import G1

    return G1("floating")


@pytest.fixture(params=["legged", "floating"])
def g1(request, g1_legged, g1_floating):
    return g1_legged if request.param == "legged" else g1_floating


def random_qpos(robot, n: int, seed: int = 0) -> np.ndarray:
    """n configurations uniform within joint limits; random base pose and orientation."""
    rng = np.random.default_rng(seed)
    m = robot.model
    lo, hi = robot.joint_limits()
    q = np.tile(m.qpos0, (n, 1))
    lim = np.isfinite(lo)
    assert lim.sum() >= 17, "joint limits not found: the random configurations would not vary"
    q[:, lim] = rng.uniform(lo[lim], hi[lim], size=(n, int(lim.sum())))
    if robot.embodiment == "legged":
        q[:, 0:3] = rng.uniform(-2.0, 2.0, (n, 3))
        quat = rng.normal(size=(n, 4))
        q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    else:
        adr = robot.group_qpos["base"]
        q[:, adr] = rng.uniform(-2.0, 2.0, (n, len(adr)))
        q[:, adr[3]] = rng.uniform(-np.pi, np.pi, n)
    return q


@pytest.fixture(autouse=True)
def _no_fetch(monkeypatch):
    # Tests never download: the Makefile fetched the G1 before pytest started.
    monkeypatch.delenv("HMG_ASSET_FETCH", raising=False)
    yield


