"""How far a squeezed box slides between two G1 palm blocks (CPU, a few seconds).

Two palm blocks with the G1's palm geometry and contact parameters (``hmg_warp.robot``: size,
condim 4, friction, priority; the robot's solver options: implicitfast, elliptic cones,
impratio 10, 20 iterations) squeeze the 1 kg task box with a constant force while a stiff servo
bobs both up and down (a walking pelvis's bob). Prints the box's slide relative to the palms,
in plain MuJoCo and in mujoco-warp on the CPU device:

    python bench/palm_squeeze.py --squeeze-n 30 --bob-m 0.03 --bob-hz 2

(2026-12-24: under 2 mm in 6 s at 30 N, still or bobbed 3 cm at 2 Hz, in both: the contact
model alone does not let a squeezed box creep down the palms.)
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np


def _xml(iterations: int | None = None) -> str:
    """The scene, its palms' geometry and contact parameters and its solver options read from
    the legged G1 model (so the check follows the robot's definition)."""
    import mujoco as mj

    from hmg_warp.props import DIMS
    from hmg_warp.robot import G1

    rm = G1("legged").model
    g = rm.geom("left_palm_collision")
    px, py, pz = g.size
    fr = " ".join(f"{v:g}" for v in g.friction)
    palm = f'type="box" size="{px} {py} {pz}" mass="0.5" condim="{int(g.condim[0])}" friction="{fr}" priority="{int(g.priority[0])}"'
    o = rm.opt
    integrator = mj.mjtIntegrator(o.integrator).name.removeprefix("mjINT_").lower()
    cone = mj.mjtCone(o.cone).name.removeprefix("mjCONE_").lower()
    bx, by, bz = (v / 2 for v in DIMS["box"]["size"])
    mass = DIMS["box"]["mass"]
    bodies = "".join(
        f'<body name="{n}" pos="0 {s * (by + py)} 0.5"><joint name="{n}y" type="slide" axis="0 1 0"/>'
        f'<joint name="{n}z" type="slide" axis="0 0 1"/><geom {palm}/></body>' for n, s in (("L", 1), ("R", -1)))
    return f"""<mujoco><option timestep="{o.timestep:g}" integrator="{integrator}" cone="{cone}"
    impratio="{o.impratio:g}" iterations="{o.iterations if iterations is None else iterations}" ls_iterations="{o.ls_iterations}"/><worldbody>{bodies}
    <body name="box" pos="0 0 0.5"><freejoint/><geom type="box" size="{bx} {by} {bz}" mass="{mass}"/></body>
    </worldbody><actuator><motor joint="Ly"/><motor joint="Ry"/>
    <position joint="Lz" kp="2000" kv="100"/><position joint="Rz" kp="2000" kv="100"/></actuator></mujoco>"""


def slide(squeeze_n: float, bob_m: float, bob_hz: float, seconds: float, backend: str,
          iterations: int | None = None) -> float:
    """The box's drop relative to the left palm over ``seconds`` [m] (positive: slid down)."""
    m = mujoco.MjModel.from_xml_string(_xml(iterations))
    d = mujoco.MjData(m)
    L, box = m.body("L").id, m.body("box").id
    steps = int(round(seconds / m.opt.timestep))
    t = np.arange(steps) * m.opt.timestep
    ctrl = np.zeros((steps, 4), np.float32)
    ctrl[:, 0], ctrl[:, 1] = -squeeze_n, squeeze_n
    ctrl[:, 2:] = (bob_m * np.sin(2 * np.pi * bob_hz * t))[:, None]
    if backend == "mujoco":
        rel = []
        for c in ctrl:
            d.ctrl[:] = c
            mujoco.mj_step(m, d)
            rel.append(d.xpos[box, 2] - d.xpos[L, 2])
    else:
        import mujoco_warp as mjw
        import warp as wp

        with wp.ScopedDevice("cpu"):
            mm, dd = mjw.put_model(m), mjw.put_data(m, d, nconmax=64, njmax=128)
            rel = []
            for c in ctrl:
                dd.ctrl.assign(c[None])
                mjw.step(mm, dd)
                x = dd.xpos.numpy()[0]
                rel.append(x[box, 2] - x[L, 2])
    settle = int(round(0.5 / m.opt.timestep))  # the squeeze's first contact
    return float(rel[settle] - rel[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--squeeze-n", type=float, default=30.0)
    p.add_argument("--bob-m", type=float, default=0.03)
    p.add_argument("--bob-hz", type=float, default=2.0)
    p.add_argument("--seconds", type=float, default=6.0)
    a = p.parse_args()
    for backend in ("mujoco", "warp"):
        for bob in (0.0, a.bob_m):
            s = slide(a.squeeze_n, bob, a.bob_hz, a.seconds, backend)
            print(f"{backend:7s} squeeze {a.squeeze_n:.0f} N, bob {bob * 100:.0f} cm at {a.bob_hz:g} Hz: "
                  f"the box slid {s * 1000:+.1f} mm in {a.seconds:g} s")


if __name__ == "__main__":
    main()
