"""The installed layout: kernels/ and tasks/ import as hmg_warp.kernels / hmg_warp.tasks, and
the public names resolve."""

import importlib
import pathlib

import hmg_warp


def test_layout_maps_into_the_package():
    k = importlib.import_module("hmg_warp.kernels.fk")
    t = importlib.import_module("hmg_warp.tasks")
    root = pathlib.Path(hmg_warp.__file__).resolve().parent.parent
    assert pathlib.Path(k.__file__).resolve().parent == root / "kernels"
    assert pathlib.Path(t.__file__).resolve().parent == root / "tasks"
    assert importlib.util.find_spec("kernels") is None  # no generic top-level name


def test_public_names_resolve():
    for name in hmg_warp.__all__:
        assert getattr(hmg_warp, name) is not None, name
