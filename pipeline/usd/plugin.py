"""Registration of the codeless ``faceStim`` schema plugin (schemas/ in the repository).

``Usd.SchemaRegistry`` is built once, the first time anything asks it for a prim definition;
a schema plugin registered after that is never seen ("Cannot find a valid schema for the
provided schema identifier"). ``pipeline.usd`` therefore calls :func:`register_schemas` on
import: import ``pipeline.usd`` (or any of its modules) before other code touches pxr.Usd.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from pxr import Plug, Usd

import pipeline.schemas
from pipeline.errors import FaceStimError

logger = logging.getLogger(__name__)

#: The folder holding plugInfo.json, generatedSchema.usda and schema.usda.
SCHEMA_DIR = Path(pipeline.schemas.__file__).resolve().parent

#: Schema identifiers, as passed to ``UsdPrim.ApplyAPI`` / ``HasAPI``.
SCAN_API = "FaceStimScanAPI"
LANDMARKS_API = "FaceStimLandmarksAPI"
SUBJECT_API = "FaceStimSubjectAPI"
NORMALIZE_API = "FaceStimNormalizeAPI"
RESAMPLE_API = "FaceStimResampleAPI"
MODEL_API = "FaceStimMorphableModelAPI"
EXPRESSION_API = "FaceStimExpressionModelAPI"
RIG_API = "FaceStimRigAPI"
FIT_API = "FaceStimFitAPI"
EYES_API = "FaceStimEyesAPI"
EYE_API = "FaceStimEyeAPI"
GAZE_API = "FaceStimGazeAPI"
RENDER_SETTINGS_API = "FaceStimRenderSettingsAPI"
SCHEMA_IDENTIFIERS: tuple[str, ...] = (SCAN_API, LANDMARKS_API, SUBJECT_API, NORMALIZE_API, RESAMPLE_API, MODEL_API,
                                       EXPRESSION_API, RIG_API, FIT_API, EYES_API, EYE_API, GAZE_API,
                                       RENDER_SETTINGS_API)

_lock = threading.Lock()
_registered = False


class SchemaPluginError(FaceStimError):
    """The faceStim schema plugin could not be registered (an installation or import-order bug)."""


def register_schemas() -> Path:
    """Register the faceStim schema plugin with USD; safe to call any number of times.

    Returns the plugin folder. Raises :class:`SchemaPluginError` naming the folder when the
    plugin cannot be registered or its schemas are not visible to ``Usd.SchemaRegistry``
    (e.g. because the registry was built before this call).
    """
    global _registered
    with _lock:
        if _registered:
            return SCHEMA_DIR
        plug_info = SCHEMA_DIR / "plugInfo.json"
        if not plug_info.is_file():
            raise SchemaPluginError("plugInfo.json is missing (run python schemas/generate.py)", SCHEMA_DIR)
        plugins = Plug.Registry().RegisterPlugins(str(SCHEMA_DIR))
        logger.debug("registered %d USD plugin(s) from %s", len(plugins), SCHEMA_DIR)
        missing = [name for name in SCHEMA_IDENTIFIERS if not _has_definition(name)]
        if missing:
            raise SchemaPluginError(
                f"schemas {', '.join(missing)} are not in Usd.SchemaRegistry after registering the "
                "plugin; import pipeline.usd before anything else uses pxr.Usd schemas", SCHEMA_DIR)
        _registered = True
        return SCHEMA_DIR


def _has_definition(identifier: str) -> bool:
    """True when the schema registry knows the single-apply API schema ``identifier``."""
    return Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(identifier) is not None
