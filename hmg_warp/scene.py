"""Scenes: the G1 on a floor (the task scenes of hmg_warp.tasks add props to this)."""

from __future__ import annotations

import mujoco

from hmg_warp.robot import G1

__all__ = ["g1_scene_spec", "g1_scene", "strip_visual_meshes"]


def g1_scene_spec(robot: G1) -> mujoco.MjSpec:
    """A copy of the robot's spec with a floor plane, a light and the ``stand`` keyframe."""
    spec = robot.spec.copy()
    spec.modelname = f"{robot.spec.modelname}_scene"
    spec.visual.headlight.ambient = [0.4, 0.4, 0.4]
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 720
    tex = spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                           builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=300, height=300,
                           rgb1=[0.25, 0.27, 0.30], rgb2=[0.32, 0.34, 0.37])
    del tex
    spec.add_material(name="floor", texrepeat=[5, 5], reflectance=0.1).textures[
        mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    floor = spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE,
                                    size=[0.0, 0.0, 0.05], material="floor")
    floor.contype, floor.conaffinity, floor.condim = 1, 1, 3
    spec.worldbody.add_light(name="sun", pos=[0, 0, 4], dir=[0, 0, -1], castshadow=False)
    return spec


def g1_scene(robot: G1) -> mujoco.MjModel:
    """The compiled G1-on-a-floor scene."""
    return g1_scene_spec(robot).compile()


def strip_visual_meshes(spec: mujoco.MjSpec) -> mujoco.MjSpec:
    """Delete, in place, the mesh geoms that collide with nothing and every mesh: what is left
    simulates the same (the G1's links carry explicit inertials) in 0.4 MB instead of 71 MB, so
    thousands of per-world MuJoCo models fit in memory. Returns ``spec``."""
    for g in list(spec.geoms):
        if g.type == mujoco.mjtGeom.mjGEOM_MESH and g.contype == 0 and g.conaffinity == 0:
            spec.delete(g)
    if any(g.type == mujoco.mjtGeom.mjGEOM_MESH for g in spec.geoms):
        raise ValueError("spec: a colliding geom uses a mesh; its meshes cannot be stripped")
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    return spec
