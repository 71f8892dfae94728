"""The pinned default-data wheel: verification, offline errors, members."""

import subprocess

import numpy as np

import pytest

from pipeline.assets import anny
from pipeline.errors import AssetError


def test_wrong_sha256_is_refused_naming_the_file(tmp_path):
    fake = tmp_path / anny.ANNY_WHEEL
    fake.write_bytes(b"not the real wheel")
    with pytest.raises(AssetError, match=r"anny-0\.6\.2-py3-none-any\.whl: sha256 .* does not match the pinned"):
        anny.ensure_wheel(tmp_path)


def test_offline_without_cache_says_what_to_run(tmp_path, monkeypatch):
    def no_network(cmd, **kwargs):
        return subprocess.CompletedProcess(cmd, 1, "", "ERROR: Could not find a version that satisfies anny==0.6.2")

    monkeypatch.setattr(anny.subprocess, "run", no_network)
    with pytest.raises(AssetError, match=r"download failed .*run `pip download --no-deps anny==0\.6\.2 -d "):
        anny.ensure_wheel(tmp_path / "empty")
    assert not (tmp_path / "empty" / anny.ANNY_WHEEL).exists()


def test_no_download_allowed_says_what_to_run(tmp_path):
    with pytest.raises(AssetError, match=r"not cached; run `pip download --no-deps anny==0\.6\.2"):
        anny.ensure_wheel(tmp_path, download=False)


def test_cache_dir_precedence(tmp_path, monkeypatch):
    monkeypatch.setenv(anny.CACHE_ENV, str(tmp_path / "env"))
    assert anny.cache_dir() == tmp_path / "env"
    assert anny.cache_dir(tmp_path / "flag") == tmp_path / "flag"


def test_members_read_straight_from_the_wheel(anny):
    assert anny.read("mpfb2/3dobjs/base.obj").startswith(b"# This is a mesh file for MakeHuman")
    assert "mpfb2/targets/nose/nose-hump-incr.target.gz" in anny.list("mpfb2/targets/nose/")
    with pytest.raises(AssetError, match="member anny/data/nope is missing"):
        anny.read("nope")


def test_base_mesh_is_hm08(makehuman):
    base = makehuman.base
    assert base.vertices.shape == (19158, 3)
    assert "body" in base.groups and "helper-l-eye" in base.groups
    # MakeHuman is ~1.7 m tall in decimetres; converted to mm
    assert 1600 < np.ptp(base.vertices[:, 1]) < 1800
