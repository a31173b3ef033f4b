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
