"""Task scenes of hmg_warp (installed as ``hmg_warp.tasks``)."""
