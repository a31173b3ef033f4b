"""Tasks of hmg_warp (installed as ``hmg_warp.tasks``): the nine loco-manipulation tasks
(:mod:`hmg_warp.tasks.benchmark`) and the leg-policy training env (:mod:`hmg_warp.tasks.locomotion`).

    import hmg_warp.tasks as tasks
    tasks.names()                                   # the nine task ids
    env = tasks.make("box_lift", num_envs=2, device="cpu", embodiment="floating")
"""


def names() -> list[str]:
    from hmg_warp.tasks.benchmark import names as _names

    return _names()


def make(name: str, num_envs: int = 1, device=None, embodiment: str = "legged", seed: int = 0, **kw):
    from hmg_warp.tasks.benchmark import make as _make

    return _make(name, num_envs=num_envs, device=device, embodiment=embodiment, seed=seed, **kw)
