"""The shipped source demonstrations (HDF5), installed as hmg_warp.source_demos."""
