"""Controller kernels: turn per-world commands into actuator controls."""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def floating_base_track(
    # In:
    cmd: wp.array2d(dtype=float),  # (B, 4): vx, vy (heading frame), yaw_rate, z
    dt_s: float,
    z_rate_m_s: float,
    act_pos: wp.array(dtype=int),  # (4,) position actuators of x, y, z, yaw
    act_vel: wp.array(dtype=int),  # (4,) velocity actuators of x, y, z, yaw
    # In/Out:
    target: wp.array2d(dtype=float),  # (B, 4): integrated x, y, z, yaw
    # Out:
    ctrl_out: wp.array2d(dtype=float),  # (B, nu)
):
    """Integrate a [vx, vy, yaw_rate, z] command into base targets and servo controls."""
    w = wp.tid()
    vx = cmd[w, 0]
    vy = cmd[w, 1]
    wz = cmd[w, 2]
    yaw0 = target[w, 3]
    # Midpoint heading: exact for constant (v, yaw_rate) up to O(dt^3) per step.
    yaw_mid = yaw0 + 0.5 * wz * dt_s
    c = wp.cos(yaw_mid)
    s = wp.sin(yaw_mid)
    vxw = c * vx - s * vy
    vyw = s * vx + c * vy
    # Height follows the command at a bounded rate.
    dz = wp.clamp(cmd[w, 3] - target[w, 2], -z_rate_m_s * dt_s, z_rate_m_s * dt_s)
    vz = dz / dt_s
    target[w, 0] = target[w, 0] + vxw * dt_s
    target[w, 1] = target[w, 1] + vyw * dt_s
    target[w, 2] = target[w, 2] + dz
    target[w, 3] = yaw0 + wz * dt_s
    ctrl_out[w, act_pos[0]] = target[w, 0]
    ctrl_out[w, act_pos[1]] = target[w, 1]
    ctrl_out[w, act_pos[2]] = target[w, 2]
    ctrl_out[w, act_pos[3]] = target[w, 3]
    ctrl_out[w, act_vel[0]] = vxw
    ctrl_out[w, act_vel[1]] = vyw
    ctrl_out[w, act_vel[2]] = vz
    ctrl_out[w, act_vel[3]] = wz
