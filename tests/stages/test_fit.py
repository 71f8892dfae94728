"""The fit stage on a default-cohort project (2 women, 2 men from the CC0 cohort generator): the
fitted head of the sample face matches its resampled surface (validity: mean distance <= 0.5 mm
over the face region), every other face gets a whole, seamless head, the layer validates and
reads back, the stage reruns only when its inputs change, and bad input gives one line."""

from __future__ import annotations

import re
import shutil

import numpy as np
import pytest

from pipeline.build import build
from pipeline.cli import main
from pipeline.geometry.surface import distance_to_surface
from pipeline.model.fit import fitted_head, placed
from pipeline.project import Project
from pipeline.stages import fit
from pipeline.usd.fit_layer import read_fit_info, read_fit_layer
from pipeline.usd.resample_layer import read_face_layer, write_face_layer
from pipeline.usd.validate import validation_errors

#: The paper's validity criterion for the fit (issue 8 item 2), mm.
VALIDITY_MM = 0.5


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A built default-cohort project (scan -> pca) with fit.usdc fitted once."""
    from pipeline.cohort.config import CohortConfig
    from pipeline.cohort.writer import write_cohort

    root = tmp_path_factory.mktemp("fit")
    write_cohort(root / "scans", CohortConfig(groups=(("female", 2), ("male", 2)), texture_size=256))
    project = Project(root / "p", root / "scans")
    build(project)
    report = fit.run(project)
    assert report.written == ["fit.usdc"]
    return project, report


def _copy(project: Project, tmp_path) -> Project:
    shutil.copytree(project.root, tmp_path / "p")
    return Project(tmp_path / "p")


def _edges(faces):
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def test_the_sample_faces_fitted_head_matches_its_resampled_surface(project):
    project, report = project
    details = report.details["fit.usdc"]
    assert validation_errors(project.fit_layer) == []
    c = read_fit_layer(project.fit_layer)
    sample = read_face_layer(project.resample_layer(c.sample))
    head = fitted_head(c, sample.points)
    np.testing.assert_allclose(head, c.head, atol=1e-3)        # float32 storage
    region = c.inside[c.face_region[c.inside]]
    distance = distance_to_surface(head[region], sample.points, sample.layout.faces)
    print(f"\nsample {c.sample}: fitted face region {distance.mean():.3f} mm mean, "
          f"{np.percentile(distance, 95):.3f} mm p95 from its resampled surface over {len(region)} vertices; "
          f"fit {report.seconds:.1f} s")
    assert distance.mean() <= VALIDITY_MM
    assert details["residual_mean_mm"] == pytest.approx(distance.mean(), abs=2e-3)
    assert details["residual_mean_mm"] == pytest.approx(c.residual.mean_mm, abs=1e-6)
    assert 0.5 < c.residual.coverage <= 1.0 and details["sample"] == c.sample
    eyes = np.flatnonzero(c.groups >= 0)                       # eyeballs follow, never on the surface
    assert len(eyes) == 144 and not np.isin(c.inside, eyes).any() and not np.isin(c.shell, eyes).any()
    info = read_fit_info(project.fit_layer)
    assert info["sampleLayer"] == f"subjects/{c.sample}/resample.usdc"
    assert info["modelLicence"].startswith("CC0") and len(info["modelSha256"]) == 64
    assert info["sampleScale"] > 0 and info["residualLimit"] == pytest.approx(1.0)


def test_the_default_sample_is_the_face_closest_to_the_mean(project):
    project, _ = project
    ids = project.subject_ids("resample.usdc")
    faces = np.stack([read_face_layer(project.resample_layer(s)).points for s in ids])
    rms = np.sqrt(((faces - faces.mean(axis=0)) ** 2).sum(axis=2).mean(axis=1))
    assert read_fit_layer(project.fit_layer).sample == ids[int(np.argmin(rms))]


def test_every_face_gets_a_whole_seamless_head(project):
    """Each subject's head, by both rules: finite; its inside vertices on its own surface; the
    thin-plate outside away from the face (back of the head, ears, neck: edges of vertices neither
    inside, under the skin nor rigid, more than 10 mm from every inside vertex) within 1.6x of the
    sample head's edge lengths at the face's scale (measured 0.82-1.50x on these faces since the
    resampled region reaches the face outline; 0.76-1.29x before), and no outside edge at all (the nostrils and
    eye corners, where the frontal layout is weakest, are the worst) beyond 10x."""
    from scipy.spatial import cKDTree

    from pipeline.geometry.registration import similarity

    project, _ = project
    c = read_fit_layer(project.fit_layer)
    e = _edges(c.faces)
    inside = np.zeros(c.n_vertices, bool)
    inside[c.inside] = True
    outside = ~inside[e].any(axis=1)
    distance, _ = cKDTree(c.head[c.inside]).query(c.head)
    attached = inside.copy()
    attached[c.shell] = True
    attached |= c.groups >= 0
    far = (distance[e] > 10.0).all(axis=1) & ~attached[e].any(axis=1)
    base = np.linalg.norm(c.head[e[:, 0]] - c.head[e[:, 1]], axis=1)
    for subject_id in project.subject_ids("resample.usdc"):
        face = read_face_layer(project.resample_layer(subject_id))
        for rule in ("barycentric", "nearest"):
            head = fitted_head(c, face.points, rule)
            assert np.isfinite(head).all()
            on = distance_to_surface(placed(c, face.points, rule), face.points, face.layout.faces)
            assert on.mean() < 0.1
            scale = similarity(c.head[c.inside], head[c.inside]).scale
            ratio = np.linalg.norm(head[e[:, 0]] - head[e[:, 1]], axis=1) / base / scale
            assert 1 / 1.6 < ratio[far].min() and ratio[far].max() < 1.6, (subject_id, rule)
            assert 0.1 < ratio[outside].min() and ratio[outside].max() < 10.0, (subject_id, rule)


def test_nearest_rule_is_recorded_and_used(project, tmp_path):
    project = _copy(project[0], tmp_path)
    report = fit.run(project, fit.Config(correspondence="nearest"))
    assert report.written == ["fit.usdc"]
    c = read_fit_layer(project.fit_layer)
    assert c.rule == "nearest"
    sample = read_face_layer(project.resample_layer(c.sample))
    np.testing.assert_array_equal(placed(c, sample.points), sample.points[c.nearest])
    np.testing.assert_allclose(fitted_head(c, sample.points), c.head, atol=1e-3)


def test_the_stage_reruns_only_when_its_inputs_change(project, tmp_path):
    project = _copy(project[0], tmp_path)
    layer = project.fit_layer
    before = layer.read_bytes()
    assert fit.run(project).up_to_date == ["fit.usdc"]
    assert layer.read_bytes() == before
    sample = read_fit_layer(layer).sample
    other = next(s for s in project.subject_ids("resample.usdc") if s != sample)
    named = fit.Config(sample=sample)
    assert fit.run(project, named).written == ["fit.usdc"]          # the config changed
    assert fit.run(project, named).up_to_date == ["fit.usdc"]
    face = read_face_layer(project.resample_layer(other))
    face.points = face.points + [0.0, 0.0, 0.01]
    write_face_layer(project.resample_layer(other), face)
    assert fit.run(project, named).up_to_date == ["fit.usdc"]       # not its sample
    assert fit.run(project).written == ["fit.usdc"]                 # a candidate of the default changed
    assert fit.run(project, force=True).written == ["fit.usdc"]


def test_cli_fit_prints_the_residual(project, tmp_path, capsys):
    project = _copy(project[0], tmp_path)
    assert main(["-q", "fit", "--project", str(project.root), "--force", "--sample", "s001"]) == 0
    out = capsys.readouterr().out
    assert re.match(r"fit\.usdc: anny fitted through s001: mean residual 0\.\d{3} mm, p95 0\.\d{3} mm, "
                    r"max \d\.\d{3} mm over \d+ face-region vertices \(\d+% of the face region\) in \d+\.\d s$",
                    out.strip()), out


@pytest.mark.parametrize("args, message", [
    (["--sample", "s999"], (r"subjects/s999/resample\.usdc: no resample\.usdc for sample 's999' \(run `facestim "
                            r"resample` first\)")),
    (["--model", "/nonexistent/rig.usdc"], r"/nonexistent/rig\.usdc: no such USD file"),
    (["--model", "/nonexistent/folder"], r"/nonexistent/folder: no such expression model file or folder"),
    (["--max-residual-mm", "0.001"], (r"subjects/s\d{3}/resample\.usdc: sample s\d{3}: the non-rigid fit did not "
                                      r"converge: mean residual 0\.\d\d mm over \d+ face-region vertices "
                                      r"\(p95 0\.\d\d mm, max \d\.\d\d mm; limit 0\.001 mm\)")),
    (["--max-residual-mm", "-1"], r"fit options: max residual must be > 0 mm, got -1"),
])
def test_cli_fit_bad_input_gives_one_line(project, tmp_path, capsys, args, message):
    project = _copy(project[0], tmp_path)
    project.fit_layer.unlink()
    assert main(["-q", "fit", "--project", str(project.root), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(message, err), err
    assert not project.fit_layer.exists()


def test_cli_fit_without_resampled_faces_gives_one_line(tmp_path, capsys):
    assert main(["-q", "fit", "--project", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"facestim: error: {tmp_path / 'empty' / 'subjects'}: no subjects with resample.usdc "
                   "(run `facestim resample` first)")


def test_reading_a_missing_or_foreign_layer_gives_one_line(project, tmp_path):
    from pipeline.errors import InputError

    with pytest.raises(InputError, match=r"fit\.usdc: no fit layer \(run `facestim fit` first\)$"):
        read_fit_layer(tmp_path / "fit.usdc")
    with pytest.raises(InputError, match=r"no /Fit/Head mesh with FaceStimFitAPI \(not a fit layer\)$"):
        read_fit_layer(project[0].model_layer)


def test_the_mouth_socket_and_the_nostrils_stay_apart_on_a_cohort_of_ten(tmp_path):
    """Default cohort seed 0 (10 subjects), fitted through s010 (the sample the whole cohort picks).

    The sample's head: the registered generic lips stay 2-4.5 mm in front of its resampled
    surface, so the fit moves them back onto it; the mouth socket behind them must follow the lip
    skin back (the fit ties it to the skin in front of it) -- it had moved 4-9 mm forward, through
    the lips (94 piercing triangle pairs in its mouth region), because the skin surface's
    closest-point search started from the socket's own vertices, which no skin triangle uses, and
    found no foot.

    s003's head (fitted_head through that correspondence): the shallow shell under the nose follows
    skin patches broad enough to agree between neighbours (SHELL_SIGMA_MM), so its nostrils do not
    cross (41 piercing pairs above the subnasale with the former 2 mm patches)."""
    from pipeline.assets.expression import load_expression_model
    from pipeline.cohort.config import CohortConfig
    from pipeline.cohort.writer import write_cohort
    from pipeline.geometry.mesh import self_intersections
    from pipeline.model.rig import mouth_triangles
    from pipeline.stages import normalize, resample, scan

    write_cohort(tmp_path / "scans", CohortConfig(groups=(("female", 5), ("male", 5)), texture_size=64))
    project = Project(tmp_path / "p", tmp_path / "scans")
    for stage in (scan, normalize, resample):
        stage.run(project, stage.Config(), ["s003", "s010"])
    fit.run(project, fit.Config(sample="s010"))
    c = read_fit_layer(project.fit_layer)
    generic = load_expression_model(None)
    above_nose_base = ~generic.below_nose()
    mouth = mouth_triangles(c.head, c.faces, generic)
    assert c.sample == "s010" and len(mouth) > 200
    assert len(self_intersections(c.head, c.faces, mouth)) == 0
    other = fitted_head(c, read_face_layer(project.resample_layer("s003")).points)
    region = mouth_triangles(other, c.faces, generic)
    nose = region[above_nose_base[c.faces[region]].all(axis=1)]
    assert len(nose) > 100
    assert len(self_intersections(other, c.faces, nose)) == 0
