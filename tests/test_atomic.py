"""pipeline.atomic: the one atomic writer and the one staging scheme."""

from __future__ import annotations

import errno
import os

import pytest

from pipeline.atomic import Staging, atomic_write, atomic_write_bytes, is_temp, remove_stale_temps, temp_path
from pipeline.errors import WriteError


def test_temp_names_are_hidden_beside_the_target_with_its_suffix(tmp_path):
    tmp = temp_path(tmp_path / "model.usdc")
    assert tmp.parent == tmp_path and tmp.name.startswith(".model.") and tmp.suffix == ".usdc"
    assert is_temp(tmp) and not is_temp(tmp_path / "model.usdc")
    assert f".{os.getpid()}." in tmp.name


def test_atomic_write_replaces_and_cleans_up_on_failure(tmp_path):
    target = tmp_path / "a" / "x.txt"
    atomic_write_bytes(target, b"one")
    assert target.read_bytes() == b"one"

    def fails(tmp):
        tmp.write_bytes(b"half")
        raise RuntimeError("writer crashed")

    with pytest.raises(RuntimeError, match="writer crashed"):
        atomic_write(target, fails)
    assert target.read_bytes() == b"one" and sorted(p.name for p in target.parent.iterdir()) == ["x.txt"]


def test_a_full_disk_is_one_line_naming_the_file(tmp_path):
    target = tmp_path / "x.usdc"
    target.write_bytes(b"previous")

    def full(tmp):
        tmp.write_bytes(b"par")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(WriteError) as info:
        atomic_write(target, full)
    assert str(info.value) == f"{target}: no space left on the device; nothing was changed (free some space and rerun)"
    assert target.read_bytes() == b"previous" and [p.name for p in tmp_path.iterdir()] == ["x.usdc"]

    def denied(tmp):
        raise PermissionError(errno.EACCES, "Permission denied")

    with pytest.raises(WriteError, match=r"x\.usdc: cannot write the file: Permission denied$"):
        atomic_write(target, denied)


def test_staging_lands_all_or_nothing(tmp_path):
    a, b = tmp_path / "s1" / "a.txt", tmp_path / "s2" / "deep" / "b.txt"
    a.parent.mkdir()
    a.write_bytes(b"old a")
    with pytest.raises(ValueError, match="second subject failed"):
        with Staging() as batch:
            batch.write(a, lambda tmp: tmp.write_bytes(b"new a"))
            batch.write(b, lambda tmp: tmp.write_bytes(b"new b"))
            assert a.read_bytes() == b"old a" and not b.exists()  # nothing moved yet
            raise ValueError("second subject failed")
    assert a.read_bytes() == b"old a" and not (tmp_path / "s2").exists()  # created folders removed
    assert [p.name for p in a.parent.iterdir()] == ["a.txt"]
    with Staging() as batch:
        batch.write(a, lambda tmp: tmp.write_bytes(b"new a"))
        batch.write(b, lambda tmp: tmp.write_bytes(b"new b"))
    assert a.read_bytes() == b"new a" and b.read_bytes() == b"new b"
    assert batch.targets == []


def test_stale_temps_of_dead_processes_are_removed(tmp_path):
    dead = tmp_path / "sub" / ".scan.999999999.0123abcd.tmp.usdc"
    dead.parent.mkdir()
    dead.write_bytes(b"x")
    alive = tmp_path / f".model.{os.getpid()}.0123abcd.tmp.usdc"
    alive.write_bytes(b"y")
    other = tmp_path / ".hidden.txt"
    other.write_bytes(b"z")
    assert remove_stale_temps(tmp_path) == [dead]
    assert alive.exists() and other.exists() and not dead.exists()
