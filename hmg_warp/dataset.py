"""``python -m hmg_warp.dataset merge OUT IN [IN ...]``: an alias of :mod:`hmg_warp.datasets`."""

from hmg_warp.datasets import main

if __name__ == "__main__":
    main()
