"""Validation of written layers with ``pxr.UsdValidation`` (usd-core has no usdchecker).

All validators registered with ``UsdValidation.ValidationRegistry`` (core, UsdGeom, UsdShade,
UsdSkel, UsdLux, UsdPhysics, UsdUtils, UsdMedia: 30 in usd-core 26.11) run through one
``UsdValidation.ValidationContext`` over the composed stage. Only errors count; warnings and
infos are logged at debug level.
"""

from __future__ import annotations

import functools
import logging
import os

from pxr import Usd, UsdValidation

from pipeline.errors import ValidationError
from pipeline.usd.layers import open_stage

logger = logging.getLogger(__name__)

#: How many error messages assert_valid quotes.
QUOTED_ERRORS = 3


@functools.lru_cache(maxsize=1)
def _context() -> UsdValidation.ValidationContext:
    """One context with every registered validator (loading them is the slow part)."""
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    return UsdValidation.ValidationContext(validators)


def _describe(error: UsdValidation.ValidationError) -> str:
    """'validator.ErrorName: message' on one line."""
    return f"{error.GetIdentifier()}: {' '.join(error.GetMessage().split())}"


def validation_errors(path_or_stage: str | os.PathLike | Usd.Stage) -> list[str]:
    """Validation errors of a USD file or stage, one line each (empty list: valid).

    A path is opened with :func:`pipeline.usd.layers.open_stage` (InputError if unreadable).
    """
    stage = path_or_stage if isinstance(path_or_stage, Usd.Stage) else open_stage(path_or_stage)
    errors = []
    for result in _context().Validate(stage):
        if result.GetType() == UsdValidation.ValidationErrorType.Error:
            errors.append(_describe(result))
        elif result.GetType() != UsdValidation.ValidationErrorType.None_:
            logger.debug("%s: %s", result.GetType().displayName, _describe(result))
    return errors


def validation_message(errors: list[str]) -> str:
    """One line summarising ``errors``: the count and the first QUOTED_ERRORS messages."""
    shown = "; ".join(errors[:QUOTED_ERRORS])
    more = f" (+{len(errors) - QUOTED_ERRORS} more)" if len(errors) > QUOTED_ERRORS else ""
    return f"{len(errors)} USD validation error(s): {shown}{more}"


def assert_valid(path: str | os.PathLike) -> None:
    """Raise ValidationError naming ``path`` and its first errors if the file does not validate."""
    errors = validation_errors(path)
    if errors:
        raise ValidationError(validation_message(errors), path)
