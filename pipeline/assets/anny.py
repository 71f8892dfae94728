"""Provider for the CC0 default data: the pinned PyPI wheel ``anny==0.6.2``.

The wheel is fetched with ``pip download --no-deps`` into a user cache folder, verified against
its pinned sha256 and read as a zip archive; it is never installed (it pulls torch and warp) and
its data is never copied into the repository. Cache folder: the ``cache`` argument (CLI
``--cache``), else ``$FACESTIM_CACHE``, else ``$XDG_CACHE_HOME/facestim`` (``~/.cache/facestim``).
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from functools import lru_cache
from pathlib import Path

from pipeline.atomic import atomic_write
from pipeline.errors import AssetError
from pipeline.provenance import file_sha256

log = logging.getLogger(__name__)

ANNY_VERSION = "0.6.2"
ANNY_WHEEL = f"anny-{ANNY_VERSION}-py3-none-any.whl"
ANNY_SHA256 = "bad70bdc2be0dfa9880d60129c3a1339678f08f493184f637dc2825c3e27b8d2"
CACHE_ENV = "FACESTIM_CACHE"


def cache_dir(cache: str | os.PathLike | None = None) -> Path:
    """The folder holding the cached wheel (not created here)."""
    if cache is not None:
        return Path(cache)
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "facestim"


def _download_hint(folder: Path) -> str:
    return (f"run `pip download --no-deps anny=={ANNY_VERSION} -d {folder}` on a machine with network "
            f"access (or set {CACHE_ENV} to a folder holding {ANNY_WHEEL})")


def verify_wheel(path: Path) -> None:
    """Raise AssetError naming the file when its sha256 is not the pinned one."""
    got = file_sha256(path)
    if got != ANNY_SHA256:
        raise AssetError(
            f"sha256 {got[:16]}… does not match the pinned {ANNY_SHA256[:16]}… for anny {ANNY_VERSION}; "
            f"delete the file and {_download_hint(path.parent)}", path)


def _download(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder, prefix=".download-") as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--disable-pip-version-check",
               "-q", f"anny=={ANNY_VERSION}", "-d", tmp]
        log.info("downloading the CC0 default data: %s", " ".join(cmd))
        try:
            result = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise AssetError(f"could not run pip to fetch the default data ({exc}); {_download_hint(folder)}",
                             folder / ANNY_WHEEL) from None
        fetched = Path(tmp) / ANNY_WHEEL
        if result.returncode != 0 or not fetched.exists():
            last = (result.stderr or result.stdout).strip().splitlines()[-1:] or ["no output"]
            raise AssetError(f"no cached wheel and the download failed ({last[0]}); {_download_hint(folder)}",
                             folder / ANNY_WHEEL)
        verify_wheel(fetched)
        atomic_write(folder / ANNY_WHEEL, lambda tmp: os.replace(fetched, tmp))
    return folder / ANNY_WHEEL


def ensure_wheel(cache: str | os.PathLike | None = None, download: bool = True) -> Path:
    """Path of the verified cached wheel, downloading it first when absent and ``download`` is True."""
    folder = cache_dir(cache)
    path = folder / ANNY_WHEEL
    if path.exists():
        verify_wheel(path)
        return path
    if not download:
        raise AssetError(f"the default data is not cached; {_download_hint(folder)}", path)
    return _download(folder)


class AnnyData:
    """Read-only access to members of the verified wheel (paths relative to ``anny/data/``)."""

    def __init__(self, wheel: Path):
        self.wheel = Path(wheel)
        self._zip = zipfile.ZipFile(self.wheel)

    def read(self, member: str) -> bytes:
        """Bytes of ``anny/data/<member>``; AssetError naming the member when absent."""
        try:
            return self._zip.read(f"anny/data/{member}")
        except KeyError:
            raise AssetError(f"member anny/data/{member} is missing from the wheel", self.wheel) from None

    def list(self, prefix: str) -> list[str]:
        """Sorted member names under ``anny/data/<prefix>``, relative to ``anny/data/``."""
        full = f"anny/data/{prefix}"
        return sorted(n[len("anny/data/"):] for n in self._zip.namelist() if n.startswith(full) and not n.endswith("/"))


@lru_cache(maxsize=4)
def _open(path: str) -> AnnyData:
    return AnnyData(Path(path))


def default_data(cache: str | os.PathLike | None = None, download: bool = True) -> AnnyData:
    """The verified default data, opened once per process."""
    return _open(str(ensure_wheel(cache, download)))


def copy_wheel_into(cache: str | os.PathLike, wheel: Path) -> Path:
    """Place an already downloaded wheel in a cache folder after verifying it (for offline machines)."""
    verify_wheel(Path(wheel))
    folder = cache_dir(cache)
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / ANNY_WHEEL
    shutil.copyfile(wheel, target)
    return target
