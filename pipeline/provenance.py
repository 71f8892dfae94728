"""What a layer was made from, so an unchanged build does nothing (pure Python; no pxr).

Every layer a stage writes records a :class:`Provenance` in its root layer's ``customLayerData``
under the key ``faceStim`` (authored by :func:`pipeline.usd.layers.save_stage`)::

    customLayerData = {
        dictionary faceStim = {
            string stage = "normalize"              # the stage that wrote the layer
            string facestimVersion = "0.1.0"
            string config = "{\"method\": ...}"     # the stage Config as canonical JSON
            dictionary inputs = {                   # what it read: name -> hex SHA-256 of the bytes
                string "scan.usdc" = "9f2c..."
            }
            dictionary notes = { ... }              # facts kept beside the inputs, not in the key
            string key = "51ab..."                  # SHA-256 of stage, version, config and inputs
        }
    }

A stage reruns a layer when the key it would record now differs from the recorded one: a changed
input file (by content, not date), a changed Config, or another facestim version. Hashes of files
are memoised per process by (path, size, mtime, inode), so a build hashes each file once.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from pipeline import __version__

#: customLayerData key of the provenance dictionary.
LAYER_DATA_KEY = "faceStim"

_FILE_HASHES: dict[tuple, str] = {}


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes (memoised while the file's size, mtime and inode stay)."""
    path = Path(path)
    st = path.stat()
    memo = (str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ino)
    if memo not in _FILE_HASHES:
        digest = hashlib.sha256()
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
        _FILE_HASHES[memo] = digest.hexdigest()
    return _FILE_HASHES[memo]


def plain(value):
    """A JSON-able form of configs and values: dataclasses -> dicts, tuples -> lists, paths -> str."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                if f.metadata.get("provenance", True)}
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    return value


def canonical_json(value) -> str:
    return json.dumps(plain(value), sort_keys=True, separators=(",", ":"))


def digest(value) -> str:
    """Hex SHA-256 of the canonical JSON of ``value``."""
    return hashlib.sha256(canonical_json(value).encode()).hexdigest()


@dataclass(frozen=True)
class Provenance:
    """stage : stage name; config : the stage Config (a dataclass); inputs : name -> hex SHA-256;
    notes : name -> string recorded beside the inputs but not part of the key (e.g. what a
    group reference was computed from, so a rerun can reuse it)."""

    stage: str
    config: object
    inputs: dict[str, str] = field(default_factory=dict)
    version: str = __version__
    notes: dict[str, str] = field(default_factory=dict)

    @property
    def config_json(self) -> str:
        return canonical_json(self.config)

    @property
    def key(self) -> str:
        return digest({"stage": self.stage, "version": self.version, "config": self.config_json,
                       "inputs": dict(sorted(self.inputs.items()))})

    def to_layer_data(self) -> dict:
        """The dictionary authored under customLayerData[LAYER_DATA_KEY]."""
        return {"stage": self.stage, "facestimVersion": self.version, "config": self.config_json,
                "inputs": dict(sorted(self.inputs.items())), "notes": dict(sorted(self.notes.items())),
                "key": self.key}


def recorded_key(layer_data: dict | None) -> str | None:
    """The key recorded in a layer's customLayerData (None when it has none)."""
    entry = (layer_data or {}).get(LAYER_DATA_KEY)
    return entry.get("key") if isinstance(entry, dict) else None


def recorded_inputs(layer_data: dict | None, what: str = "inputs") -> dict[str, str]:
    """The recorded ``inputs`` (or ``notes``) of a layer's customLayerData ({} when none)."""
    entry = (layer_data or {}).get(LAYER_DATA_KEY)
    return dict(entry.get(what, {})) if isinstance(entry, dict) else {}
