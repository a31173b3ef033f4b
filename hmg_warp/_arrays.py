"""Host-boundary array handling: numpy, Warp or torch in, the same kind out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp


@dataclass
class Incoming:
    """A validated float32 Warp view of a user array, and how to hand results back."""

    array: wp.array
    kind: str  # "numpy" | "warp" | "torch"
    device: wp.context.Device

    def out(self, a: wp.array) -> Any:
        if self.kind == "numpy":
            return a.numpy()
        if self.kind == "torch":
            return wp.to_torch(a)
        return a


def _is_torch(x) -> bool:
    mod = type(x).__module__
    return mod.startswith("torch") and hasattr(x, "data_ptr")


def as_warp_2d(x, name: str, ncols: int, device=None) -> Incoming:
    """Check ``x`` is a (B, ncols) float array and return a float32 Warp view on its device.

    Numpy arrays go to ``device`` (Warp's default if None); Warp and torch arrays stay where
    they are (zero-copy when already float32 and contiguous) and must match ``device`` if given.
    """
    want = wp.get_device(device) if device is not None else None
    if isinstance(x, wp.array):
        kind, shape, dtype = "warp", tuple(x.shape), x.dtype
        if x.ndim != 2 or shape[1] != ncols:
            raise ValueError(f"{name}: expected shape (B, {ncols}), got {shape}")
        if dtype not in (wp.float32, wp.float64):
            raise ValueError(f"{name}: expected float32 values, got Warp dtype {dtype.__name__}")
        if want is not None and x.device != want:
            raise ValueError(f"{name}: is on {x.device} but {want} is needed here; move it "
                             f"(wp.clone(x, device='{want}'))")
        arr = x if dtype == wp.float32 else wp.array(x.numpy().astype(np.float32), device=x.device)
        if not arr.is_contiguous:
            arr = wp.clone(arr)
        return Incoming(arr, kind, arr.device)
    if _is_torch(x):
        import torch

        shape = tuple(x.shape)
        if x.ndim != 2 or shape[1] != ncols:
            raise ValueError(f"{name}: expected shape (B, {ncols}), got {shape}")
        if not x.is_floating_point():
            raise ValueError(f"{name}: expected a float32 tensor, got {x.dtype}")
        dev = wp.device_from_torch(x.device)
        if want is not None and dev != want:
            raise ValueError(f"{name}: tensor is on {x.device} but {want} is needed here; "
                             f"move it with .to('{wp.device_to_torch(want)}')")
        t = x.detach().to(torch.float32).contiguous()
        return Incoming(wp.from_torch(t, dtype=wp.float32), "torch", dev)
    a = np.asarray(x)
    if a.ndim != 2 or a.shape[1] != ncols:
        raise ValueError(f"{name}: expected shape (B, {ncols}), got {a.shape}")
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{name}: expected float values, got dtype {a.dtype}")
    dev = want if want is not None else wp.get_device()
    return Incoming(wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=float, device=dev),
                    "numpy", dev)
