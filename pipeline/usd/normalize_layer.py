"""normalize.usda: a small override layer that sublayers scan.usdc and carries the normalising
similarity transform as ``xformOp:transform`` on /Subject, plus its parameters in
FaceStimNormalizeAPI (non-destructive: the scan's points stay as imported)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Tf, UsdGeom, Vt

from pipeline.atomic import Staging
from pipeline.errors import InputError
from pipeline.geometry.normalize import REFERENCE_POINTS, Normalization
from pipeline.project import SCAN_LAYER
from pipeline.provenance import Provenance
from pipeline.records import Landmarks, ScanRecord
from pipeline.usd import paths
from pipeline.usd.layers import add_sublayer, new_stage, open_stage, save_stage, set_default_prim
from pipeline.usd.plugin import NORMALIZE_API
from pipeline.usd.scan_layer import read_scan_layer

_NS = "faceStim:normalize:"
_LM = "faceStim:landmarks:"


def usd_matrix(normalization: Normalization) -> Gf.Matrix4d:
    """USD's row-vector form (p' = p M) of the column-vector matrix."""
    return Gf.Matrix4d(*normalization.matrix.T.ravel().tolist())


def write_normalize_layer(path: str | os.PathLike, scan_layer: str | os.PathLike, normalization: Normalization,
                          provenance: Provenance | None = None, staging: Staging | None = None) -> Path:
    """Author ``path`` (normalize.usda) over ``scan_layer``; validated and saved atomically
    (or staged)."""
    path = Path(path)
    stage = new_stage(path)
    add_sublayer(stage, scan_layer, path)
    subject = stage.OverridePrim(paths.SUBJECT)
    set_default_prim(stage, subject)
    xform = UsdGeom.Xformable(subject)
    matrix = usd_matrix(normalization)
    xform.AddTransformOp().Set(matrix)
    subject.AddAppliedSchema(NORMALIZE_API)
    values = {
        "method": (Sdf.ValueTypeNames.Token, normalization.method),
        "scale": (Sdf.ValueTypeNames.Double, float(normalization.scale)),
        "referenceMouthWidth": (Sdf.ValueTypeNames.Double, float(normalization.reference_mouth_width)),
        "mouthWidthBefore": (Sdf.ValueTypeNames.Double, float(normalization.mouth_width_before)),
        "transform": (Sdf.ValueTypeNames.Matrix4d, matrix),
        "referencePoints": (Sdf.ValueTypeNames.TokenArray, Vt.TokenArray(list(REFERENCE_POINTS))),
    }
    for name, (kind, value) in values.items():
        subject.CreateAttribute(_NS + name, kind, variability=Sdf.VariabilityUniform).Set(value)
    return save_stage(stage, path, validate=True, provenance=provenance, staging=staging)


def read_normalized_scan(path: str | os.PathLike) -> tuple[ScanRecord, dict]:
    """The scan of a composed normalize.usda in the normalised frame (mm): points and landmarks
    transformed by the scan prim's local-to-world matrix; and the normalisation parameters
    {method, scale, mouthWidthBefore}."""
    record = read_scan_layer(path)
    stage = open_stage(path)
    prim = stage.GetPrimAtPath(paths.SCAN)
    world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(0.0), dtype=np.float64)
    apply = lambda p: np.asarray(p, np.float64) @ world[:3, :3] + world[3, :3]  # noqa: E731
    record.scan.points = apply(record.scan.points)
    record.scan.units = "mm"
    if record.scan.normals is not None:  # directions: the rotation only (the scale is uniform)
        turned = record.scan.normals @ world[:3, :3]
        record.scan.normals = turned / np.linalg.norm(turned, axis=1, keepdims=True)
    record.landmarks = record.landmarks.mapped(apply)
    subject = stage.GetPrimAtPath(paths.SUBJECT)
    return record, {n: subject.GetAttribute(_NS + n).Get() for n in ("method", "scale", "mouthWidthBefore")}


def read_normalized_landmarks(path: str | os.PathLike) -> Landmarks:
    """Only the landmarks of a composed normalize.usda, in the normalised frame (mm): reads no
    points, so a group of 60 subjects takes milliseconds."""
    stage = open_stage(path)
    prim = stage.GetPrimAtPath(paths.SCAN)
    world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(0.0), dtype=np.float64)
    names = [str(n) for n in prim.GetAttribute(_LM + "names").Get() or []]
    positions = np.asarray(prim.GetAttribute(_LM + "positions").Get(), np.float64).reshape(-1, 3)
    positions = positions @ world[:3, :3] + world[3, :3]
    return Landmarks(dict(zip(names, positions)), str(prim.GetAttribute(_LM + "source").Get()))


@dataclass(frozen=True)
class NormalizationRecord:
    """What a metric model reads of a subject's normalisation (normalize.usda, and scan.usdc's units).

    scale : normalised mm per scan unit (faceStim:normalize:scale); method : "paper" or "rigid";
    declared_units : the scan's faceStim:scan:declaredUnits ("mm" assumed for "rigid", which
    refuses scans of unknown units); mouth_width : the scan's mouth width before normalisation
    (scan units; mm when the units are known).
    """

    scale: float
    method: str
    declared_units: str
    mouth_width: float

    @property
    def metric(self) -> bool:
        """True when the scan's size is known, so points / scale are millimetres."""
        return self.declared_units != "unknown"


def _open_layer(path: Path):
    """The layer file alone (no sublayers, no composition), or None when it is absent or unreadable."""
    if not path.is_file():
        return None
    try:
        return Sdf.Layer.OpenAsAnonymous(str(path))
    except Tf.ErrorException:  # a corrupt file
        return None


def _layer_value(layer, path: Path, prim: Sdf.Path, name: str):
    spec = layer.GetAttributeAtPath(prim.AppendProperty(name))
    if spec is None or spec.default is None:
        raise InputError(f"no {name} on {prim}", path)
    return spec.default


def read_normalization(normalize_path: str | Path, scan_path: str | Path | None = None) -> NormalizationRecord:
    """The normalisation record of one subject, read from the two layer files alone (no composed
    stage, no points: milliseconds). ``scan_path`` (default: ``scan.usdc`` beside it) is read only
    for a "paper" normalisation. InputError naming the file for a missing or bad value."""
    normalize_path = Path(normalize_path)
    scan_path = normalize_path.with_name(SCAN_LAYER) if scan_path is None else Path(scan_path)
    layer = _open_layer(normalize_path)
    if layer is None:
        raise InputError("cannot read the normalisation layer", normalize_path)
    ns = _NS
    scale = float(_layer_value(layer, normalize_path, paths.SUBJECT, ns + "scale"))
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"{ns}scale is {scale!r}, not a finite number > 0", normalize_path)
    method = str(_layer_value(layer, normalize_path, paths.SUBJECT, ns + "method"))
    mouth = float(_layer_value(layer, normalize_path, paths.SUBJECT, ns + "mouthWidthBefore"))
    if method == "rigid":
        return NormalizationRecord(scale, method, "mm", mouth)
    scan = _open_layer(scan_path)
    if scan is None:
        raise InputError(f"cannot read the scan layer {normalize_path.name} sublayers (needed for its units)", scan_path)
    spec = scan.GetAttributeAtPath(paths.SCAN.AppendProperty("faceStim:scan:declaredUnits"))
    units = "unknown" if spec is None or spec.default is None else str(spec.default)  # the schema's fallback
    return NormalizationRecord(scale, method, units, mouth)
