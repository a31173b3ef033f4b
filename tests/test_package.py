"""The installed layout: kernels/ and tasks/ import as hmg_warp.kernels / hmg_warp.tasks, and
the public names resolve."""

import importlib
import pathlib
import subprocess
import sys

import hmg_warp


def test_layout_maps_into_the_package():
    k = importlib.import_module("hmg_warp.kernels.fk")
    t = importlib.import_module("hmg_warp.tasks")
    root = pathlib.Path(hmg_warp.__file__).resolve().parent.parent
    assert pathlib.Path(k.__file__).resolve().parent == root / "kernels"
    assert pathlib.Path(t.__file__).resolve().parent == root / "tasks"
    # No generic top-level name from the installed package (outside the source tree's cwd).
    probe = "import importlib.util as u; print(u.find_spec('kernels') is None and u.find_spec('tasks') is None)"
    out = subprocess.run([sys.executable, "-c", probe], cwd="/", capture_output=True, text=True)
    assert out.stdout.strip() == "True", out.stderr


def test_public_names_resolve():
    for name in hmg_warp.__all__:
        assert getattr(hmg_warp, name) is not None, name


def test_the_generate_cli_runs_on_one_openmp_thread():
    """``python -m hmg_warp.generate`` sets OMP_NUM_THREADS=1 before numpy and torch load (the
    host work ran 1.76x slower on 16 threads), unless the user set it."""
    import os

    code = ("import runpy, sys\nsys.argv = ['generate', '--help']\n"
            "try:\n    runpy.run_module('hmg_warp.generate', run_name='__main__', alter_sys=True)\nexcept SystemExit:\n    pass\n"
            "import torch\nprint('threads', torch.get_num_threads())")
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[-1] == "threads 1", out[-500:]
    env["OMP_NUM_THREADS"] = "2"  # torch takes at most the cores
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[-1] == f"threads {min(2, os.cpu_count())}", out[-500:]
