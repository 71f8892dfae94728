"""Fit stage: seconds and residual of the generic model fitted through sample faces; prints a table.

    .venv/bin/python benchmarks/bench_fit.py [--count 10] [--samples 3] [--keep DIR]
    .venv/bin/python benchmarks/bench_fit.py --lips [--project DIR] [--models default PATH ...]
        [--faces average_female average_male]

A default-cohort project of ``count`` subjects (half women, half men, cohort seed 0) is built
(scan -> pca, not timed), then the fit stage is run (forced) through the default sample (the
resampled subject closest to the mean) and through the first ``samples - 1`` other subjects.
Per sample: the stage's seconds (model load, registration, layer write), the residual over the
face region -- the exact distance of the fitted face-region inside vertices from the resampled
surface (mean, p95, max) -- the reverse distance (resampled points over the fitted face region
to the fitted head mesh: the generic mesh's chord error included), the coverage, and, over every
other face of the project, how long :func:`pipeline.model.fit.fitted_head` takes and how far
its inside vertices lie from that face (both rules). A known answer first: the generic model
fitted through its own resampled head moved by a similarity (residual, transform error).

``--lips`` (issue 8's lip check, instead of the above): for each generic model (``default``: the
CC0 one; else a FACSHuman targets or ICT-FaceKit Light folder), the fit stage (forced) through the
project's default sample -- its seconds and face-region residual -- then the rig stage (forced, no
eyes, 64^2 texture) of each named face (``facestim face`` faces or subject ids of ``--project``, a
built project, or ``average_female`` / ``average_male`` made in the cohort built as above): its
seconds and, per
pose (neutral and each of AU25, AU26, AU27, AU25+AU26 and each with AU12, those the model has, at
weight 1), the triangle pairs of the mouth region that pierce each other
(:func:`pipeline.geometry.mesh.self_intersections` over :func:`pipeline.model.rig.mouth_triangles`,
as tests/stages/test_rig.py checks), split into pairs of the lips (both triangles below the generic
model's subnasale, ``lips_only``) and the rest (the nostrils); the neutral head's distance from
the face over the fit's face-region inside vertices (mean, max); and what the rig stage untangled
(its report's ``untangled``: per pose, the piercing pairs before and after and the vertices moved).

Target (issue 8 item 2): the sample's fitted head matches its resampled surface, mean distance
<= 0.5 mm over the face region. ``rows(argv)`` returns the figures (benchmarks/_table.py).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from _table import Row, print_table

import pipeline.usd  # noqa: F401  (registers the schema plugin)
from pipeline.build import build
from pipeline.cohort.config import CohortConfig
from pipeline.cohort.writer import write_cohort
from pipeline.geometry.registration import Similarity, Surface, similarity
from pipeline.geometry.surface import distance_to_surface
from pipeline.model.fit import fitted_head, placed
from pipeline.project import Project
from pipeline.stages import fit
from pipeline.usd.fit_layer import read_fit_layer
from pipeline.usd.resample_layer import read_face_layer

TARGET = "<= 0.5 mm"


def known_answer() -> list[Row]:
    """The generic model through its own resampled head, moved by a known similarity."""
    from pipeline.assets.expression import load_expression_model
    from pipeline.geometry.mesh import ScanData
    from pipeline.geometry.resample import resample_scan
    from pipeline.model.fit import fit_generic_model

    model = load_expression_model(None)
    v = model.vertices.astype(np.float64)
    scan = ScanData(points=v, colors=np.full((len(v), 3), 0.5, np.float32), has_color=False, source=Path("generic"),
                    faces=model.faces)
    face = resample_scan(scan, model.landmarks(), subject_id="generic")
    a = np.radians(4.0)
    truth = Similarity(1.07, np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]),
                       np.array([2.0, -3.0, 1.5]))
    start = time.perf_counter()
    c = fit_generic_model(model, truth.apply(face.points), face.layout,
                          {k: truth.apply(p[None])[0] for k, p in model.landmarks().items()})
    seconds = time.perf_counter() - start
    error = np.linalg.norm(c.head - truth.apply(v), axis=1)
    got = similarity(v, c.head)
    angle = np.degrees(np.arccos(np.clip((np.trace(got.rotation @ truth.rotation.T) - 1) / 2, -1, 1)))
    return [Row("fit (known)", "generic through its own resampled head x similarity: seconds", f"{seconds:.1f} s"),
            Row("fit (known)", "residual mean / p95 (face region)",
                f"{c.residual.mean_mm:.3f} / {c.residual.p95_mm:.3f} mm", TARGET),
            Row("fit (known)", "whole head vs the true transform: mean / max",
                f"{error.mean():.3f} / {error.max():.2f} mm"),
            Row("fit (known)", "recovered scale / rotation / translation error",
                f"{abs(got.scale - truth.scale):.1e} / {angle:.3f} deg / "
                f"{np.linalg.norm(got.translation - truth.translation):.3f} mm")]


def reverse_distance(c, points) -> float:
    """Mean distance of the resampled points over the fitted face region to the fitted head."""
    inside = np.zeros(c.n_vertices, bool)
    inside[c.inside[c.face_region[c.inside]]] = True
    triangles = c.faces[inside[c.faces].all(axis=1)]
    used = np.zeros(c.n_vertices, bool)
    used[triangles.ravel()] = True
    edge = np.zeros(c.n_vertices, bool)         # vertices on the region's boundary
    e = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(e, axis=0, return_counts=True)
    edge[unique[counts == 1].ravel()] = True
    foot = Surface(c.head, triangles, edge & used).closest(points, 3.0)
    over = np.isfinite(foot.distance) & ~foot.border
    return float(foot.distance[over].mean())


LIP_POSES = (("AU25",), ("AU26",), ("AU27",), ("AU25", "AU26"), ("AU25", "AU12"), ("AU26", "AU12"),
             ("AU27", "AU12"))


def lip_rows(project: Project, models: list[str], faces: list[str]) -> list[Row]:
    """Fit residual, rig seconds and piercing mouth triangle pairs per pose (module docstring, --lips)."""
    from pipeline.assets.expression import load_expression_model
    from pipeline.geometry.mesh import self_intersections
    from pipeline.model.rig import evaluate_rig, mouth_triangles
    from pipeline.stages import rig
    from pipeline.usd.rig_layer import read_rig_layer

    out = []
    for spec in models:
        path = None if spec == "default" else spec
        label = "CC0" if path is None else Path(path).name
        report = fit.run(project, fit.Config(model=path), force=True)
        c = read_fit_layer(project.fit_layer)
        out.append(Row(f"lips {label}", f"fit through {c.sample}: seconds / residual mean / p95 (face region)",
                       f"{report.seconds:.1f} s / {c.residual.mean_mm:.3f} / {c.residual.p95_mm:.3f} mm", TARGET))
        generic = load_expression_model(path)
        region = c.inside[c.face_region[c.inside]]
        for name in faces:
            done = rig.run(project, name, rig.Config(model=path, eyes=False, texture_size=64), force=True)
            head = read_rig_layer(project.rig_layer(name)).head
            face = read_face_layer(rig.face_source(project, name)[0])
            distance = distance_to_surface(head.vertices[region].astype(np.float64), face.points, face.layout.faces)
            untangled = done.details[str(project.rig_layer(name))].get("untangled", {})
            mouth = mouth_triangles(head.vertices, head.faces, generic)
            lips = mouth_triangles(head.vertices, head.faces, generic, lips_only=True)
            counts = []
            for pose in [()] + [p for p in LIP_POSES if all(t in head.tokens for t in p)]:
                pairs = self_intersections(evaluate_rig(head, {t: 1.0 for t in pose}), head.faces, mouth)
                at_lips = np.isin(pairs, lips).all(axis=1).sum()
                counts.append(f"{'+'.join(pose) or 'neutral'} {at_lips}+{len(pairs) - at_lips}")
            out += [Row(f"lips {label}", f"{name}: rig seconds (no eyes, 64^2 texture)", f"{done.seconds:.1f} s"),
                    Row(f"lips {label}", f"{name}: neutral head from the face, mean / max (face region)",
                        f"{distance.mean():.3f} / {distance.max():.2f} mm", TARGET),
                    Row(f"lips {label}", f"{name}: untangled (pose: pairs before > after, vertices moved)",
                        ", ".join(f"{k} {b}>{a}, {m}" for k, (b, a, m) in untangled.items()) or "none"),
                    Row(f"lips {label}", f"{name}: piercing pairs, lips (below the subnasale) + the rest of the "
                        f"{len(mouth)} mouth-region triangles", ", ".join(counts), "0 at AU25/26/27")]
    return out


def rows(argv: list[str] | None = None) -> list[Row]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=10, help="cohort size (default 10)")
    parser.add_argument("--samples", type=int, default=3, help="sample faces to fit through (default 3)")
    parser.add_argument("--keep", help="folder to keep the scans and project in (default: temporary)")
    parser.add_argument("--no-known", action="store_true", help="skip the known-answer fit")
    parser.add_argument("--lips", action="store_true", help="the lip check instead (module docstring)")
    parser.add_argument("--project", help="--lips: a built project to use instead of a new cohort")
    parser.add_argument("--models", nargs="+", default=["default"],
                        help="--lips: generic models (default: the CC0 one; or model folders)")
    parser.add_argument("--faces", nargs="+", default=["average_female", "average_male"],
                        help="--lips: faces to rig (default: the averages)")
    args = parser.parse_args(argv)
    if args.lips and args.project:
        return lip_rows(Project(args.project), args.models, args.faces)
    out = [] if args.no_known or args.lips else known_answer()
    root = Path(args.keep or tempfile.mkdtemp(prefix="bench-fit-"))
    half = args.count // 2
    write_cohort(root / "scans", CohortConfig(groups=(("female", args.count - half), ("male", half)), texture_size=256))
    project = Project(root / "project", root / "scans")
    build(project)
    if args.lips:
        from pipeline.stages import face

        for name in args.faces:
            face.average(project, name, sex=name.removeprefix("average_"))
        return lip_rows(project, args.models, args.faces)
    ids = project.subject_ids("resample.usdc")
    faces = {s: read_face_layer(project.resample_layer(s)).points for s in ids}
    samples: list[str | None] = [None]
    while samples:
        sample = samples.pop(0)
        report = fit.run(project, fit.Config(sample=sample), force=True)
        c = read_fit_layer(project.fit_layer)
        if sample is None:                      # then the first others, as named samples
            samples = [s for s in ids if s != c.sample][: max(args.samples - 1, 0)]
        name = f"fit {c.sample}" + (" (default)" if sample is None else "")
        points = faces[c.sample]
        region = c.inside[c.face_region[c.inside]]
        distance = distance_to_surface(c.head[region], points, c.layout.faces)
        out += [Row(name, "stage seconds (load model, register, write)", f"{report.seconds:.1f} s"),
                Row(name, "residual mean / p95 / max (face region)",
                    f"{distance.mean():.3f} / {np.percentile(distance, 95):.3f} / {distance.max():.2f} mm", TARGET),
                Row(name, "resampled surface -> fitted head (face region), mean",
                    f"{reverse_distance(c, points):.3f} mm"),
                Row(name, "face region on the surface (coverage) / inside vertices",
                    f"{100 * c.residual.coverage:.0f} % / {len(c.inside)}")]
        others = [s for s in ids if s != c.sample]
        for rule in ("barycentric", "nearest"):
            seconds, on = [], []
            fitted_head(c, faces[others[0]], rule)                      # factorises once
            for s in others:
                start = time.perf_counter()
                fitted_head(c, faces[s], rule)
                seconds.append(time.perf_counter() - start)
                on.append(distance_to_surface(placed(c, faces[s], rule), faces[s], c.layout.faces).mean())
            out.append(Row(name, f"fitted_head of {len(others)} other faces ({rule}): s / inside -> surface",
                           f"{1000 * statistics.mean(seconds):.0f} ms / {statistics.mean(on):.3f} mm"))
    return out


def main() -> None:
    print_table(rows(), title=__doc__.splitlines()[0])


if __name__ == "__main__":
    main()
