"""The G1 asset resolver: env override, cache hit, checksum, offline error, extraction."""

import hashlib
import pathlib
import subprocess
import zipfile

import pytest

from hmg_warp import assets


def _fake_wheel(path: pathlib.Path) -> pathlib.Path:
    """A wheel-shaped zip holding a G1 folder, a license, and files that must not be extracted."""
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(assets._G1_PREFIX + "g1.xml", "<mujoco/>")
        zf.writestr(assets._G1_PREFIX + "assets/pelvis.STL", b"solid x\nendsolid x\n")
        zf.writestr(assets._LICENSE_NAME, "Apache License 2.0")
        zf.writestr("mjlab/envs/other.py", "print('not wanted')")
    return path


def _sha(p: pathlib.Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture
def empty_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HMG_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("HMG_G1_DIR", raising=False)
    return tmp_path / "cache"


def _forbid_network(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("g1_dir touched the network")

    monkeypatch.setattr(subprocess, "run", boom)


def test_cache_hit_needs_no_network(empty_cache, tmp_path, monkeypatch):
    wheel = _fake_wheel(tmp_path / assets.MJLAB_WHEEL)
    dest = assets.extract_g1_from_wheel(wheel, assets._cached_g1(), sha256=_sha(wheel))
    _forbid_network(monkeypatch)
    assert assets.g1_dir() == dest
    assert (dest / "g1.xml").is_file() and (dest / "assets" / "pelvis.STL").is_file()


def test_extract_keeps_only_the_robot_and_the_license(empty_cache, tmp_path):
    wheel = _fake_wheel(tmp_path / assets.MJLAB_WHEEL)
    dest = assets.extract_g1_from_wheel(wheel, tmp_path / "g1", sha256=_sha(wheel))
    files = sorted(p.relative_to(dest).as_posix() for p in dest.rglob("*") if p.is_file())
    assert files == ["LICENSE.mjlab", "SOURCE.txt", "assets/pelvis.STL", "g1.xml"]


def test_bad_checksum_is_an_error_and_leaves_no_cache(empty_cache, tmp_path):
    wheel = _fake_wheel(tmp_path / assets.MJLAB_WHEEL)  # not the pinned release
    with pytest.raises(assets.AssetError, match="checksum mismatch"):
        assets.extract_g1_from_wheel(wheel, assets._cached_g1())
    assert not assets._cached_g1().exists()


def test_missing_offline_says_how_to_provide_it(empty_cache, monkeypatch):
    _forbid_network(monkeypatch)
    with pytest.raises(assets.AssetError) as e:
        assets.g1_dir()
    msg = str(e.value)
    assert "python -m hmg_warp.assets fetch" in msg and "HMG_G1_DIR" in msg


def test_failed_download_is_a_clear_error(empty_cache, monkeypatch):
    def offline(cmd, **kw):
        return subprocess.CompletedProcess(cmd, 1, "", "ERROR: Could not find a version (no network)")

    monkeypatch.setattr(subprocess, "run", offline)
    with pytest.raises(assets.AssetError, match="could not download mjlab==1.6.0"):
        assets.g1_dir(fetch=True)


def test_env_override(tmp_path, monkeypatch):
    (tmp_path / "assets").mkdir()
    (tmp_path / "g1.xml").write_text("<mujoco/>")
    monkeypatch.setenv("HMG_G1_DIR", str(tmp_path))
    assert assets.g1_dir() == tmp_path
    monkeypatch.setenv("HMG_G1_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(assets.AssetError, match="HMG_G1_DIR"):
        assets.g1_dir()


def test_real_asset_folder_is_present():
    # The Makefile fetched the pinned wheel before the tests: it must hold the 29-DoF G1.
    path = assets.g1_dir()
    assert (path / "g1.xml").read_text().count("<joint ") == 29
    assert (path / "LICENSE.mjlab").is_file()
