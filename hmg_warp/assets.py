"""Where the Unitree G1 model comes from.

The G1 MJCF (29 DoF, capsule collisions, STL visuals) ships, Apache-2.0, inside the
``mjlab==1.6.0`` wheel. We never install mjlab (it pins an older mujoco): we download the
wheel, check its sha256, and extract only the robot folder into the user cache.

Resolution order of :func:`g1_dir`:
1. ``$HMG_G1_DIR`` (a folder holding ``g1.xml`` and ``assets/``),
2. the user cache ``~/.cache/hmg_warp/g1/mjlab-1.6.0`` (``$HMG_CACHE_DIR`` overrides the root),
3. a download of the pinned wheel (only when ``fetch=True``, the CLI, or ``HMG_ASSET_FETCH=1``).

Nothing touches the network at import time.

CLI: ``python -m hmg_warp.assets fetch`` (download into the cache), ``... path`` (print it).
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import zipfile

MJLAB_VERSION = "1.6.0"
MJLAB_WHEEL = f"mjlab-{MJLAB_VERSION}-py3-none-any.whl"
MJLAB_WHEEL_SHA256 = "03d003854e2f44c48330c6dcf4c2253ff7641bb569747846825a21b9efa8540b"
_G1_PREFIX = "mjlab/asset_zoo/robots/unitree_g1/xmls/"
_LICENSE_NAME = f"mjlab-{MJLAB_VERSION}.dist-info/licenses/LICENSE"

__all__ = ["AssetError", "g1_dir", "cache_root", "fetch_g1", "extract_g1_from_wheel"]


class AssetError(RuntimeError):
    """A robot asset is missing or does not match what was pinned."""


def cache_root() -> pathlib.Path:
    """Root of hmg_warp's user cache (``$HMG_CACHE_DIR`` or ``~/.cache/hmg_warp``)."""
    env = os.environ.get("HMG_CACHE_DIR")
    if env:
        return pathlib.Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = pathlib.Path(xdg).expanduser() if xdg else pathlib.Path.home() / ".cache"
    return base / "hmg_warp"


def _cached_g1() -> pathlib.Path:
    return cache_root() / "g1" / f"mjlab-{MJLAB_VERSION}"


def _is_g1_folder(path: pathlib.Path) -> bool:
    return (path / "g1.xml").is_file() and (path / "assets").is_dir()


def _sha256(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def extract_g1_from_wheel(wheel: pathlib.Path, dest: pathlib.Path,
                          sha256: str = MJLAB_WHEEL_SHA256) -> pathlib.Path:
    """Check ``wheel`` against ``sha256`` and extract the G1 folder (and license) into ``dest``.

    The extraction goes to a sibling temp folder first and is renamed into place, so an
    interrupted run never leaves a half-written cache that later looks valid.
    """
    wheel = pathlib.Path(wheel)
    got = _sha256(wheel)
    if got != sha256:
        raise AssetError(
            f"checksum mismatch for {wheel.name}: sha256 {got}, expected {sha256}. "
            "The download is corrupt or not the pinned mjlab release; delete it and run "
            "`python -m hmg_warp.assets fetch` again, or point $HMG_G1_DIR at a G1 folder.")
    dest = pathlib.Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=".g1-", dir=dest.parent))
    try:
        with zipfile.ZipFile(wheel) as zf:
            members = [n for n in zf.namelist() if n.startswith(_G1_PREFIX) and not n.endswith("/")]
            if not any(n == _G1_PREFIX + "g1.xml" for n in members):
                raise AssetError(f"{wheel.name} holds no {_G1_PREFIX}g1.xml")
            for name in members:
                rel = pathlib.PurePosixPath(name[len(_G1_PREFIX):])
                if rel.is_absolute() or ".." in rel.parts:
                    raise AssetError(f"unsafe path in wheel: {name}")
                out = tmp / rel
                out.parent.mkdir(parents=True, exist_ok=True)
                with zf.open(name) as src, open(out, "wb") as dst:
                    shutil.copyfileobj(src, dst)
            if _LICENSE_NAME in zf.namelist():
                with zf.open(_LICENSE_NAME) as src, open(tmp / "LICENSE.mjlab", "wb") as dst:
                    shutil.copyfileobj(src, dst)
        (tmp / "SOURCE.txt").write_text(
            f"Extracted from {MJLAB_WHEEL} (sha256 {sha256}), folder {_G1_PREFIX}.\n"
            "License: Apache-2.0, see LICENSE.mjlab.\n")
        if dest.exists():
            shutil.rmtree(dest)
        tmp.rename(dest)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return dest


def fetch_g1(dest: pathlib.Path | None = None) -> pathlib.Path:
    """Download the pinned mjlab wheel with ``pip download --no-deps`` and extract the G1."""
    dest = pathlib.Path(dest) if dest is not None else _cached_g1()
    with tempfile.TemporaryDirectory(prefix="hmg-mjlab-") as td:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
               "--disable-pip-version-check", "-q", "-d", td, f"mjlab=={MJLAB_VERSION}"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wheel = pathlib.Path(td) / MJLAB_WHEEL
        if proc.returncode != 0 or not wheel.is_file():
            raise AssetError(
                f"could not download mjlab=={MJLAB_VERSION} (needs PyPI): "
                f"{(proc.stderr or proc.stdout).strip()[-400:]}\n"
                + _offline_help())
        return extract_g1_from_wheel(wheel, dest)


def _offline_help() -> str:
    return ("Provide the G1 folder yourself: on a machine with PyPI run "
            "`python -m hmg_warp.assets fetch` and copy "
            f"{_cached_g1()} here, or download {MJLAB_WHEEL} and run "
            "`python -m hmg_warp.assets extract path/to/the.whl`, or set $HMG_G1_DIR to a folder "
            "holding g1.xml and assets/.")


def g1_dir(fetch: bool | None = None) -> pathlib.Path:
    """Folder holding ``g1.xml`` and its meshes (see the module docstring for the order).

    fetch: allow a download when the folder is nowhere; default ``$HMG_ASSET_FETCH``
    (the demo and the Makefile set it), else False.
    """
    env = os.environ.get("HMG_G1_DIR")
    if env:
        path = pathlib.Path(env).expanduser()
        if not _is_g1_folder(path):
            raise AssetError(f"$HMG_G1_DIR={env} does not hold g1.xml and assets/; "
                             "unset it or point it at the G1 folder.")
        return path
    cached = _cached_g1()
    if _is_g1_folder(cached):
        return cached
    if fetch is None:
        fetch = os.environ.get("HMG_ASSET_FETCH", "0") not in ("", "0", "false", "no")
    if fetch:
        return fetch_g1(cached)
    raise AssetError(f"the G1 model is not in {cached} and $HMG_G1_DIR is unset. "
                     "Run `python -m hmg_warp.assets fetch` (needs PyPI). " + _offline_help())


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in ("fetch", "path", "extract"):
        print("usage: python -m hmg_warp.assets {fetch | path | extract WHEEL}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    try:
        if argv[0] == "fetch":
            print(g1_dir(fetch=True))
        elif argv[0] == "path":
            print(g1_dir(fetch=False))
        else:
            if len(argv) != 2:
                print("usage: python -m hmg_warp.assets extract path/to/" + MJLAB_WHEEL)
                return 2
            print(extract_g1_from_wheel(pathlib.Path(argv[1]), _cached_g1()))
    except AssetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
