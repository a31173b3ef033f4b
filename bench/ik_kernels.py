"""Benchmark: the IK's per-row linear algebra kernels alone (issue 5).

    python bench/ik_kernels.py [--device cuda:0] [--out results.json]

ik_normal_equations (J^T W J and J^T W r of two hand targets) and the LM step (accept/reject,
the damped Cholesky solve over the free variables, the step) at the row counts bench/ik.py runs:
4096 (the tracking fast path, waist + arms free: 17 variables) and 4096 x 8 seeds (staged; all 21
variables free), every row active. Baseline, in the same run: the kernels as they were at
14eab2f (kept here): one thread per row walking its whole H, the Cholesky in a global scratch.
Shipped: the normal equations and the copy of an accepted trial's H spread over (variable, row)
threads, the factorisation in a thread-local packed triangle. Each pair's outputs are compared.
"""

from __future__ import annotations

import argparse

import numpy as np
import warp as wp
from _common import command_line, save_json, time_graph

from hmg_warp.kernels import ik as _k
from hmg_warp.kernels.fk import row_skipped
from hmg_warp.kernels.ik import _q, _rot_error

wp.set_module_options({"enable_backward": False})



@wp.kernel
def normal_equations_per_row(
    # In:
    row_problem: wp.array(dtype=int),
    site_pos: wp.array2d(dtype=wp.vec3),  # (R, nsite) from FK
    site_quat: wp.array2d(dtype=wp.vec4),  # (R, nsite) wxyz
    target_site: wp.array(dtype=int),  # (T,) site index of each target slot
    jx: wp.array4d(dtype=float),  # (T, 6, nx, R) from ik_var_jacobian
    target_pos: wp.array2d(dtype=wp.vec3),  # (P, T)
    target_quat: wp.array2d(dtype=wp.vec4),  # (P, T) wxyz
    w_pos: wp.array2d(dtype=float),  # (P, T); 0 = target inactive
    w_rot: wp.array2d(dtype=float),  # (P, T); 0 = orientation free
    free_idx: wp.array(dtype=int),  # (nf,) the variables free in this stage: H and g are written only there
    row_on: wp.array(dtype=int),  # (R,) 0 = leave this row as it is (solved or converged)
    # Out:
    H_out: wp.array3d(dtype=float),  # (nx, nx, R) J^T W J (upper triangle); rows last (coalesced)
    g_out: wp.array2d(dtype=float),  # (nx, R) J^T W r
    cost_out: wp.array(dtype=float),  # (R,) r^T W r
    pos_err_out: wp.array(dtype=float),  # (R,) max over active targets [m]
    rot_err_out: wp.array(dtype=float),  # (R,) max over active targets with orientation [rad]
):
    """ik_normal_equations as it was: one thread walks a row's whole H (launch dim R)."""
    r = wp.tid()
    if row_skipped(row_on, r):
        return
    p = row_problem[r]
    nf = free_idx.shape[0]
    for i in range(nf):
        a = free_idx[i]
        g_out[a, r] = 0.0
        for j in range(i, nf):
            H_out[a, free_idx[j], r] = 0.0
    cost = float(0.0)
    perr = float(0.0)
    rerr = float(0.0)
    for t in range(target_site.shape[0]):
        wpos = w_pos[p, t]
        if wpos > 0.0:
            s = target_site[t]
            ep = target_pos[p, t] - site_pos[r, s]
            sq = site_quat[r, s]
            tq = target_quat[p, t]
            er = _rot_error(_q(tq[0], tq[1], tq[2], tq[3]), _q(sq[0], sq[1], sq[2], sq[3]))
            wrot = w_rot[p, t]
            perr = wp.max(perr, wp.length(ep))
            if wrot > 0.0:
                rerr = wp.max(rerr, wp.length(er))
            cost += wpos * wp.dot(ep, ep) + wrot * wp.dot(er, er)
            for i in range(nf):
                a = free_idx[i]
                ja_p = wp.vec3(jx[t, 0, a, r], jx[t, 1, a, r], jx[t, 2, a, r])
                ja_r = wp.vec3(jx[t, 3, a, r], jx[t, 4, a, r], jx[t, 5, a, r])
                g_out[a, r] = g_out[a, r] + wpos * wp.dot(ja_p, ep) + wrot * wp.dot(ja_r, er)
                for j in range(i, nf):
                    b = free_idx[j]
                    jb_p = wp.vec3(jx[t, 0, b, r], jx[t, 1, b, r], jx[t, 2, b, r])
                    jb_r = wp.vec3(jx[t, 3, b, r], jx[t, 4, b, r], jx[t, 5, b, r])
                    H_out[a, b, r] = H_out[a, b, r] + wpos * wp.dot(ja_p, jb_p) + wrot * wp.dot(ja_r, jb_r)
    cost_out[r] = cost
    pos_err_out[r] = perr
    rot_err_out[r] = rerr


@wp.kernel
def lm_step_global(
    # Model:
    var_lo: wp.array(dtype=float),
    var_hi: wp.array(dtype=float),
    max_step: float,
    # In:
    free_idx: wp.array(dtype=int),  # (nf,) the variables free in this stage, ascending
    H: wp.array3d(dtype=float),  # (nx, nx, R) trial normal equations (at x; free entries)
    g: wp.array2d(dtype=float),
    cost: wp.array(dtype=float),
    perr: wp.array(dtype=float),  # (R,) errors at the trial point
    rerr: wp.array(dtype=float),
    col_min: wp.array(dtype=float),  # (R,) sphere-model clearance at the trial (empty: no world)
    stop_pos: float,  # a row whose accepted trial is within these errors (and collision-free) stops
    stop_rot: float,
    stop_step: float,  # ... as does a row whose next step is shorter than this
    # In/Out:
    active: wp.array(dtype=int),  # (R,) 0 = frozen row (its problem is solved, or it stopped)
    x: wp.array2d(dtype=float),  # trial point in, next trial point out
    best_x: wp.array2d(dtype=float),
    best_cost: wp.array(dtype=float),
    H_best: wp.array3d(dtype=float),
    g_best: wp.array2d(dtype=float),
    lam: wp.array(dtype=float),
    A: wp.array3d(dtype=float),  # (nf, nf, R) scratch for the factorisation
    # Out:
    dx: wp.array2d(dtype=float),  # (nf, R) scratch
):
    """One Levenberg-Marquardt iteration: accept or reject the trial, then a damped step
    (H + lam (diag H + 1e-6)) dx = g over the free variables (a compact system of the nf
    of them) with the variables held that sit at a limit they are pushed against, clamped to
    the limits. A row stops (``active`` 0, x = best_x) once an accepted trial meets the stop
    errors or its step falls below ``stop_step``."""
    r = wp.tid()
    nx = x.shape[1]
    nf = free_idx.shape[0]
    if active[r] == 0:
        for a in range(nx):
            x[r, a] = best_x[r, a]
        return
    if cost[r] < best_cost[r]:
        best_cost[r] = cost[r]
        for a in range(nx):
            best_x[r, a] = x[r, a]
        if perr[r] <= stop_pos and rerr[r] <= stop_rot and (col_min.shape[0] == 0 or col_min[r] >= 0.0):
            active[r] = 0  # x is best_x
            return
        for i in range(nf):
            a = free_idx[i]
            g_best[a, r] = g[a, r]
            for j in range(i, nf):
                b = free_idx[j]
                H_best[a, b, r] = H[a, b, r]
        lam[r] = wp.max(lam[r] * 0.3, 1.0e-6)
    else:
        lam[r] = wp.min(lam[r] * 5.0, 1.0e6)
    l = lam[r]
    # Damped system over the free variables (compact: row i is variable free_idx[i]).
    for i in range(nf):
        a = free_idx[i]
        for j in range(nf):
            b = free_idx[j]
            if j >= i:
                A[i, j, r] = H_best[a, b, r]
            else:
                A[i, j, r] = H_best[b, a, r]
        A[i, i, r] = A[i, i, r] * (1.0 + l) + l * 1.0e-3 + 1.0e-9
        dx[i, r] = g_best[a, r]
    # A variable at a limit whose descent direction points out of it is held there (its row and
    # column leave the system): the step of the others then accounts for it instead of being
    # clamped after the fact.
    for i in range(nf):
        a = free_idx[i]
        ga = g_best[a, r]
        xa = best_x[r, a]
        if (xa <= var_lo[a] + 1.0e-6 and ga < 0.0) or (xa >= var_hi[a] - 1.0e-6 and ga > 0.0):
            for j in range(nf):
                A[i, j, r] = 0.0
                A[j, i, r] = 0.0
            A[i, i, r] = 1.0
            dx[i, r] = 0.0
    # In-place Cholesky (lower) and two triangular solves.
    for j in range(nf):
        s = A[j, j, r]
        for k in range(j):
            s -= A[j, k, r] * A[j, k, r]
        s = wp.sqrt(wp.max(s, 1.0e-12))
        A[j, j, r] = s
        for i in range(j + 1, nf):
            t = A[i, j, r]
            for k in range(j):
                t -= A[i, k, r] * A[j, k, r]
            A[i, j, r] = t / s
    for i in range(nf):
        t = dx[i, r]
        for k in range(i):
            t -= A[i, k, r] * dx[k, r]
        dx[i, r] = t / A[i, i, r]
    for ii in range(nf):
        i = nf - 1 - ii
        t = dx[i, r]
        for k in range(i + 1, nf):
            t -= A[k, i, r] * dx[k, r]
        dx[i, r] = t / A[i, i, r]
    # Trust region on the step size, then the limits.
    n2 = float(0.0)
    for i in range(nf):
        n2 += dx[i, r] * dx[i, r]
    sc = float(1.0)
    if n2 > max_step * max_step:
        sc = max_step / wp.sqrt(n2)
    for a in range(nx):
        x[r, a] = best_x[r, a]
    if sc * sc * n2 < stop_step * stop_step:
        active[r] = 0
        return
    for i in range(nf):
        a = free_idx[i]
        x[r, a] = wp.clamp(best_x[r, a] + sc * dx[i, r], var_lo[a], var_hi[a])


def _case(R: int, nx: int, nf: int, T: int, device, rng) -> dict:
    f32 = lambda a, dt=float: wp.array(np.ascontiguousarray(a, np.float32), dtype=dt, device=device)  # noqa: E731
    i32 = lambda a: wp.array(np.ascontiguousarray(a, np.int32), dtype=int, device=device)  # noqa: E731
    P = R
    quat = rng.normal(size=(R, 2 * T, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    free = np.sort(rng.choice(nx, nf, replace=False))
    J = rng.normal(size=(R, 12, nx)) * 0.3
    H = np.einsum("rka,rkb->abr", J, J)
    x = rng.uniform(-0.5, 0.5, (R, nx))
    c = {"ne_in": [i32(np.arange(R)), f32(rng.normal(size=(R, T, 3)), wp.vec3), f32(quat[:, :T], wp.vec4), i32(np.arange(T)),
                   f32(rng.normal(size=(T, 6, nx, R)) * 0.3), f32(rng.normal(size=(P, T, 3)), wp.vec3),
                   f32(quat[:, T:], wp.vec4), f32(np.ones((P, T))), f32(np.full((P, T), 0.1)), i32(free),
                   wp.zeros(0, dtype=int, device=device)],
         "lm_in": [f32(np.full(nx, -0.6)), f32(np.full(nx, 0.6)), 0.3, i32(free), f32(H), f32(rng.normal(size=(nx, R))),
                   f32(rng.uniform(0.5, 1.5, R)), f32(np.ones(R)), f32(np.ones(R)), wp.zeros(0, dtype=float, device=device),
                   2e-4, 2e-3, 1e-5],
         "lm_state": {"active": np.ones(R, np.int32), "x": x.astype(np.float32), "best_x": x.astype(np.float32),
                      "best_cost": np.ones(R, np.float32), "Hb": H.astype(np.float32),
                      "gb": rng.normal(size=(nx, R)).astype(np.float32), "lam": np.full(R, 1e-2, np.float32)},
         "R": R, "nx": nx, "nf": nf}
    return c


def _ne_outs(c, device):
    R, nx = c["R"], c["nx"]
    return [wp.zeros((nx, nx, R), dtype=float, device=device), wp.zeros((nx, R), dtype=float, device=device)] + \
        [wp.zeros(R, dtype=float, device=device) for _ in range(3)]


def _lm_outs(c, device, scratch: bool):
    st = c["lm_state"]
    outs = [wp.array(st[k], dtype=(int if k == "active" else float), device=device)
            for k in ("active", "x", "best_x", "best_cost", "Hb", "gb", "lam")]
    if scratch:
        R, nx = c["R"], c["nx"]
        outs += [wp.zeros((nx, nx, R), dtype=float, device=device), wp.zeros((nx, R), dtype=float, device=device)]
    return outs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default=None)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    wp.init()
    device = wp.get_device(a.device)
    cases = {"track_4096_nf17": (4096, 21, 17), "staged_32768_nf21": (32768, 21, 21)} if device.is_cuda else \
        {"cpu_256_nf17": (256, 21, 17)}
    rng = np.random.default_rng(0)
    res = {"device": device.name, "command": command_line("ik_kernels.py", a, skip=("out",)), "cases": {}}
    print(f"IK kernels on {device.name}: each alone, every row active (shipped vs as at 14eab2f)")
    for name, (R, nx, nf) in cases.items():
        c = _case(R, nx, nf, 2, device, rng)
        row = res["cases"][name] = {}
        outs = {}
        nf = c["nf"]
        for label, kern, dim in (("normal_equations_per_row", normal_equations_per_row, R),
                                 ("normal_equations_shipped", _k.ik_normal_equations, (nf, R))):
            o = _ne_outs(c, device)
            row[label + "_ms"] = 1e3 * time_graph(lambda k=kern, o=o, dim=dim: wp.launch(
                k, dim=dim, device=device, inputs=c["ne_in"], outputs=o), device, a.reps)
            outs[label] = [v.numpy() for v in o]
        # One step from the same state (replays change the state: the outputs compared come
        # from one launch on a fresh copy).
        lo, hi, max_step, free, H, g, cost, perr, rerr, col_min, *stops = c["lm_in"]

        def lm_global(o):
            wp.launch(lm_step_global, dim=R, device=device, inputs=c["lm_in"], outputs=o)

        def lm_shipped(o):
            active, x, best_x, best_cost, Hb, gb, lam = o
            wp.launch(_k.ik_lm_accept, dim=(nf, R), device=device, inputs=[free, H, g, cost, best_cost, active],
                      outputs=[Hb, gb])
            wp.launch(_k.ik_lm_step, dim=R, device=device,
                      inputs=[lo, hi, max_step, free, Hb, gb, cost, perr, rerr, col_min, *stops],
                      outputs=[active, x, best_x, best_cost, lam])

        for label, fn, scratch in (("lm_step_global", lm_global, True), ("lm_step_shipped", lm_shipped, False)):
            o = _lm_outs(c, device, scratch)
            fn(o)
            outs[label] = [v.numpy() for v in o[:7]]
            o = _lm_outs(c, device, scratch)
            row[label + "_ms"] = 1e3 * time_graph(lambda fn=fn, o=o: fn(o), device, a.reps)
        ne_err = max(float(np.abs(x - y).max()) for x, y in zip(outs["normal_equations_per_row"],
                                                                outs["normal_equations_shipped"]))
        lm_err = max(float(np.abs(x - y).max()) for x, y in zip(outs["lm_step_global"], outs["lm_step_shipped"]))
        row["max_abs_diff"] = {"normal_equations": ne_err, "lm_step": lm_err}
        for k, v in row.items():
            if k.endswith("_ms"):
                print(f"{name:20s} {k[:-3]:28s} {v:8.3f} ms")
        print(f"{name:20s} max |diff|: {row['max_abs_diff']}")
    save_json(res, a.out)


if __name__ == "__main__":
    main()
