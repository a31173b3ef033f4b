"""Warp kernels of hmg_warp (installed as ``hmg_warp.kernels``)."""
