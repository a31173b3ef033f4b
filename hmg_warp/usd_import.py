"""USD props into a MuJoCo ``MjSpec``: rigid bodies, primitive and mesh shapes, masses, physics
materials, prismatic/revolute joints with limits and spring drives.

    body = add_usd(spec, "assets_usd/box.usda", name="box", pos=(0.6, 0, 0.72))

The default prim becomes one body (a free joint when it has ``UsdPhysics.RigidBodyAPI`` and
``fixed`` is not set; a static body otherwise). Gprims with ``CollisionAPI`` become colliding
geoms; the rest are visual only (no contacts, no mass). A rigid body's ``MassAPI`` mass is
spread over its colliding geoms by volume. Nested rigid bodies become child bodies, attached by
the ``PrismaticJoint``/``RevoluteJoint`` that names them as body1 (limits, ``DriveAPI``
stiffness/damping/target as a joint spring). This reads what :mod:`hmg_warp.props` writes and
the common UsdPhysics subset around it; anything else raises a clear error.
"""

from __future__ import annotations

import pathlib

import mujoco
import numpy as np

__all__ = ["add_usd"]

_SHAPES = ("Cube", "Sphere", "Cylinder", "Capsule", "Mesh")


def _mat_parts(m):
    """Gf.Matrix4d (row-vector convention) -> (pos (3,), quat wxyz (4,), scale (3,))."""
    a = np.array(m, dtype=np.float64)  # rows: x, y, z axes, translation
    R = a[:3, :3].T  # column-vector rotation*scale
    scale = np.linalg.norm(R, axis=0)
    R = R / np.where(scale > 0, scale, 1.0)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R.reshape(-1))
    return a[3, :3].copy(), q, scale


def _friction(prim):
    from pxr import UsdPhysics, UsdShade

    mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial("physics")
    if mat and mat.GetPrim().HasAPI(UsdPhysics.MaterialAPI):
        f = UsdPhysics.MaterialAPI(mat.GetPrim()).GetDynamicFrictionAttr().Get()
        if f is not None:
            return float(f)
    return None


def _color(prim):
    from pxr import UsdGeom

    c = UsdGeom.Gprim(prim).GetDisplayColorAttr().Get()
    return [float(c[0][0]), float(c[0][1]), float(c[0][2]), 1.0] if c else None


def _add_shape(spec, body, prim, rel, name, collide):
    """One geom (and its mesh asset) in ``body`` at transform ``rel`` (of prim w.r.t. the body)."""
    from pxr import UsdGeom

    pos, quat, scale = _mat_parts(rel)
    t = prim.GetTypeName()
    g = body.add_geom(name=name, pos=pos.tolist(), quat=quat.tolist())
    if t == "Cube":
        size = float(UsdGeom.Cube(prim).GetSizeAttr().Get() or 2.0)
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = (0.5 * size * scale).tolist()
        vol = float(np.prod(size * scale))
    elif t == "Sphere":
        r = float(UsdGeom.Sphere(prim).GetRadiusAttr().Get()) * float(scale.max())
        g.type = mujoco.mjtGeom.mjGEOM_SPHERE
        g.size = [r, 0, 0]
        vol = 4.0 / 3.0 * np.pi * r ** 3
    elif t in ("Cylinder", "Capsule"):
        api = UsdGeom.Cylinder(prim) if t == "Cylinder" else UsdGeom.Capsule(prim)
        r = float(api.GetRadiusAttr().Get())
        h = float(api.GetHeightAttr().Get())
        axis = str(api.GetAxisAttr().Get() or "Z")
        # MuJoCo's cylinders and capsules lie along their local z: rotate the geom onto the axis.
        turn = {"X": [0.7071068, 0.0, 0.7071068, 0.0], "Y": [0.7071068, -0.7071068, 0.0, 0.0],
                "Z": [1.0, 0.0, 0.0, 0.0]}[axis]
        qq = np.zeros(4)
        mujoco.mju_mulQuat(qq, quat, np.array(turn))
        g.quat = qq.tolist()
        g.type = mujoco.mjtGeom.mjGEOM_CYLINDER if t == "Cylinder" else mujoco.mjtGeom.mjGEOM_CAPSULE
        g.size = [r, 0.5 * h, 0]
        vol = np.pi * r * r * h + (4.0 / 3.0 * np.pi * r ** 3 if t == "Capsule" else 0.0)
    elif t == "Mesh":
        mesh = UsdGeom.Mesh(prim)
        pts = np.array(mesh.GetPointsAttr().Get(), dtype=np.float64) * scale
        counts = np.array(mesh.GetFaceVertexCountsAttr().Get(), dtype=np.int64)
        idx = np.array(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64)
        faces, k = [], 0
        for c in counts:  # fan-triangulate polygons (a loop over faces of one asset, not over envs)
            faces += [[idx[k], idx[k + i], idx[k + i + 1]] for i in range(1, c - 1)]
            k += c
        mname = f"{name}_mesh"
        spec.add_mesh(name=mname, uservert=pts.reshape(-1).tolist(), userface=np.array(faces).reshape(-1).tolist())
        g.type = mujoco.mjtGeom.mjGEOM_MESH
        g.meshname = mname
        vol = 0.0
    else:  # pragma: no cover - filtered by the caller
        raise ValueError(f"{prim.GetPath()}: unsupported shape {t}")
    rgba = _color(prim)
    if rgba:
        g.rgba = rgba
    if collide:
        g.contype, g.conaffinity, g.condim = 1, 1, 3
        f = _friction(prim)
        if f is not None:
            g.friction = [f, 0.005, 0.0001]
            g.priority = 1  # the prop's material decides against the floor (MuJoCo takes the max otherwise)
    else:
        g.contype = g.conaffinity = 0
        g.group = 2
        g.density = 0.0
        g.mass = 0.0
    return g, (vol if collide else 0.0)


def _build(spec, body, root, stage, rigid_roots, joints, prefix):
    """Geoms of ``root``'s subtree (stopping at nested rigid bodies) into ``body``; nested
    rigid bodies become child bodies."""
    from pxr import Usd, UsdGeom, UsdPhysics

    cache = UsdGeom.XformCache()
    geoms = []
    children = []
    prims = list(Usd.PrimRange(root))[1:]
    skip = set()
    for prim in prims:
        path = prim.GetPath()
        if any(path.HasPrefix(s) for s in skip):
            continue
        if prim.HasAPI(UsdPhysics.RigidBodyAPI):
            skip.add(path)
            children.append(prim)
            continue
        if prim.GetTypeName() in _SHAPES:
            rel, _ = cache.ComputeRelativeTransform(prim, root)
            collide = prim.HasAPI(UsdPhysics.CollisionAPI)
            geoms.append(_add_shape(spec, body, prim, rel, f"{prefix}_{prim.GetName()}", collide))
    # Mass over the colliding geoms by volume.
    mass_api = UsdPhysics.MassAPI(root) if root.HasAPI(UsdPhysics.MassAPI) else None
    mass = mass_api.GetMassAttr().Get() if mass_api else None
    vols = np.array([v for _, v in geoms])
    if mass is not None and vols.sum() > 0:
        for (g, v) in geoms:
            if v > 0:
                g.mass = float(mass) * v / vols.sum()
                g.density = 0.0
    for child in children:
        rel, _ = cache.ComputeRelativeTransform(child, root)
        pos, quat, _ = _mat_parts(rel)
        name = f"{prefix}_{child.GetName()}"
        cb = body.add_body(name=name, pos=pos.tolist(), quat=quat.tolist())
        joint = joints.get(str(child.GetPath()))
        if joint is None:
            raise ValueError(f"{child.GetPath()}: a nested rigid body needs a Prismatic/Revolute joint "
                             "naming it as body1 (a weld is the parent's geometry instead)")
        _add_joint(cb, joint, name)
        _build(spec, cb, child, stage, rigid_roots, joints, prefix)


def _add_joint(body, joint, name):
    from pxr import UsdPhysics

    prim = joint.GetPrim()
    t = prim.GetTypeName()
    axis = {"X": [1, 0, 0], "Y": [0, 1, 0], "Z": [0, 0, 1]}[str(joint.GetAxisAttr().Get() or "X")]
    j = body.add_joint(name=f"{name}_joint", axis=axis)
    j.type = mujoco.mjtJoint.mjJNT_SLIDE if t == "PhysicsPrismaticJoint" else mujoco.mjtJoint.mjJNT_HINGE
    lo, hi = joint.GetLowerLimitAttr().Get(), joint.GetUpperLimitAttr().Get()
    if lo is not None and hi is not None:
        scale = 1.0 if t == "PhysicsPrismaticJoint" else np.pi / 180.0  # USD revolute limits are degrees
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.range = [float(lo) * scale, float(hi) * scale]
    kind = "linear" if t == "PhysicsPrismaticJoint" else "angular"
    if prim.HasAPI(UsdPhysics.DriveAPI, kind):
        drive = UsdPhysics.DriveAPI(prim, kind)
        j.stiffness = [float(drive.GetStiffnessAttr().Get() or 0.0), 0.0, 0.0]  # MuJoCo: polynomial terms
        j.damping = [float(drive.GetDampingAttr().Get() or 0.0), 0.0, 0.0]
        j.springref = float(drive.GetTargetPositionAttr().Get() or 0.0)


def add_usd(spec: mujoco.MjSpec, path: str | pathlib.Path, name: str, pos=(0.0, 0.0, 0.0),
            quat=(1.0, 0.0, 0.0, 0.0), fixed: bool | None = None, parent=None):
    """Add the prop in ``path`` to ``spec`` as body ``name`` at ``pos``/``quat`` (wxyz) in
    ``parent`` (default: the world). ``fixed``: None = free joint iff the prop is a rigid body."""
    from pxr import Usd, UsdPhysics

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such USD file")
    stage = Usd.Stage.Open(str(path))
    root = stage.GetDefaultPrim()
    if not root:
        raise ValueError(f"{path}: no default prim; set one (stage.SetDefaultPrim)")
    joints = {}
    for prim in Usd.PrimRange(root):
        if prim.GetTypeName() in ("PhysicsPrismaticJoint", "PhysicsRevoluteJoint"):
            j = UsdPhysics.PrismaticJoint(prim) if prim.GetTypeName() == "PhysicsPrismaticJoint" \
                else UsdPhysics.RevoluteJoint(prim)
            targets = j.GetBody1Rel().GetTargets()
            if not targets:
                raise ValueError(f"{prim.GetPath()}: joint without body1")
            joints[str(targets[0])] = j
    rigid = root.HasAPI(UsdPhysics.RigidBodyAPI)
    body = (parent or spec.worldbody).add_body(name=name, pos=list(map(float, pos)), quat=list(map(float, quat)))
    if rigid and not fixed:
        body.add_freejoint(name=f"{name}_free")
    _build(spec, body, root, stage, None, joints, name)
    return body
