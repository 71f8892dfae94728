"""The rig stage on a default-cohort project (2 women, 2 men; metric model): a synthesised face
gets a rig.usdc that validates and reads back with the generic model's AU blend shapes, whose
neutral head lies on the face (<= 0.5 mm over the fit's face-region inside vertices) and whose
albedo shows no seam (<= 2 %); the transferred AUs follow the identity (the sample face keeps its
generic AU12, a narrower face a narrower smile); bad input gives one line."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from pipeline.build import build
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.geometry.surface import distance_to_surface
from pipeline.model.rig import evaluate_rig, mouth_triangles
from pipeline.project import Project
from pipeline.provenance import recorded_inputs
from pipeline.stages import fit, rig
from pipeline.usd.fit_layer import read_fit_layer
from pipeline.usd.layers import read_layer_data
from pipeline.usd.resample_layer import read_face_layer, write_face_layer
from pipeline.usd.rig_layer import read_rig_layer
from pipeline.usd.validate import validation_errors

VALIDITY_MM = 0.5
SEAM = 0.02
SIZE = 256


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A built default-cohort project with fit.usdc, the average face and a 20 % narrower copy of it."""
    from pipeline.cohort.config import CohortConfig
    from pipeline.cohort.writer import write_cohort

    root = tmp_path_factory.mktemp("rig")
    write_cohort(root / "scans", CohortConfig(groups=(("female", 2), ("male", 2)), texture_size=256))
    project = Project(root / "p", root / "scans")
    build(project)
    fit.run(project)
    assert main(["-q", "face", "--project", str(project.root), "--name", "avg", "--average"]) == 0
    average = read_face_layer(project.face_layer("avg"))
    points = average.points.copy()
    points[:, 0] = points[:, 0].mean() + 0.8 * (points[:, 0] - points[:, 0].mean())
    write_face_layer(project.face_layer("narrow"), dataclasses.replace(average, points=points, subject_id="narrow"))
    return project


def _config(eyes: bool = True):
    return rig.Config(texture_size=SIZE, eyes=eyes)


def _rig_ids(ids: np.ndarray) -> np.ndarray:
    """Generic-model vertex ids -> the ids in a rig with eyes (the eyeball helpers removed)."""
    from pipeline.assets.expression import load_expression_model

    keep = ~load_expression_model(None).regions["eyes"]
    new_id = np.cumsum(keep) - 1
    ids = np.asarray(ids)
    assert keep[ids].all()
    return new_id[ids]


def test_the_rig_of_a_face_lies_on_it_and_validates(project):
    report = rig.run(project, "avg", _config())
    path = project.rig_layer("avg")
    details = report.details[str(path)]
    assert report.written == [str(path)] and validation_errors(path) == []
    file = read_rig_layer(path)
    head = file.head
    c = read_fit_layer(project.fit_layer)
    assert len(head.tokens) == details["aus"] == 66 and "AU12_L" in head.tokens
    assert file.texture is not None and file.texture.is_file()
    assert head.shape_coefficients.size > 0 and np.abs(head.shape_coefficients).max() < 1e-3   # the mean face
    average = read_face_layer(project.face_layer("avg"))
    region = c.inside[c.face_region[c.inside]]
    distance = distance_to_surface(head.vertices[_rig_ids(region)].astype(np.float64), average.points,
                                   average.layout.faces)
    print(f"\nrig of the average face: {report.seconds:.1f} s, seam {details['seam_percent']:.2f} %, neutral "
          f"{distance.mean():.3f} mm mean / {distance.max():.3f} mm max from the face over {len(region)} vertices")
    assert distance.mean() <= VALIDITY_MM
    assert details["seam_percent"] <= 100 * SEAM
    posed = evaluate_rig(head, {"AU12": 1.0})
    assert np.isfinite(posed).all() and np.abs(posed - head.vertices).max() > 1.0
    again = rig.run(project, "avg", _config())
    assert again.up_to_date == [str(path)] and not again.written


def _au12(head):
    return head.aus["AU12"].astype(np.float64)


def test_the_sample_face_keeps_its_generic_au12(project):
    """With --no-scan-conform the sample subject's rig is the fit's own head (the off switch
    restores the extrapolated head), and its AU12 is the generic one."""
    from pipeline.assets.expression import load_expression_model

    c = read_fit_layer(project.fit_layer)
    report = rig.run(project, c.sample, dataclasses.replace(_config(eyes=False), scan_conform=False))
    path = project.rig_layer(c.sample)
    assert "scan_conform" not in report.details[str(path)]
    assert {"scan.usdc", "normalize.usda"}.isdisjoint(recorded_inputs(read_layer_data(path)))
    head = read_rig_layer(path).head
    np.testing.assert_allclose(head.vertices, c.head, atol=1e-3)
    generic = load_expression_model(None)
    expected = generic.aus["AU12"].astype(np.float64) @ c.generic_to_fit[:3, :3].T
    moved = np.abs(expected).max(axis=1) > 1e-6
    r = np.corrcoef(expected[moved].ravel(), _au12(head)[moved].ravel())[0, 1]
    print(f"\nAU12 on the sample face: correlation {r:.4f} with the generic offsets over {moved.sum()} vertices")
    assert r > 0.95


def test_a_scanned_subjects_head_is_conformed_to_its_scan(project, tmp_path):
    """The default for a subject: the skin beyond the resampled region moves onto the subject's
    normalised scan (nearer it than the fit's extrapolation), the inside vertices stay where the fit
    put them, the scan and its normalisation become inputs of the rig (a changed scan reruns it),
    and the figures are in the report and the layer's provenance notes."""
    import json

    from pipeline.geometry.resample import scan_triangles
    from pipeline.usd.normalize_layer import read_normalized_scan

    c = read_fit_layer(project.fit_layer)
    report = rig.run(project, c.sample, _config(eyes=False))
    path = project.rig_layer(c.sample)
    d = report.details[str(path)]["scan_conform"]
    data = read_layer_data(path)
    assert {"scan.usdc", "normalize.usda"} <= set(recorded_inputs(data))
    assert json.loads(recorded_inputs(data, "notes")["scanConform"])["conformed_vertices"] == d["conformed_vertices"]
    head = read_rig_layer(path).head.vertices.astype(np.float64)
    np.testing.assert_allclose(head[c.inside], c.head[c.inside], atol=1e-3)
    moved = np.linalg.norm(head - c.head, axis=1) > 0.05
    record, _ = read_normalized_scan(project.normalize_layer(c.sample))
    tri = scan_triangles(record.scan, record.scan.points)
    before = distance_to_surface(c.head[moved], record.scan.points, tri)
    after = distance_to_surface(head[moved], record.scan.points, tri)
    print(f"\nscan conform of {c.sample}: {d['conformed_vertices']} of {d['candidates']} skin vertices beyond the "
          f"resampled region ({100 * d['conformed_share']:.0f} %), {d['before_mean_mm']:.2f} -> "
          f"{d['residual_mean_mm']:.3f} mm from the scan; {moved.sum()} vertices moved > 0.05 mm: "
          f"{before.mean():.2f} -> {after.mean():.2f} mm from the scan, {d['seconds']:.1f} s")
    assert d["conformed_vertices"] > 50 and 0 < d["conformed_share"] < 1
    assert d["residual_mean_mm"] <= 0.3 and d["residual_mean_mm"] < d["before_mean_mm"]
    assert after.mean() < before.mean()
    assert rig.run(project, c.sample, _config(eyes=False)).up_to_date == [str(path)]
    first = path.read_bytes()
    rig.run(project, c.sample, _config(eyes=False), force=True)
    assert path.read_bytes() == first   # the same layer again: the notes hold no timing
    copy = Project(tmp_path / "p")
    shutil.copytree(project.root, copy.root, ignore=shutil.ignore_patterns("textures"))
    other = next(s for s in copy.subject_ids("resample.usdc") if s != c.sample)
    shutil.copyfile(copy.scan_layer(other), copy.scan_layer(c.sample))   # another scan: the rig is stale
    assert rig.run(copy, c.sample, _config(eyes=False)).written == [str(copy.rig_layer(c.sample))]
    copy.normalize_layer(c.sample).write_text("not a USD file")   # a broken scan input: one line naming it
    with pytest.raises(InputError, match="normalize.usda") as info:
        rig.run(copy, c.sample, _config(eyes=False))
    assert "\n" not in str(info.value)
    print(f"broken normalize.usda: {info.value}")


def test_a_narrower_face_smiles_narrower(project):
    from pipeline.assets.expression import load_expression_model

    generic = load_expression_model(None)
    left, right = generic.landmark_ids["mouth_corner_l"], generic.landmark_ids["mouth_corner_r"]
    rig.run(project, "avg", _config(eyes=False))
    rig.run(project, "narrow", _config(eyes=False))
    wide, narrow = (read_rig_layer(project.rig_layer(n)).head for n in ("avg", "narrow"))

    def width(h):
        return abs(float(h.vertices[left, 0] - h.vertices[right, 0]))

    def pull(h):
        d = _au12(h)
        return 0.5 * (abs(d[left, 0]) + abs(d[right, 0]))

    ratio_width, ratio_pull = width(narrow) / width(wide), pull(narrow) / pull(wide)
    print(f"\nnarrow / average: mouth width x{ratio_width:.3f}, AU12 mouth-corner pull (x) x{ratio_pull:.3f}")
    assert ratio_width < 0.9
    assert ratio_pull == pytest.approx(ratio_width, abs=0.08)


def test_the_rig_has_eyes_looking_1_m_ahead(project):
    """Issue 9 items 2-3 and 7: the helpers are gone, the eyes sit in the sockets with an IPD that
    follows the face, the lids clear them, and both visual axes go through the point 1 m ahead."""
    from pipeline.usd.gaze_layer import read_gaze

    report = rig.run(project, "narrow", _config(), force=True)
    path = project.rig_layer("narrow")
    d = report.details[str(path)]
    assert validation_errors(path) == []
    assert d["vertices"] == 4286
    assert d["min_clearance_mm"] >= 0.2 - 1e-6
    poses = read_gaze(path, 0)
    ipd = float(np.linalg.norm(poses["L"].centre - poses["R"].centre))
    assert ipd == pytest.approx(d["ipd_mm"], abs=1e-4)
    print(f"\nnarrow face's eyes: IPD {ipd:.2f} mm, scale {d['eye_scale']}, asked {d['eye_scale_requested']}, "
          f"clearance {d['min_clearance_mm']:.3f} mm after pushes up to {d['max_lid_push_mm']:.2f} mm, "
          f"{d['eye_seconds']:.1f} s")
    target = 0.5 * (poses["L"].centre + poses["R"].centre) + [0.0, 0.0, 1000.0]
    for pose in poses.values():
        assert float(np.linalg.norm(np.cross(target - pose.centre, pose.visual_axis))) < 0.1


def test_bad_input_gives_one_line(project, tmp_path, capsys):
    with pytest.raises(InputError, match="no face 'nobody'"):
        rig.run(project, "nobody", _config())
    copy = tmp_path / "p"
    shutil.copytree(project.root, copy, ignore=shutil.ignore_patterns("subjects", "rig.usdc", "textures"))
    (copy / "fit.usdc").unlink()
    assert main(["rig", "--project", str(copy), "--face", "avg", "--texture-size", str(SIZE)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "run `facestim fit` first" in err[0]
    assert main(["rig", "--project", str(project.root), "--face", "nobody"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no face 'nobody'" in err[0]
    assert main(["rig", "--project", str(project.root), "--face", "avg", "--texture-size", "100"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "power of two" in err[0]


def test_cli_writes_the_rig(project, capsys):
    assert main(["rig", "--project", str(project.root), "--face", "avg", "--texture-size", str(SIZE),
                 "--force"]) == 0
    out = capsys.readouterr().out
    assert "rig.usdc" in out and "seam" in out
    assert "scan conform" not in out                  # a synthesised face has no scan
    sample = read_fit_layer(project.fit_layer).sample
    for flag, conformed in (("--scan-conform", True), ("--no-scan-conform", False)):
        assert main(["rig", "--project", str(project.root), "--face", sample, "--texture-size", "64", "--no-eyes",
                     flag]) == 0
        assert ("scan conform:" in capsys.readouterr().out) == conformed, flag


def test_the_lips_do_not_pass_through_each_other_when_the_mouth_opens(project):
    """No edge of the mouth region pierces one of its triangles, neutral or at AU25/26/27 (those the
    model has) at full weight, alone and with a full smile (AU12): the issue's lip check."""
    from pipeline.assets.expression import load_expression_model
    from pipeline.geometry.mesh import self_intersections

    rig.run(project, "avg", _config(eyes=False))
    head = read_rig_layer(project.rig_layer("avg")).head
    mouth = mouth_triangles(head.vertices, head.faces, load_expression_model(None))
    assert len(mouth) > 200
    opening = [t for t in ("AU25", "AU26", "AU27") if t in head.tokens]
    assert opening
    poses = [{}] + [{t: 1.0} for t in opening] + [{t: 1.0, "AU12": 1.0} for t in opening]
    for weights in poses:
        posed = evaluate_rig(head, weights)
        assert len(self_intersections(posed, head.faces, mouth)) == 0, weights


def _cohort_rig(tmp_path, seed: int, texture_size: int, sample: str, subject: str, together: bool):
    """One subject's own rig head from a 10-subject default cohort of ``seed`` (``texture_size``
    texels), fitted through ``sample``, no eyes, and the rig report's details. together: the whole
    cohort resampled (build through resample: the group refinement shapes each face), else only
    the two."""
    from pipeline.build import build
    from pipeline.cohort.config import CohortConfig
    from pipeline.cohort.writer import write_cohort
    from pipeline.stages import normalize, resample, scan

    write_cohort(tmp_path / "scans", CohortConfig(groups=(("female", 5), ("male", 5)), texture_size=texture_size,
                                                  seed=seed))
    project = Project(tmp_path / "p", tmp_path / "scans")
    if together:
        build(project, until="resample")
    else:
        for stage in (scan, normalize, resample):
            stage.run(project, stage.Config(), [sample, subject])
    fit.run(project, fit.Config(sample=sample))
    details = rig.run(project, subject, rig.Config(texture_size=64, eyes=False)).details[str(project.rig_layer(subject))]
    return read_rig_layer(project.rig_layer(subject)).head, details


def _untangled_nothing(details: dict) -> None:
    """The rig needed no untangling: a test of another rule checks that rule, not the untangling
    that would hide its failure."""
    assert "untangled" not in details, details["untangled"]


def _lip_pairs_of_a_cohort_rig(tmp_path, seed: int, texture_size: int, sample: str, subject: str,
                               together: bool) -> tuple[int, list[int]]:
    """The lip check on :func:`_cohort_rig`: (how many lip triangles, piercing pairs at neutral,
    AU26, AU27 and AU26 + AU12)."""
    from pipeline.assets.expression import load_expression_model
    from pipeline.geometry.mesh import self_intersections

    head, details = _cohort_rig(tmp_path, seed, texture_size, sample, subject, together)
    _untangled_nothing(details)
    mouth = mouth_triangles(head.vertices, head.faces, load_expression_model(None), lips_only=True)
    poses = ({}, {"AU26": 1.0}, {"AU27": 1.0}, {"AU26": 1.0, "AU12": 1.0})
    return len(mouth), [len(self_intersections(evaluate_rig(head, w), head.faces, mouth)) for w in poses]


def test_the_nostrils_stay_apart_where_the_sample_held_a_larger_generic_nose_behind_its_own(tmp_path):
    """Neutral nostril pairs (mouth-region triangles above the subnasale piercing each other) on
    s005's rig from a 10-subject default cohort of seed 4 (all resampled together, 256 texels),
    fitted through s004 (the sample the cohort picks). The fit held 17 vertices under the generic
    nose behind s004's scanned surface, each on one of s004's stretched triangles under the nose;
    carried to s005 as inside vertices on those triangles they pierced its nostrils (51 pairs).
    Left to follow on other faces: none."""
    from pipeline.assets.expression import load_expression_model
    from pipeline.geometry.mesh import self_intersections

    head, details = _cohort_rig(tmp_path, 4, 256, "s004", "s005", together=True)
    _untangled_nothing(details)
    model = load_expression_model(None)
    lips = mouth_triangles(head.vertices, head.faces, model, lips_only=True)
    nose = np.setdiff1d(mouth_triangles(head.vertices, head.faces, model), lips)
    assert len(nose) > 100
    pairs = self_intersections(head.vertices, head.faces, nose)
    assert len(pairs) == 0, f"{len(pairs)} piercing pairs"


def test_the_lips_stay_apart_on_a_subject_of_another_cohort(tmp_path):
    """The lip check on a subject's own rig from a 10-subject cohort of seed 1: s010 through the
    fit of s006 (the sample the whole cohort picks), scan conform on. Its AU26 piercing pairs
    below the nose: 20 with the deformation maps averaged along the mesh only (the lower lip
    pierced the lining behind it), 0 with them also averaged in space. (Its nostrils pierce each
    other, neutral: a known defect, not checked here.)"""
    triangles, pairs = _lip_pairs_of_a_cohort_rig(tmp_path, 1, 64, "s006", "s010", together=False)
    assert triangles > 200
    assert pairs == [0, 0, 0, 0], pairs


def test_the_generic_models_lips_stay_apart_when_the_mouth_opens(anny):
    """The control for the lip check above: the CC0 generic model itself has no piercing edge in
    its mouth region, neutral or at AU26/27, so what the rig's check finds comes from the fit."""
    from pipeline.assets.expression import load_expression_model
    from pipeline.geometry.mesh import self_intersections

    m = load_expression_model(None)
    mouth = mouth_triangles(m.vertices, m.faces, m)
    for weights in ({}, {"AU26": 1.0}, {"AU27": 1.0}, {"AU26": 1.0, "AU12": 1.0}):
        assert len(self_intersections(m.evaluate(weights), m.faces, mouth)) == 0, weights


def test_the_lower_lip_turns_with_the_opening_jaw_without_folding(tmp_path):
    """The lip check on s004's rig from a 10-subject default cohort (seed 0, all resampled together,
    256-texel textures as the benchmark cohorts), fitted through s010 (the sample the cohort
    picks). The generic jaw opening moves the lower lip 35-40 mm; mapped per vertex, the small
    triangles at the lower lip's lower border fold (2 piercing pairs at AU26 and at AU27, 5 at
    AU26 + AU12). Carried by its triangles (pipeline.model.rig.transfer_by_triangles) the lip
    turns with the jaw: none."""
    triangles, pairs = _lip_pairs_of_a_cohort_rig(tmp_path, 0, 256, "s010", "s004", together=True)
    assert triangles > 200
    assert pairs == [0, 0, 0, 0], pairs


def test_the_lower_lip_border_keeps_its_shape_on_a_face_whose_lip_does_not_overhang(tmp_path):
    """The lip check on s008's rig from a 10-subject default cohort of seed 8 (all resampled
    together, 256 texels), fitted through s007 (the sample the cohort picks). The skin on the
    underside of the sample's lower lip lies under its resampled surface (the fit's shell); tied
    at full weight to a broad patch of the skin in front, it rode above its neighbours on s008,
    whose lip hardly overhangs, and the lips pierced: 3 pairs at neutral, 8 at AU26 and at AU27.
    With the tie rising from 0 at the skin (FitRules.lip_shell_rise_mm) it bends with them: none."""
    triangles, pairs = _lip_pairs_of_a_cohort_rig(tmp_path, 8, 256, "s007", "s008", together=True)
    assert triangles > 200
    assert pairs == [0, 0, 0, 0], pairs


def test_a_head_that_pierces_itself_at_the_mouth_and_nose_is_untangled(tmp_path, caplog):
    """A 10-subject default cohort of seed 11 (all resampled together, 256 texels), fitted through
    s001 (the sample the cohort picks), and s002's rig. The generic's mouth-corner crease, pressed
    onto s001's flatter corner, folds the sample's own fitted head through itself (6 lip pairs),
    and that fold carried to 8 of the 11 other faces; on s002 the correspondence also carries
    neighbouring nostril vertices to places that cross (21 pairs). Untangled (the fit on the
    sample's head, the rig stage on s002's): no piercing pair around the mouth and nose in any
    pose of the lip check, and the neutral head still lies on the face."""
    import json
    import logging
    import re

    from pipeline.assets.expression import load_expression_model
    from pipeline.geometry.mesh import self_intersections

    with caplog.at_level(logging.INFO, logger="pipeline.model.fit"):
        head, details = _cohort_rig(tmp_path, 11, 256, "s001", "s002", together=True)
    fitted = [re.search(r"pierced itself (\d+) times .*: (\d+) vertices re-interpolated \((\d+) left\)", r.getMessage())
              for r in caplog.records]
    fitted = [tuple(int(g) for g in m.groups()) for m in fitted if m]
    assert len(fitted) == 1 and fitted[0][0] > 0 and fitted[0][2] == 0, fitted     # the sample's own head
    before, after, moved = details["untangled"]["neutral"]
    assert before > 0 and after == 0 and 0 < moved < 300, details["untangled"]
    project = Project(tmp_path / "p", tmp_path / "scans")
    notes = recorded_inputs(read_layer_data(project.rig_layer("s002")), "notes")
    assert json.loads(notes["untangled"]) == details["untangled"]        # the rig file says so too
    model = load_expression_model(None)
    mouth = mouth_triangles(head.vertices, head.faces, model)
    assert len(mouth) > 1000
    for weights in ({}, {"AU26": 1.0}, {"AU27": 1.0}, {"AU26": 1.0, "AU12": 1.0}):
        assert len(self_intersections(evaluate_rig(head, weights), head.faces, mouth)) == 0, weights
    c = read_fit_layer(project.fit_layer)
    assert len(self_intersections(c.head, c.faces, mouth_triangles(c.head, c.faces, model))) == 0
    face = read_face_layer(project.resample_layer("s002"))
    region = c.inside[c.face_region[c.inside]]
    assert head.n_vertices == c.n_vertices                     # no eyes: the generic's vertices as they are
    distance = distance_to_surface(head.vertices[region].astype(np.float64), face.points, face.layout.faces)
    print(f"\nsample head: {fitted[0]}; s002: {details['untangled']}; neutral {distance.mean():.3f} mm mean / "
          f"{distance.max():.3f} mm max from the face over {len(region)} vertices")
    assert distance.mean() <= VALIDITY_MM
