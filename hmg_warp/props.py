"""The benchmark's props, authored as USD (usd-core): rigid bodies, collision shapes, masses,
physics materials and, for the button, a spring-loaded prismatic joint.

    python -m hmg_warp.props --out assets_usd        # (re)writes assets_usd/<prop>.usda

Every prop is one file with its default prim at the origin, Z up, metres, resting on z = 0.
Collision shapes are primitives (UsdGeom Cube/Sphere/Cylinder/Capsule with
UsdPhysics.CollisionAPI); the drill's look is a trimesh-built mesh without collision.
Dimensions below are the props' single source of truth (tasks read them from here).
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

__all__ = ["PROPS", "DIMS", "author", "author_all", "usd_dir", "prop_path"]

# Dimensions [m] and masses [kg].
DIMS = {
    "table": {"top": (1.0, 0.7, 0.04), "height": 0.72, "leg": 0.04},
    "box": {"size": (0.24, 0.34, 0.22), "mass": 1.0},
    # A tall box for box_lift_floor: the floating G1 crouched to 0.45 m reaches down to ~0.3 m
    # (arms + waist), so a box on the floor is gripped near the top of its sides.
    "crate": {"size": (0.26, 0.34, 0.40), "mass": 1.5},
    "drill": {"body_r": 0.028, "body_len": 0.20, "handle": (0.04, 0.035, 0.12), "battery": (0.075, 0.06, 0.05),
              "mass": 1.0},
    # The middle board just below table height: a box carried off a table goes in without a crouch.
    "shelf": {"width": 0.8, "depth": 0.4, "height": 1.2, "boards": (0.02, 0.6, 1.05), "board_t": 0.03},
    "obstacle_shelf": {"width": 1.0, "depth": 0.3, "height": 1.4, "boards": (0.02, 0.5, 1.0), "board_t": 0.03},
    # A push plate stands on the top board's near edge (15 cm tall: fists pushing the 3 cm board
    # edge alone slipped under it, and the cart turned 0.4-0.9 rad on the other hand).
    "cart": {"base": (0.5, 0.6, 0.03), "base_z": 0.12, "top_z": 0.9, "post": 0.025, "caster_r": 0.05,
             "mass": 8.0, "caster_friction": 0.02, "plate": (0.02, 0.5, 0.15)},
    "button_panel": {"panel": (0.05, 0.4, 0.5), "panel_z": 1.0, "post": 0.06, "button_r": 0.03,
                     "button_len": 0.03, "travel": 0.02, "spring_n_m": 300.0, "button_mass": 0.05},
    "holder": {"base": (0.18, 0.14, 0.03), "wall_h": 0.07, "wall_t": 0.02, "gap": (0.092, 0.08)},
}
PROPS = tuple(DIMS)


def usd_dir() -> pathlib.Path:
    """Where the authored props live: the repository's assets_usd/ (or the installed copy)."""
    here = pathlib.Path(__file__).resolve().parent
    for cand in (here.parent / "assets_usd", here / "assets_usd"):
        if (cand / "table.usda").is_file():
            return cand
    return here.parent / "assets_usd"


def prop_path(name: str) -> pathlib.Path:
    if name not in DIMS:
        raise KeyError(f"no prop {name!r}; props are {PROPS}")
    p = usd_dir() / f"{name}.usda"
    if not p.is_file():
        raise FileNotFoundError(f"{p} missing; author the props with `python -m hmg_warp.props --out {usd_dir()}`")
    return p


class _Writer:
    def __init__(self, path: pathlib.Path, name: str, rigid: bool, mass: float | None = None):
        from pxr import Usd, UsdGeom, UsdPhysics

        self.Usd, self.UsdGeom, self.UsdPhysics = Usd, UsdGeom, UsdPhysics
        self.stage = Usd.Stage.CreateNew(str(path))
        UsdGeom.SetStageUpAxis(self.stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(self.stage, 1.0)
        UsdPhysics.SetStageKilogramsPerUnit(self.stage, 1.0)
        self.root = UsdGeom.Xform.Define(self.stage, f"/{name}")
        self.stage.SetDefaultPrim(self.root.GetPrim())
        if rigid:
            UsdPhysics.RigidBodyAPI.Apply(self.root.GetPrim())
            UsdPhysics.MassAPI.Apply(self.root.GetPrim()).CreateMassAttr(float(mass))
        self._materials = {}

    def material(self, friction: float):
        from pxr import UsdShade

        key = round(float(friction), 4)
        if key not in self._materials:
            path = self.root.GetPath().AppendChild(f"Material_{len(self._materials)}")
            mat = UsdShade.Material.Define(self.stage, path)
            api = self.UsdPhysics.MaterialAPI.Apply(mat.GetPrim())
            api.CreateStaticFrictionAttr(key)
            api.CreateDynamicFrictionAttr(key)
            api.CreateRestitutionAttr(0.0)
            self._materials[key] = mat
        return self._materials[key]

    def _finish(self, prim, pos, color, collide, friction):
        from pxr import Gf, UsdShade

        x = self.UsdGeom.Xformable(prim)
        x.AddTranslateOp().Set(Gf.Vec3d(*map(float, pos)))
        self.UsdGeom.Gprim(prim).CreateDisplayColorAttr([Gf.Vec3f(*color)])
        if collide:
            self.UsdPhysics.CollisionAPI.Apply(prim)
            mat = self.material(friction)
            UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat, UsdShade.Tokens.weakerThanDescendants, "physics")
        return prim

    def box(self, name, pos, size, color=(0.6, 0.6, 0.6), collide=True, friction=0.8, parent=None):
        from pxr import Gf

        path = (parent or self.root.GetPath()).AppendChild(name)
        cube = self.UsdGeom.Cube.Define(self.stage, path)
        cube.CreateSizeAttr(1.0)
        prim = self._finish(cube.GetPrim(), pos, color, collide, friction)
        self.UsdGeom.Xformable(prim).AddScaleOp().Set(Gf.Vec3f(*map(float, size)))
        return prim

    def sphere(self, name, pos, r, color=(0.2, 0.2, 0.2), collide=True, friction=0.8, parent=None):
        path = (parent or self.root.GetPath()).AppendChild(name)
        s = self.UsdGeom.Sphere.Define(self.stage, path)
        s.CreateRadiusAttr(float(r))
        return self._finish(s.GetPrim(), pos, color, collide, friction)

    def cylinder(self, name, pos, r, length, axis="Z", color=(0.6, 0.6, 0.6), collide=True, friction=0.8,
                 parent=None):
        path = (parent or self.root.GetPath()).AppendChild(name)
        c = self.UsdGeom.Cylinder.Define(self.stage, path)
        c.CreateRadiusAttr(float(r))
        c.CreateHeightAttr(float(length))
        c.CreateAxisAttr(axis)
        return self._finish(c.GetPrim(), pos, color, collide, friction)

    def mesh(self, name, mesh, color=(0.9, 0.5, 0.1)):
        from pxr import Gf, Vt

        path = self.root.GetPath().AppendChild(name)
        m = self.UsdGeom.Mesh.Define(self.stage, path)
        m.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, v)) for v in mesh.vertices]))
        m.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(mesh.faces)))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in mesh.faces.reshape(-1)]))
        m.CreateSubdivisionSchemeAttr("none")
        m.CreateDisplayColorAttr([Gf.Vec3f(*color)])
        return m.GetPrim()

    def save(self):
        self.stage.GetRootLayer().Save()


def _table(w: _Writer, d):
    tx, ty, tz = d["top"]
    h, leg = d["height"], d["leg"]
    w.box("Top", (0, 0, h - tz / 2), (tx, ty, tz), (0.55, 0.42, 0.3), friction=0.8)
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        w.box(f"Leg{i}", (sx * (tx / 2 - leg), sy * (ty / 2 - leg), (h - tz) / 2), (leg, leg, h - tz),
              (0.3, 0.3, 0.3))


def _box(w: _Writer, d):
    sx, sy, sz = d["size"]
    w.box("Body", (0, 0, sz / 2), (sx, sy, sz), (0.75, 0.6, 0.35), friction=1.0)


def drill_parts(d):
    """(name, centre, size) boxes/cylinders of the drill, standing on its battery (origin at the
    battery's bottom centre): the grasp is on the handle."""
    bx, by, bz = d["battery"]
    hx, hy, hz = d["handle"]
    r, L = d["body_r"], d["body_len"]
    return {"battery": ((0, 0, bz / 2), (bx, by, bz)),
            "handle": ((0, 0, bz + hz / 2), (hx, hy, hz)),
            "body": ((0.04, 0, bz + hz + r), (L, r, r))}


def _drill(w: _Writer, d):
    import trimesh

    parts = drill_parts(d)
    (cb, sb), (ch, sh), (cy, (L, r, _)) = parts["battery"], parts["handle"], parts["body"]
    w.box("Battery", cb, sb, (0.15, 0.15, 0.15), friction=1.0)
    w.box("Handle", ch, sh, (0.9, 0.45, 0.1), friction=1.2)
    w.cylinder("Barrel", cy, r, L, axis="X", color=(0.9, 0.45, 0.1), friction=1.0)
    # The look: one mesh (barrel with a chuck and bit, handle, battery), visual only.
    body = trimesh.creation.cylinder(radius=r, height=L, sections=24)
    body.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    body.apply_translation(cy)
    chuck = trimesh.creation.cylinder(radius=0.6 * r, height=0.04, sections=16)
    chuck.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    chuck.apply_translation((cy[0] + L / 2 + 0.02, 0, cy[2]))
    bit = trimesh.creation.cylinder(radius=0.004, height=0.06, sections=8)
    bit.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    bit.apply_translation((cy[0] + L / 2 + 0.07, 0, cy[2]))
    handle = trimesh.creation.box(extents=sh)
    handle.apply_translation(ch)
    battery = trimesh.creation.box(extents=sb)
    battery.apply_translation(cb)
    w.mesh("Look", trimesh.util.concatenate([body, chuck, bit, handle, battery]))


def _shelf(w: _Writer, d):
    W, D, H, t = d["width"], d["depth"], d["height"], d["board_t"]
    for i, z in enumerate(d["boards"]):
        w.box(f"Board{i}", (0, 0, z + t / 2), (D, W, t), (0.5, 0.5, 0.55))
    for s in (1, -1):
        w.box(f"Side{'L' if s > 0 else 'R'}", (0, s * (W / 2 + t / 2), H / 2), (D, t, H), (0.45, 0.45, 0.5))
    w.box("Back", (D / 2 + t / 2, 0, H / 2), (t, W + 2 * t, H), (0.45, 0.45, 0.5))


def _cart(w: _Writer, d):
    bx, by, bt = d["base"]
    zb, zt, p, r = d["base_z"], d["top_z"], d["post"], d["caster_r"]
    w.box("Base", (0, 0, zb + bt / 2), (bx, by, bt), (0.3, 0.45, 0.7))
    w.box("Top", (0, 0, zt + bt / 2), (bx, by, bt), (0.3, 0.45, 0.7))
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        x, y = sx * (bx / 2 - p), sy * (by / 2 - p)
        w.box(f"Post{i}", (x, y, (zb + zt + bt) / 2), (p, p, zt - zb), (0.7, 0.7, 0.7))
        # Casters: low-friction balls (a caster turns and rolls; a sliding ball stands in for it).
        w.sphere(f"Caster{i}", (x, y, r), r, friction=d["caster_friction"])
    w.box("Stem", (0, 0, (zb + r) / 2 + 0.01), (0.04, 0.04, max(zb - r, 0.02)), (0.7, 0.7, 0.7))
    pt, pw, ph = d["plate"]
    w.box("PushPlate", (-bx / 2 + pt / 2, 0, zt + bt + ph / 2), (pt, pw, ph), (0.3, 0.45, 0.7))


def _button_panel(w: _Writer, d):
    from pxr import Gf

    px, py, pz = d["panel"]
    z, post = d["panel_z"], d["post"]
    w.box("Post", (0, 0, (z - pz / 2) / 2), (post, post, z - pz / 2), (0.3, 0.3, 0.3))
    w.box("Panel", (0, 0, z), (px, py, pz), (0.8, 0.8, 0.2))
    # The button: its own rigid body on a prismatic joint along -x (pressed from the front),
    # travel limited, held out by a spring drive.
    br, bl = d["button_r"], d["button_len"]
    path = w.root.GetPath().AppendChild("Button")
    btn = w.UsdGeom.Xform.Define(w.stage, path)
    btn.AddTranslateOp().Set(Gf.Vec3d(-px / 2 - bl / 2, 0.0, z))
    w.UsdPhysics.RigidBodyAPI.Apply(btn.GetPrim())
    w.UsdPhysics.MassAPI.Apply(btn.GetPrim()).CreateMassAttr(float(d["button_mass"]))
    w.cylinder("Cap", (0, 0, 0), br, bl, axis="X", color=(0.85, 0.1, 0.1), friction=0.8, parent=path)
    joint = w.UsdPhysics.PrismaticJoint.Define(w.stage, w.root.GetPath().AppendChild("ButtonJoint"))
    joint.CreateAxisAttr("X")
    joint.CreateBody0Rel().SetTargets([w.root.GetPath()])
    joint.CreateBody1Rel().SetTargets([path])
    joint.CreateLocalPos0Attr(Gf.Vec3f(-px / 2 - bl / 2, 0.0, z))
    joint.CreateLocalPos1Attr(Gf.Vec3f(0, 0, 0))
    joint.CreateLowerLimitAttr(0.0)
    joint.CreateUpperLimitAttr(float(d["travel"]))  # + x: pushed into the panel
    drive = w.UsdPhysics.DriveAPI.Apply(joint.GetPrim(), "linear")
    drive.CreateStiffnessAttr(float(d["spring_n_m"]))
    drive.CreateDampingAttr(5.0)
    drive.CreateTargetPositionAttr(0.0)


def _holder(w: _Writer, d):
    bx, by, bt = d["base"]
    h, t = d["wall_h"], d["wall_t"]
    gx, gy = d["gap"]
    w.box("Base", (0, 0, bt / 2), (bx, by, bt), (0.25, 0.25, 0.3))
    z = bt + h / 2
    w.box("WallFront", (-(gx / 2 + t / 2), 0, z), (t, gy + 2 * t, h), (0.25, 0.25, 0.3))
    w.box("WallBack", (gx / 2 + t / 2, 0, z), (t, gy + 2 * t, h), (0.25, 0.25, 0.3))
    w.box("WallLeft", (0, gy / 2 + t / 2, z), (gx, t, h), (0.25, 0.25, 0.3))
    w.box("WallRight", (0, -(gy / 2 + t / 2), z), (gx, t, h), (0.25, 0.25, 0.3))


_AUTHORS = {"table": (_table, False), "box": (_box, True), "crate": (_box, True), "drill": (_drill, True), "shelf": (_shelf, False),
            "obstacle_shelf": (_shelf, False), "cart": (_cart, True), "button_panel": (_button_panel, False),
            "holder": (_holder, False)}


def author(name: str, out_dir: str | pathlib.Path) -> pathlib.Path:
    """Write ``<out_dir>/<name>.usda``."""
    if name not in _AUTHORS:
        raise KeyError(f"no prop {name!r}; props are {PROPS}")
    fn, rigid = _AUTHORS[name]
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.usda"
    if path.exists():
        path.unlink()
    d = DIMS[name]
    w = _Writer(path, "".join(p.capitalize() for p in name.split("_")), rigid, d.get("mass"))
    fn(w, d)
    w.save()
    return path


def author_all(out_dir: str | pathlib.Path) -> list[pathlib.Path]:
    return [author(n, out_dir) for n in PROPS]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(usd_dir()))
    a = ap.parse_args(argv)
    for p in author_all(a.out):
        print(p)


if __name__ == "__main__":
    main()
