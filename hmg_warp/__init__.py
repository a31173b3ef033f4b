"""hmg_warp: HumanoidMimicGen on NVIDIA Warp, mujoco-warp and Newton.

Quaternions are wxyz (MuJoCo's order) everywhere in hmg_warp.
"""

from __future__ import annotations

import importlib.util as _ilu
import pathlib as _pl
import sys as _sys

__version__ = "0.1.0"


def _map_source_tree():
    """Run from a checkout without installing (PYTHONPATH=.): map kernels/ and tasks/ to
    hmg_warp.kernels and hmg_warp.tasks, as the installed package's package-dir does."""
    root = _pl.Path(__file__).resolve().parent.parent
    for sub in ("kernels", "tasks"):
        name = f"{__name__}.{sub}"
        if name in _sys.modules or (_pl.Path(__file__).parent / sub).is_dir():
            continue
        try:
            if _ilu.find_spec(name) is not None:
                continue
        except ModuleNotFoundError:
            pass
        init = root / sub / "__init__.py"
        if init.is_file():
            spec = _ilu.spec_from_file_location(name, init, submodule_search_locations=[str(init.parent)])
            mod = _ilu.module_from_spec(spec)
            _sys.modules[name] = mod
            globals()[sub] = mod  # hmg_warp.kernels as an attribute too, as an import of a subpackage binds it
            spec.loader.exec_module(mod)


_map_source_tree()

# The public surface, imported lazily so that `import hmg_warp` stays cheap.
_PUBLIC = {
    "G1": "hmg_warp.robot", "g1_dir": "hmg_warp.assets", "g1_scene": "hmg_warp.scene",
    "Sim": "hmg_warp.sim", "SimCfg": "hmg_warp.sim", "FloatingBaseController": "hmg_warp.control",
    "Kinematics": "hmg_warp.kinematics", "fk": "hmg_warp.kinematics", "fk_sites": "hmg_warp.kinematics",
    "site_jacobians": "hmg_warp.kinematics", "fit_spheres": "hmg_warp.spheres",
    "robot_spheres": "hmg_warp.spheres", "object_spheres": "hmg_warp.spheres",
    "SphereCollision": "hmg_warp.collision", "World": "hmg_warp.collision",
    "WholeBodyIK": "hmg_warp.ik", "IKCfg": "hmg_warp.ik", "LocomotionPolicy": "hmg_warp.locomotion",
}
__all__ = sorted(_PUBLIC)


def __getattr__(name):
    if name in _PUBLIC:
        import importlib

        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'hmg_warp' has no attribute {name!r}")
