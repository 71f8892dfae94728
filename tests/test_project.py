"""pipeline.project: the on-disk contract."""

from __future__ import annotations

import pytest

from pipeline.errors import InputError
from pipeline.project import FACE_LAYER, MODEL_LAYER, NORMALIZE_LAYER, RESAMPLE_LAYER, SCAN_LAYER, Project


def test_paths(tmp_path):
    p = Project(tmp_path, scans=tmp_path / "scans")
    assert p.scan_layer("s001") == tmp_path / "subjects" / "s001" / SCAN_LAYER
    assert p.normalize_layer("s001") == tmp_path / "subjects" / "s001" / NORMALIZE_LAYER
    assert p.resample_layer("s001") == tmp_path / "subjects" / "s001" / RESAMPLE_LAYER
    assert p.model_layer == tmp_path / MODEL_LAYER and p.fit_layer == tmp_path / "fit.usdc"
    assert p.face_layer("avg") == tmp_path / "faces" / "avg" / FACE_LAYER
    assert p.rig_layer("avg") == tmp_path / "faces" / "avg" / "rig.usdc"
    assert p.stimulus_layer("gaze") == tmp_path / "stimuli" / "gaze" / "stimulus.usda"
    assert p.render_dir("gaze") == tmp_path / "renders" / "gaze"
    with pytest.raises(InputError, match=r"face name '\.\./x' must start with a letter or digit"):
        p.face_layer("../x")
    with pytest.raises(InputError, match="subject id 'a/b' must start"):
        p.scan_layer("a/b")


def test_listing_and_selection(tmp_path):
    p = Project(tmp_path)
    assert p.subject_ids() == []
    for sid, layers in {"s002": [SCAN_LAYER], "s001": [SCAN_LAYER, NORMALIZE_LAYER], ".hidden": [SCAN_LAYER]}.items():
        for layer in layers:
            (tmp_path / "subjects" / sid).mkdir(parents=True, exist_ok=True)
            (tmp_path / "subjects" / sid / layer).write_bytes(b"")
    (tmp_path / "subjects" / "s003").mkdir()
    (tmp_path / "subjects" / "s003" / ".scan.1.0123abcd.tmp.usdc").write_bytes(b"")  # an interrupted write
    assert p.subject_ids(SCAN_LAYER) == ["s001", "s002"]
    assert p.subject_ids(NORMALIZE_LAYER) == ["s001"]
    assert p.select("s002, s001", SCAN_LAYER) == ["s002", "s001"]
    assert p.select(None, NORMALIZE_LAYER) == ["s001"]
    with pytest.raises(InputError, match=r"s002/normalize\.usda: no normalize\.usda \(run `facestim normalize` first\)"):
        p.select(["s002"], NORMALIZE_LAYER, needed_by="normalize")
    with pytest.raises(InputError, match=r"subjects: no subjects with resample\.usdc \(run `facestim resample` first\)"):
        p.select(None, RESAMPLE_LAYER, needed_by="resample")
    with pytest.raises(ValueError, match="'model.usdc' is not a subject layer"):
        p.subject_ids(MODEL_LAYER)
