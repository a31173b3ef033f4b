"""The benchmark props as USD files (authored by `python -m hmg_warp.props`)."""
