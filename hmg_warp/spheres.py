"""Sphere models of meshes: medial-ball candidates and greedy max-coverage selection.

The HumanoidMimicGen collision representation (after Inui et al. 2016): sample the surface,
grow for every sample the largest ball tangent there that holds no other surface point (the
shrinking-ball medial-axis construction, a Warp kernel on ``wp.Mesh`` closest-point queries),
inflate the radii by ``inflate`` so the balls reach the surface around them, then greedily pick
the balls that cover the most still-uncovered surface samples until ``max_spheres`` or until
coverage stops improving.
"""

from __future__ import annotations

import os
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


def prepare_mesh(mesh, pitch: float | None = None, device=None) -> tuple[trimesh.Trimesh, str]:
    """A watertight, outward-oriented solid for ``mesh``, and what was done to get it.

    A single watertight component is used as is. Anything else (several components, as CAD
    exports of robot links are: housings, covers and inner walls) becomes its solid envelope:
    voxelised at ``pitch`` (default extent/64) on the Warp device, interior filled, surface
    re-extracted with marching cubes; the medial balls of a hollow housing would otherwise live in its walls.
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
        env = _solid_envelope(m, pitch, device)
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


def _solid_envelope(mesh: trimesh.Trimesh, pitch: float | None, device=None) -> trimesh.Trimesh:
    """Voxel occupancy on the Warp device (winding number + a half-voxel surface band),
    enclosed cavities filled, light blur, marching cubes."""
    from scipy import ndimage
    from skimage import measure

    device = wp.get_device(device)
    ext = float(np.max(mesh.extents))
    pitch = float(pitch) if pitch else max(ext / 64.0, 1e-3)
    pad = 3
    lo = mesh.bounds[0] - pad * pitch
    dims = np.ceil((mesh.bounds[1] - mesh.bounds[0]) / pitch).astype(int) + 2 * pad + 1
    wmesh = wp.Mesh(points=wp.array(np.asarray(mesh.vertices, np.float32), dtype=wp.vec3, device=device),
                    indices=wp.array(np.asarray(mesh.faces, np.int32).reshape(-1), dtype=int, device=device),
                    support_winding_number=True)
    occ = wp.zeros(tuple(int(d) for d in dims), dtype=wp.int8, device=device)
    wp.launch(_k.voxel_occupancy, dim=occ.shape, device=device,
              inputs=[wmesh.id, wp.vec3(*lo.astype(np.float32)), pitch, 0.5 * pitch], outputs=[occ])
    grid = ndimage.binary_fill_holes(occ.numpy().astype(bool))
    if not grid.any():
        raise ValueError("no voxel inside the mesh")
    # A light blur turns the voxel staircase into a smooth level set (no spurious tiny balls).
    field_ = ndimage.gaussian_filter(grid.astype(np.float32), sigma=0.6)
    verts, faces, _, _ = measure.marching_cubes(field_, level=0.5)
    env = trimesh.Trimesh(verts * pitch + lo, faces, process=True)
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
                device=None, n_candidates: int = 2048, min_gain: float = 0.0) -> SphereSet:
    """Fit at most ``max_spheres`` spheres to ``mesh`` (see the module docstring).

    Args:
        inflate: added to every medial radius [m].
        n_samples: surface samples for candidates and coverage (a second, held-out set of the
            same size measures coverage).
        n_candidates: medial balls grown (from the first samples).
        min_gain: stop when the best next sphere covers less than this fraction of the samples
            (default: stop only when it covers no new sample).
    """
    if max_spheres < 1:
        raise ValueError(f"max_spheres={max_spheres}: must be >= 1")
    if inflate < 0:
        raise ValueError(f"inflate={inflate}: must be >= 0")
    t0 = time.perf_counter()
    device = wp.get_device(device)
    m, repair = prepare_mesh(mesh, device=device)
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


# --------------------------------------------------------------------------------------------
# Robot sphere model
# --------------------------------------------------------------------------------------------

_CACHE_VERSION = "spheres-v2"  # bump whenever fitting changes its result
_LEG_PREFIXES = tuple(f"{s}_{p}" for s in ("left", "right") for p in ("hip", "knee", "ankle"))


@dataclass
class RobotSpheres:
    """Spheres fixed to the robot's bodies, and the self-collision pairs to check.

    body: (S,) MuJoCo body id of each sphere; centers (S, 3) in that body's frame; radii (S,).
    pairs: (P, 2) sphere index pairs (i < j) checked for self-collision: the bodies' pair is
    not adjacent and not found colliding in ``ignore_fraction`` of random configurations.
    """

    body: np.ndarray
    centers: np.ndarray
    radii: np.ndarray
    pairs: np.ndarray
    body_names: tuple[str, ...]
    ignored_body_pairs: frozenset
    link_metrics: dict[str, SphereFitMetrics]

    def __len__(self) -> int:
        return len(self.radii)

    def spheres_of(self, body_name: str) -> np.ndarray:
        """Indices of the spheres on one body."""
        b = self.body_names.index(body_name)
        return np.nonzero(self.body == b)[0]


def _geom_mesh(m, g: int, primitives: bool = True):
    """Geom ``g`` as a trimesh in its body's frame (meshes always; boxes, spheres, capsules and
    cylinders when ``primitives``); None for other types."""
    import mujoco

    t, size = int(m.geom_type[g]), m.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        mid = m.geom_dataid[g]
        va, vn = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
        fa, fn = m.mesh_faceadr[mid], m.mesh_facenum[mid]
        mesh = trimesh.Trimesh(m.mesh_vert[va:va + vn].copy(), m.mesh_face[fa:fa + fn].copy(), process=False)
    elif primitives and t == mujoco.mjtGeom.mjGEOM_BOX:
        mesh = trimesh.creation.box(2.0 * size)
    elif primitives and t == mujoco.mjtGeom.mjGEOM_SPHERE:
        mesh = trimesh.creation.icosphere(2, size[0])
    elif primitives and t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        mesh = trimesh.creation.capsule(2.0 * size[1], size[0])
    elif primitives and t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        mesh = trimesh.creation.cylinder(size[0], 2.0 * size[1])
    else:
        return None
    T = np.eye(4)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, m.geom_quat[g])
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = m.geom_pos[g]
    return mesh.apply_transform(T)


def link_meshes(robot, include_legs: bool | None = None) -> dict[int, trimesh.Trimesh]:
    """Each body's geometry in its own frame: visual meshes plus the hand primitives.

    mjlab's collision capsules (geom group 3) approximate the meshes and are skipped. Legs of
    the floating embodiment (welded, non-colliding: the paper's "G1 w/o legs") are left out.
    """
    m = robot.model if hasattr(robot, "model") else robot
    if include_legs is None:
        include_legs = getattr(robot, "embodiment", "legged") == "legged"
    parts: dict[int, list[trimesh.Trimesh]] = {}
    for g in range(m.ngeom):
        b = int(m.geom_bodyid[g])
        if b == 0 or (not include_legs and m.body(b).name.startswith(_LEG_PREFIXES)):
            continue
        mesh = _geom_mesh(m, g, primitives=m.geom_group[g] != 3)
        if mesh is not None:
            parts.setdefault(b, []).append(mesh)
    return {b: trimesh.util.concatenate(ms) for b, ms in sorted(parts.items())}


def body_collision_mesh(m, body: int) -> trimesh.Trimesh:
    """The colliding geoms (contype or conaffinity set) of ``body`` as one mesh in its frame:
    what a held prop occupies (its look-only meshes left out)."""
    parts = [_geom_mesh(m, g) for g in range(m.ngeom)
             if m.geom_bodyid[g] == body and (m.geom_contype[g] or m.geom_conaffinity[g])]
    parts = [p for p in parts if p is not None]
    if not parts:
        raise ValueError(f"body {m.body(body).name!r}: no colliding geom to fit spheres to")
    return trimesh.util.concatenate(parts)


def _allocate(budget: int, weights: np.ndarray, floor: int) -> np.ndarray:
    n = np.maximum(floor, np.floor(budget * weights / weights.sum()).astype(int))
    while n.sum() > budget and (n > floor).any():
        n[np.argmax(np.where(n > floor, n, -1))] -= 1
    rest = budget - n.sum()
    order = np.argsort(-(budget * weights / weights.sum() - n))
    for i in order[:max(rest, 0)]:
        n[i] += 1
    return n


def _mesh_key(mesh: trimesh.Trimesh, *params) -> str:
    import hashlib

    h = hashlib.sha256()
    h.update(_CACHE_VERSION.encode())
    h.update(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    h.update(repr(params).encode())
    return h.hexdigest()[:32]


def fit_cached(mesh: trimesh.Trimesh, max_spheres: int, inflate: float = 0.01, n_samples: int = 4096,
               seed: int = 0, device=None, cache_dir=None) -> SphereSet:
    """:func:`fit_spheres` with an on-disk cache keyed by the mesh and the parameters."""
    import pathlib

    from hmg_warp.assets import cache_root

    folder = pathlib.Path(cache_dir) if cache_dir else cache_root() / "spheres"
    key = _mesh_key(mesh, max_spheres, inflate, n_samples, seed)
    path = folder / f"{key}.npz"
    if path.is_file():
        z = np.load(path)
        met = SphereFitMetrics(*[float(v) for v in z["metrics"][:5]], repair=str(z["repair"]))
        met.count = int(met.count)
        return SphereSet(z["centers"], z["radii"], met)
    s = fit_spheres(mesh, max_spheres, inflate=inflate, n_samples=n_samples, seed=seed, device=device)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")  # one per process: parallel fits of one mesh
    mt = s.metrics
    np.savez(tmp, centers=s.centers, radii=s.radii, repair=np.array(mt.repair),
             metrics=np.array([mt.coverage, mt.protrusion_max_m, mt.protrusion_p95_m, mt.count, mt.time_s]))
    tmp.replace(path)  # atomic: a crash never leaves a half-written cache entry
    return s


def robot_spheres(robot, budget: int = 300, inflate: float = 0.01, n_samples: int = 4096, seed: int = 0,
                  ignore_fraction: float = 0.8, n_configs: int = 1000, device=None,
                  cache_dir=None) -> RobotSpheres:
    """Sphere model of the robot: every body's geometry fitted with a share of ``budget``.

    Shares follow each body's convex-hull area (at least 2 spheres a body). Fits are cached on
    disk per body mesh and parameters, so a second call costs only the ignore list.
    """
    from hmg_warp.kinematics import Kinematics

    m = robot.model if hasattr(robot, "model") else robot
    meshes = link_meshes(robot)
    bodies = np.array(list(meshes), dtype=np.int32)
    weights = np.array([meshes[b].convex_hull.area for b in bodies])
    shares = _allocate(budget, weights, 2)
    names = tuple(m.body(i).name for i in range(m.nbody))
    sb, sc, sr, metrics = [], [], [], {}
    for b, n in zip(bodies, shares):
        s = fit_cached(meshes[b], int(n), inflate=inflate, n_samples=n_samples, seed=seed, device=device,
                       cache_dir=cache_dir)
        sb.append(np.full(len(s), b, np.int32))
        sc.append(s.centers)
        sr.append(s.radii)
        metrics[names[b]] = s.metrics
    body = np.concatenate(sb)
    centers = np.concatenate(sc).astype(np.float32)
    radii = np.concatenate(sr).astype(np.float32)

    # Ignore list: adjacent bodies, and pairs that collide in most random in-limit configurations.
    ignored = set()
    for b in bodies:
        p = int(m.body_parentid[b])
        if p in set(bodies.tolist()):
            ignored.add((min(b, p), max(b, p)))
    for sig in m.exclude_signature[:m.nexclude]:  # MuJoCo's own contact excludes (the fingers)
        a, b = int(sig) >> 16, int(sig) & 0xFFFF
        ignored.add((min(a, b), max(a, b)))
    rng = np.random.default_rng(seed)
    lo = np.array([m.jnt_range[j][0] if m.jnt_limited[j] else -np.pi for j in range(m.njnt)])
    hi = np.array([m.jnt_range[j][1] if m.jnt_limited[j] else np.pi for j in range(m.njnt)])
    q = np.tile(m.qpos0, (n_configs, 1))
    for j in range(m.njnt):
        if m.jnt_type[j] in (2, 3):  # slide, hinge
            q[:, m.jnt_qposadr[j]] = rng.uniform(lo[j], hi[j], n_configs)
    kin = Kinematics(m, device)
    inc, out = kin.forward(q)
    xpos = out.body_pos.numpy().astype(np.float64)
    xquat = out.body_quat.numpy().astype(np.float64)
    world = xpos[:, body] + _rotate(xquat[:, body], centers[None].astype(np.float64))
    pair_hits: dict[tuple[int, int], int] = {}
    ub = list(bodies)
    for ai, a in enumerate(ub):
        ia = np.nonzero(body == a)[0]
        for b in ub[ai + 1:]:
            if (a, b) in ignored:
                continue
            ib = np.nonzero(body == b)[0]
            d = np.linalg.norm(world[:, ia, None, :] - world[:, None, ib, :], axis=-1) \
                - radii[ia][None, :, None] - radii[ib][None, None, :]
            pair_hits[(a, b)] = int((d.min(axis=(1, 2)) < 0).sum())
    for pair, hits in pair_hits.items():
        if hits >= ignore_fraction * n_configs:
            ignored.add(pair)
    ign = np.eye(m.nbody, dtype=bool)  # a body never checks itself
    for a, b in ignored:
        ign[a, b] = ign[b, a] = True
    ii, jj = np.triu_indices(len(radii), 1)
    keep = ~ign[body[ii], body[jj]]
    pairs = np.stack([ii[keep], jj[keep]], 1).astype(np.int32)
    return RobotSpheres(body, centers, radii, pairs, names, frozenset(ignored), metrics)


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4) wxyz (numpy, broadcasting)."""
    w, xyz = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(xyz, v)
    return v + w * t + np.cross(xyz, t)


# --------------------------------------------------------------------------------------------
# Object sphere models
# --------------------------------------------------------------------------------------------

def usd_mesh(path, prim_path: str | None = None) -> trimesh.Trimesh:
    """All UsdGeom.Mesh prims under ``prim_path`` (default: the whole stage) as one trimesh, in
    the frame of ``prim_path`` (or the stage's world frame); polygons are fan-triangulated."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise ValueError(f"path: cannot open USD stage {path}")
    root = stage.GetPrimAtPath(prim_path) if prim_path else stage.GetPseudoRoot()
    if not root or not root.IsValid():
        raise ValueError(f"prim_path: no prim {prim_path!r} in {path}")
    cache = UsdGeom.XformCache()
    root_inv = np.linalg.inv(np.array(cache.GetLocalToWorldTransform(root)).T) if prim_path else np.eye(4)
    parts = []
    for prim in Usd.PrimRange(root):
        if not prim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(prim)
        pts = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), dtype=np.int64)
        idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64)
        if len(pts) == 0 or len(counts) == 0:
            continue
        tris, start = [], 0
        for c in counts:
            f = idx[start:start + c]
            tris += [(f[0], f[k], f[k + 1]) for k in range(1, c - 1)]
            start += c
        T = root_inv @ np.array(cache.GetLocalToWorldTransform(prim)).T  # USD is row-vector
        p = pts @ T[:3, :3].T + T[:3, 3]
        parts.append(trimesh.Trimesh(p, np.array(tris), process=True))
    if not parts:
        raise ValueError(f"path: no UsdGeom.Mesh under {prim_path or '/'} in {path}")
    return trimesh.util.concatenate(parts)


def object_spheres(source, max_spheres: int = 32, inflate: float = 0.01, prim_path: str | None = None,
                   n_samples: int = 4096, seed: int = 0, device=None, cache_dir=None) -> SphereSet:
    """Sphere model of a prop, in its own frame: ``source`` is a trimesh, a mesh file
    (STL/OBJ/PLY) or a USD file (``prim_path`` picks the prop). Cached on disk like the robot's,
    so attaching a held object costs nothing after its first fit."""
    import pathlib

    if isinstance(source, trimesh.Trimesh):
        mesh = source
    else:
        p = pathlib.Path(source)
        if not p.is_file():
            raise ValueError(f"source: {p} does not exist")
        if p.suffix.lower() in (".usd", ".usda", ".usdc", ".usdz"):
            mesh = usd_mesh(p, prim_path)
        else:
            mesh = trimesh.load(p, force="mesh")
    return fit_cached(mesh, max_spheres, inflate=inflate, n_samples=n_samples, seed=seed, device=device,
                      cache_dir=cache_dir)
