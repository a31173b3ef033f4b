"""Sphere models of meshes: medial-ball candidates and greedy max-coverage selection.

The HumanoidMimicGen collision representation (after Inui et al. 2016): sample the surface,
grow for every sample the largest ball tangent there that holds no other surface point (the
shrinking-ball medial-axis construction, a Warp kernel on ``wp.Mesh`` closest-point queries),
inflate the radii by ``inflate`` so the balls reach the surface around them, then greedily pick
the balls that cover the most still-uncovered surface samples until ``max_spheres`` or until
coverage stops improving.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import trimesh
import warp as wp

from hmg_warp.kernels import spheres as _k

__all__ = ["SphereFitMetrics", "SphereSet", "fit_spheres", "prepare_mesh"]


@dataclass
class SphereFitMetrics:
    """How well a sphere set matches its mesh (computed on every fit).

    coverage: fraction of held-out surface samples inside at least one sphere.
    protrusion_max_m / protrusion_p95_m: distance outside the mesh of points on the boundary
        of the sphere union (points inside another sphere do not count); inside points count 0.
    """

    coverage: float
    protrusion_max_m: float
    protrusion_p95_m: float
    count: int
    time_s: float
    repair: str = ""  # "", "envelope" (solidified) or "convex hull"


@dataclass
class SphereSet:
    """Spheres in the mesh's frame: ``centers`` (N, 3) float32, ``radii`` (N,) float32."""

    centers: np.ndarray
    radii: np.ndarray
    metrics: SphereFitMetrics | None = field(default=None)

    def __len__(self) -> int:
        return len(self.radii)


def prepare_mesh(mesh, pitch: float | None = None) -> tuple[trimesh.Trimesh, str]:
    """A watertight, outward-oriented solid for ``mesh``, and what was done to get it.

    A single watertight component is used as is. Anything else (several components, as CAD
    exports of robot links are: housings, covers and inner walls) becomes its solid envelope:
    voxelised at ``pitch`` (default extent/64), interior filled, surface re-extracted with
    marching cubes; the medial balls of a hollow housing would otherwise live in its walls.
    If that fails, the convex hull is used, with a warning. Empty or zero-area meshes raise.
    """
    if isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        mesh = trimesh.Trimesh(vertices=np.asarray(mesh[0]), faces=np.asarray(mesh[1]), process=True)
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"mesh: expected a trimesh.Trimesh or (vertices, faces), got {type(mesh).__name__}")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0 or not np.isfinite(mesh.vertices).all() \
            or float(mesh.area) <= 1e-12:
        raise ValueError("mesh: empty or zero-area (no faces with area); a sphere model needs a surface")
    m = mesh.copy()
    if m.is_watertight and m.is_winding_consistent and len(m.split(only_watertight=False)) == 1:
        if m.volume < 0:
            m.invert()
        if float(m.volume) > 1e-12:
            return m, ""
    try:
        env = _solid_envelope(m, pitch)
        if env.is_watertight and float(env.volume) > 1e-12:
            return env, "envelope"
    except Exception as e:  # noqa: BLE001 - any failure falls back to the hull, loudly
        warnings.warn(f"solid envelope failed ({e})", stacklevel=3)
    warnings.warn("mesh is not a watertight solid and could not be repaired: fitting spheres to its "
                  "convex hull", stacklevel=3)
    hull = mesh.convex_hull
    if float(hull.volume) <= 1e-12:
        raise ValueError("mesh: encloses no volume (flat or degenerate); a sphere model needs a solid")
    return hull, "convex hull"


def _solid_envelope(mesh: trimesh.Trimesh, pitch: float | None) -> trimesh.Trimesh:
    from scipy import ndimage
    from skimage import measure

    ext = float(np.max(mesh.extents))
    pitch = float(pitch) if pitch else max(ext / 64.0, 1e-3)
    vox = mesh.voxelized(pitch).fill()
    occ = np.pad(vox.matrix.astype(np.float32), 2)
    # A light blur turns the voxel staircase into a smooth level set (no spurious tiny balls).
    occ = ndimage.gaussian_filter(occ, sigma=0.6)
    verts, faces, _, _ = measure.marching_cubes(occ, level=0.5)
    verts = (verts - 2.0) @ vox.transform[:3, :3].T + vox.transform[:3, 3]
    env = trimesh.Trimesh(verts, faces, process=True)
    trimesh.repair.fix_normals(env)
    if env.volume < 0:
        env.invert()
    return env


def _sample(mesh: trimesh.Trimesh, n: int, seed: int):
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, np.float32), np.asarray(mesh.face_normals[face], np.float32)


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


def fit_spheres(mesh, max_spheres: int, inflate: float = 0.01, n_samples: int = 4096, seed: int = 0,
                device=None, n_candidates: int = 2048, min_gain: float = 1e-3) -> SphereSet:
    """Fit at most ``max_spheres`` spheres to ``mesh`` (see the module docstring).

    Args:
        inflate: added to every medial radius [m].
        n_samples: surface samples for candidates and coverage (a second, held-out set of the
            same size measures coverage).
        n_candidates: medial balls grown (from the first samples).
        min_gain: stop when the best next sphere covers less than this fraction of the samples.
    """
    if max_spheres < 1:
        raise ValueError(f"max_spheres={max_spheres}: must be >= 1")
    if inflate < 0:
        raise ValueError(f"inflate={inflate}: must be >= 0")
    t0 = time.perf_counter()
    m, repair = prepare_mesh(mesh)
    device = wp.get_device(device)
    pts, nrm = _sample(m, n_samples, seed)
    held, _ = _sample(m, n_samples, seed + 7919)

    wmesh = wp.Mesh(points=wp.array(np.asarray(m.vertices, np.float32), dtype=wp.vec3, device=device),
                    indices=wp.array(np.asarray(m.faces, np.int32).reshape(-1), dtype=int, device=device))
    k = min(n_candidates, n_samples)
    cand_pts = wp.array(pts[:k], dtype=wp.vec3, device=device)
    cand_in = wp.array(-nrm[:k], dtype=wp.vec3, device=device)
    centers = wp.zeros(k, dtype=wp.vec3, device=device)
    radii = wp.zeros(k, dtype=float, device=device)
    extent = float(np.linalg.norm(m.extents))
    wp.launch(_k.shrinking_ball, dim=k, device=device,
              inputs=[wmesh.id, cand_pts, cand_in, 0.5 * extent, 1e-4, 64], outputs=[centers, radii])
    radii_infl = wp.array(radii.numpy() + inflate, dtype=float, device=device)

    samples = wp.array(pts, dtype=wp.vec3, device=device)
    covered = wp.zeros(n_samples, dtype=int, device=device)
    gain = wp.zeros(k, dtype=int, device=device)
    c_np, r_np = centers.numpy(), radii_infl.numpy()
    chosen: list[int] = []
    need = max(1, int(np.ceil(min_gain * n_samples)))
    for _ in range(max_spheres):
        wp.launch(_k.coverage_gain, dim=k, device=device, inputs=[centers, radii_infl, samples, covered],
                  outputs=[gain])
        g = gain.numpy()
        best = int(np.argmax(g))
        if g[best] < need:
            break  # coverage stopped improving
        chosen.append(best)
        wp.launch(_k.mark_covered, dim=n_samples, device=device,
                  inputs=[wp.vec3(*c_np[best]), float(r_np[best]), samples], outputs=[covered])
    out_c = c_np[chosen].astype(np.float32)
    out_r = r_np[chosen].astype(np.float32)
    metrics = _metrics(m, wmesh, out_c, out_r, held, device)
    metrics.time_s = time.perf_counter() - t0
    metrics.repair = repair
    return SphereSet(out_c, out_r, metrics)


def _metrics(m, wmesh, centers, radii, held, device) -> SphereFitMetrics:
    if len(radii) == 0:
        return SphereFitMetrics(0.0, 0.0, 0.0, 0, 0.0)
    d2 = ((held[:, None, :] - centers[None]) ** 2).sum(-1)
    coverage = float((d2 <= radii[None] ** 2).any(1).mean())
    dirs = _fibonacci_sphere(96).astype(np.float32)
    surf = (centers[:, None, :] + radii[:, None, None] * dirs[None]).reshape(-1, 3)
    owner = np.repeat(np.arange(len(radii)), len(dirs))
    dd = ((surf[:, None, :] - centers[None]) ** 2).sum(-1) < (radii[None] ** 2) * (1 - 1e-4)
    dd[np.arange(len(surf)), owner] = False
    boundary = surf[~dd.any(1)]
    if len(boundary) == 0:
        return SphereFitMetrics(coverage, 0.0, 0.0, len(radii), 0.0)
    out = wp.zeros(len(boundary), dtype=float, device=device)
    wp.launch(_k.sphere_protrusion, dim=len(boundary), device=device,
              inputs=[wmesh.id, wp.array(boundary.astype(np.float32), dtype=wp.vec3, device=device)],
              outputs=[out])
    o = out.numpy()
    return SphereFitMetrics(coverage, float(o.max()), float(np.percentile(o, 95)), len(radii), 0.0)
