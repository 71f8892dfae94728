"""Exceptions raised on bad input or failed work.

Every error's ``str()`` is a single line naming the file (where there is one) and the problem;
the CLI prints it and exits with code 2. Library code raises these and never prints.
"""

from __future__ import annotations

import os


class FaceStimError(Exception):
    """Base class: bad input or a stage that cannot produce a valid result."""

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self.problem = message
        super().__init__(f"{self.path}: {message}" if self.path else message)


class InputError(FaceStimError):
    """A file or argument a user gave cannot be used."""


class ScanError(InputError):
    """A scan file is unreadable, empty, truncated or holds non-finite coordinates."""


class LandmarkError(InputError):
    """A landmark file is unreadable, incomplete, uses an unknown name or is off the surface."""


class AssetError(FaceStimError):
    """A pinned data asset (the CC0 default cohort wheel) is missing or corrupt."""


class ValidationError(FaceStimError):
    """A USD layer written by a stage does not validate."""


class WriteError(FaceStimError):
    """A file could not be written (full disk, permissions); the previous file is left in place."""


class ExpressionError(InputError, ValueError):
    """An expression (FACS action units, intensities, presets, time curves) cannot be used.

    Also a ValueError, so code that calls :mod:`pipeline.model.facs` directly may catch either."""


class RenderError(InputError):
    """A stage or render request cannot be rendered: bad options (resolution, spp), no camera, an
    unsupported light type or material input, an unreadable texture or environment map, or no
    usable Mitsuba variant."""


def read_text_file(path: str | os.PathLike, error: type[FaceStimError], what: str) -> str:
    """The UTF-8 text of ``path``; a missing or unreadable file raises ``error`` naming the file and
    ``what`` it should have been (e.g. ``"design file"``)."""
    try:
        with open(path, encoding="utf-8") as handle:
            return handle.read()
    except FileNotFoundError:
        raise error(f"{what} not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"cannot read the {what}: {getattr(exc, 'strerror', None) or exc}", path) from None
