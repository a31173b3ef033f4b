"""Sphere fitting: coverage, protrusion, determinism, repair and errors (CPU device)."""

import warnings

import numpy as np
import pytest
import trimesh

from conftest import CPU
from hmg_warp.spheres import fit_spheres, prepare_mesh


@pytest.mark.parametrize("name,mesh,budget", [
    ("box", trimesh.creation.box((0.12, 0.08, 0.2)), 96),
    ("cylinder", trimesh.creation.cylinder(0.04, 0.2), 48),
    ("capsule", trimesh.creation.capsule(0.2, 0.05), 24),
])
def test_primitives_are_covered_without_much_protrusion(name, mesh, budget):
    s = fit_spheres(mesh, budget, inflate=0.01, device=CPU)
    assert s.metrics.coverage >= 0.97, (name, s.metrics)
    assert s.metrics.protrusion_p95_m <= 0.01 + 0.01, (name, s.metrics)
    assert 1 <= len(s) <= budget and s.centers.shape == (len(s), 3) and s.centers.dtype == np.float32
    # Centres lie inside the solid's bounds (they are medial-ball centres).
    lo, hi = mesh.bounds
    assert ((s.centers >= lo - 1e-5) & (s.centers <= hi + 1e-5)).all()


def test_g1_link_mesh(tmp_path):
    from hmg_warp.assets import g1_dir

    link = trimesh.load(g1_dir() / "assets" / "left_knee_link.STL")
    s = fit_spheres(link, 128, inflate=0.01, device=CPU)
    assert s.metrics.repair == "envelope"  # CAD export: several shells, solidified first
    assert s.metrics.coverage >= 0.97, s.metrics
    assert s.metrics.protrusion_p95_m <= 0.02, s.metrics


def test_fit_is_deterministic_for_a_seed():
    mesh = trimesh.creation.cylinder(0.05, 0.3)
    a = fit_spheres(mesh, 16, device=CPU, seed=3)
    b = fit_spheres(mesh, 16, device=CPU, seed=3)
    c = fit_spheres(mesh, 16, device=CPU, seed=4)
    assert np.array_equal(a.centers, b.centers) and np.array_equal(a.radii, b.radii)
    assert not np.array_equal(a.centers, c.centers)


def test_stops_when_coverage_stops_improving():
    s = fit_spheres(trimesh.creation.icosphere(3, 0.1), 50, device=CPU)
    assert len(s) <= 2 and s.metrics.coverage == 1.0


def test_open_mesh_is_repaired_or_hulled_with_a_warning():
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2])  # one face missing
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        m, how = prepare_mesh(open_box)
    assert m.is_watertight and how in ("envelope", "convex hull")
    if how == "convex hull":
        assert any("convex hull" in str(x.message) for x in w)


def test_empty_or_flat_mesh_is_a_clear_error():
    with pytest.raises(ValueError, match="mesh: empty or zero-area"):
        fit_spheres(trimesh.Trimesh(), 4, device=CPU)
    collinear = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False)
    with pytest.raises(ValueError, match="mesh: empty or zero-area"):
        fit_spheres(collinear, 4, device=CPU)
    # A single flat triangle has area: it becomes a thin solid slab (its voxel envelope).
    flat = trimesh.Trimesh([[0, 0, 0], [0.2, 0, 0], [0, 0.2, 0]], [[0, 1, 2]])
    assert fit_spheres(flat, 8, device=CPU).metrics.repair in ("envelope", "convex hull")
    with pytest.raises(ValueError, match="max_spheres"):
        fit_spheres(trimesh.creation.box(), 0, device=CPU)


def test_robot_spheres_budget_cache_and_ignore_list(g1_floating, tmp_path, monkeypatch):
    from hmg_warp import spheres as sp
    from hmg_warp.collision import SphereCollision

    rs = sp.robot_spheres(g1_floating, budget=300, device=CPU)
    m = g1_floating.model
    names = rs.body_names
    assert 250 <= len(rs) <= 300
    assert {names[b] for b in set(rs.body.tolist())} >= {"torso_link", "pelvis", "left_hand_finger_a",
                                                         "right_wrist_yaw_link"}
    assert not any(names[b].startswith("left_knee") for b in rs.body)  # the floating G1 has no legs
    bid = lambda n: names.index(n)  # noqa: E731
    pair = lambda a, b: (min(bid(a), bid(b)), max(bid(a), bid(b)))  # noqa: E731
    assert pair("left_elbow_link", "left_wrist_roll_link") in rs.ignored_body_pairs  # adjacent
    assert pair("left_hand_finger_a", "left_hand_finger_b") in rs.ignored_body_pairs  # MuJoCo exclude
    assert pair("left_wrist_yaw_link", "right_wrist_yaw_link") not in rs.ignored_body_pairs
    pb = {(min(rs.body[i], rs.body[j]), max(rs.body[i], rs.body[j])) for i, j in rs.pairs}
    assert not (pb & rs.ignored_body_pairs)
    # The stand pose is free of self-collision under the ignore list.
    col = SphereCollision(g1_floating, rs, device=CPU)
    assert col.query(g1_floating.stand_qpos()[None]).min_self[0] > 0
    # Second call: every link comes from the cache (no fitting at all).
    monkeypatch.setattr(sp, "fit_spheres", lambda *a, **k: (_ for _ in ()).throw(AssertionError("refit")))
    again = sp.robot_spheres(g1_floating, budget=300, device=CPU)
    assert np.array_equal(again.centers, rs.centers) and np.array_equal(again.pairs, rs.pairs)
    assert m.nbody == len(names)


def test_object_spheres_from_usd(tmp_path):
    """A prop authored in USD (a 20 x 10 x 30 cm box, offset and rotated) gives the same
    spheres as its trimesh, in the prop's own frame; the second call is a cache hit."""
    from pxr import Gf, Usd, UsdGeom

    from hmg_warp.spheres import object_spheres

    box = trimesh.creation.box((0.2, 0.1, 0.3))
    path = tmp_path / "prop.usda"
    stage = Usd.Stage.CreateNew(str(path))
    xf = UsdGeom.Xform.Define(stage, "/World/Prop")
    xf.AddTranslateOp().Set(Gf.Vec3d(1.0, 2.0, 0.5))
    xf.AddRotateZOp().Set(30.0)
    mesh = UsdGeom.Mesh.Define(stage, "/World/Prop/Geom")
    mesh.CreatePointsAttr([Gf.Vec3f(*map(float, v)) for v in box.vertices])
    mesh.CreateFaceVertexCountsAttr([3] * len(box.faces))
    mesh.CreateFaceVertexIndicesAttr([int(i) for i in box.faces.reshape(-1)])
    stage.Save()
    a = object_spheres(path, 48, prim_path="/World/Prop", device=CPU, cache_dir=tmp_path / "c")
    b = object_spheres(box, 48, device=CPU, cache_dir=tmp_path / "c")
    assert np.allclose(a.centers, b.centers, atol=1e-5) and np.allclose(a.radii, b.radii, atol=1e-6)
    n = len(list((tmp_path / "c").glob("*.npz")))
    again = object_spheres(path, 48, prim_path="/World/Prop", device=CPU, cache_dir=tmp_path / "c")
    assert np.array_equal(again.centers, a.centers) and len(list((tmp_path / "c").glob("*.npz"))) == n
    with pytest.raises(ValueError, match="prim_path: no prim"):
        object_spheres(path, 8, prim_path="/World/Nope", device=CPU, cache_dir=tmp_path / "c")


def test_body_collision_mesh_is_the_colliding_geoms_in_the_body_frame():
    """A box offset along x and a cylinder turned onto y; a look-only box (contype and
    conaffinity 0) is left out. Bounds and volume against the primitives'."""
    import mujoco

    from hmg_warp.spheres import body_collision_mesh

    spec = mujoco.MjSpec()
    b = spec.worldbody.add_body(name="prop", pos=[1.0, 2.0, 3.0])
    b.add_freejoint()
    b.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.1, 0.2], pos=[0.3, 0.0, 0.0])
    b.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.04, 0.15, 0], quat=[0.7071068, 0.7071068, 0, 0])
    b.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[1.0, 1.0, 1.0], contype=0, conaffinity=0)
    empty = spec.worldbody.add_body(name="look", pos=[0, 0, 1])
    empty.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.1, 0, 0], contype=0, conaffinity=0)
    m = spec.compile()
    mesh = body_collision_mesh(m, m.body("prop").id)
    np.testing.assert_allclose(mesh.bounds, [[-0.04, -0.15, -0.2], [0.35, 0.15, 0.2]], atol=1e-6)
    cyl = np.pi * 0.04**2 * 0.3
    assert mesh.volume == pytest.approx(0.1 * 0.2 * 0.4 + cyl, rel=0.02)  # the polygonal cylinder is a bit smaller
    with pytest.raises(ValueError, match="'look': no colliding geom"):
        body_collision_mesh(m, m.body("look").id)
