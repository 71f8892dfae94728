"""FaceStimSubjectAPI on /Subject: authoring and reading a :class:`~pipeline.records.Subject`."""

from __future__ import annotations

from pxr import Usd

from pipeline.errors import InputError
from pipeline.records import Subject
from pipeline.usd.plugin import SUBJECT_API

#: Subject field -> schema attribute.
SUBJECT_ATTRIBUTES: dict[str, str] = {
    "sex": "faceStim:subject:sex",
    "age_years": "faceStim:subject:ageYears",
    "ethnicity": "faceStim:subject:ethnicity",
    "seed": "faceStim:subject:seed",
    "generator": "faceStim:subject:generator",
}


def set_schema_attribute(prim: Usd.Prim, name: str, value) -> None:
    """Author an attribute an applied schema defines (the schema supplies its type)."""
    if not prim.GetAttribute(name).Set(value):
        raise RuntimeError(f"could not set {prim.GetPath()}.{name} to {value!r}")


def author_subject_api(prim: Usd.Prim, subject: Subject) -> None:
    """Apply FaceStimSubjectAPI and author every field (in a fixed order)."""
    prim.ApplyAPI(SUBJECT_API)
    for key, attr_name in SUBJECT_ATTRIBUTES.items():
        set_schema_attribute(prim, attr_name, getattr(subject, key))


def read_subject_api(prim: Usd.Prim) -> Subject | None:
    """The prim's Subject (schema defaults for unauthored fields), or None without the API."""
    if not prim or not prim.HasAPI(SUBJECT_API):
        return None
    try:
        return Subject(**{key: prim.GetAttribute(attr_name).Get() for key, attr_name in SUBJECT_ATTRIBUTES.items()})
    except ValueError as exc:
        raise InputError(f"{prim.GetPath()}: {exc}", prim.GetStage().GetRootLayer().realPath or None) from None
