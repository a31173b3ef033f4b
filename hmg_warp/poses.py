"""Batched pose helpers (quaternions wxyz, MuJoCo's order): torch on any device, numpy on the host.

torch: quat_mul, quat_conj, quat_rotate, quat_rotate_inv, yaw_of, transform_poses, compose_poses,
invert_poses.
numpy: yaw_quat (heading-only quaternions); both: mats_to_quat (rotation matrices, vectorised).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["quat_mul", "quat_conj", "quat_rotate", "quat_rotate_inv", "yaw_of", "transform_poses", "compose_poses",
           "invert_poses", "yaw_quat", "mats_to_quat"]


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    w1, x1, y1, z1 = a.unbind(-1)
    w2, x2, y2, z2 = b.unbind(-1)
    return torch.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], device=q.device, dtype=q.dtype)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate ``v`` (N, 3) by unit quaternions ``q`` (N, 4)."""
    w, u = q[:, :1], q[:, 1:]
    return v * (2.0 * w * w - 1.0) + 2.0 * w * torch.cross(u, v, dim=-1) + 2.0 * u * (u * v).sum(-1, keepdim=True)


def quat_rotate_inv(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate ``v`` (N, 3) by the inverse of ``q`` (N, 4)."""
    w, u = q[:, :1], q[:, 1:]
    return v * (2.0 * w * w - 1.0) - 2.0 * w * torch.cross(u, v, dim=-1) + 2.0 * u * (u * v).sum(-1, keepdim=True)


def yaw_of(q: torch.Tensor) -> torch.Tensor:
    """Heading angle (N,) of quaternions (N, 4)."""
    w, x, y, z = q.unbind(-1)
    return torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def transform_poses(s: torch.Tensor, s0: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """T = s inv(s0) a for poses [pos, quat]: s, s0 (N, 7), a (N, T, 7) or (N, 7)."""
    rel = quat_mul(s[:, 3:], quat_conj(s0[:, 3:]))
    squeeze = a.dim() == 2
    a = a[:, None] if squeeze else a
    n, T = a.shape[:2]
    relT = rel[:, None].expand(n, T, 4).reshape(-1, 4)
    p = s[:, None, :3] + quat_rotate(relT, (a[..., :3] - s0[:, None, :3]).reshape(-1, 3)).view(n, T, 3)
    q = quat_mul(relT, a[..., 3:].reshape(-1, 4)).view(n, T, 4)
    out = torch.cat([p, q], -1)
    return out[:, 0] if squeeze else out


def compose_poses(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a b for poses [pos, quat] (N, 7) each, or a (N, T, 7) with b (N, 7) applied at every T."""
    if a.dim() == 3:
        n, T = a.shape[:2]
        return compose_poses(a.reshape(n * T, 7), b[:, None].expand(n, T, 7).reshape(n * T, 7)).view(n, T, 7)
    return torch.cat([a[:, :3] + quat_rotate(a[:, 3:], b[:, :3]), quat_mul(a[:, 3:], b[:, 3:])], 1)


def invert_poses(a: torch.Tensor) -> torch.Tensor:
    """inv(a) for poses [pos, quat] (N, 7)."""
    return torch.cat([-quat_rotate_inv(a[:, 3:], a[:, :3]), quat_conj(a[:, 3:])], 1)


def yaw_quat(yaw: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions of rotations by ``yaw`` about z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), z, z, np.sin(yaw / 2)], -1)


def mats_to_quat(m):
    """(N, 9) or (N, 3, 3) rotation matrices -> (N, 4) unit quaternions (Shepperd's method);
    numpy in, float64 numpy out; a torch tensor in, a tensor of its dtype on its device out."""
    if isinstance(m, torch.Tensor):
        m, lib = m.reshape(-1, 3, 3), torch
        relu = lambda a: a.clamp(min=0.0)  # noqa: E731
    else:
        m, lib = np.asarray(m, dtype=np.float64).reshape(-1, 3, 3), np
        relu = lambda a: np.maximum(0.0, a)  # noqa: E731
    w = lib.sqrt(relu(1.0 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2])) / 2
    x = lib.sqrt(relu(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2])) / 2
    y = lib.sqrt(relu(1.0 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2])) / 2
    z = lib.sqrt(relu(1.0 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2])) / 2
    x = lib.copysign(x, m[:, 2, 1] - m[:, 1, 2])
    y = lib.copysign(y, m[:, 0, 2] - m[:, 2, 0])
    z = lib.copysign(z, m[:, 1, 0] - m[:, 0, 1])
    q = lib.stack([w, x, y, z], 1)
    return q / (q.norm(dim=1, keepdim=True) if lib is torch else np.linalg.norm(q, axis=1, keepdims=True))
