"""Feature standardisation (issue 11 item 2): region masks, exactness of the standardised regions,
how steep the border is and how far the band reaches into the neighbours for each blend width,
and the cost; prints a table (not a test).

    python benchmarks/bench_regions.py                       # SYNTHETIC stand-in faces (below)
    python benchmarks/bench_regions.py --project DIR [--faces a,b] [--figures docs/]

With ``--project`` the project's model.usdc and faces are read (nothing is written there: the
outputs go to a temporary copy holding model.usdc and the faces); without ``--faces`` two random
faces at radius 4 (seeds 1, 2) and, when present, ``average_female`` are used. Without ``--project``
the model is fitted to 10 synthetic stand-in faces (tests/synthetic_faces.py) that carry their
grid lattice (pipeline.model.regions.grid_lattice), so the region and slope figures describe that
stand-in. ``--figures DIR`` writes regions.png, standardise.png and blend.png (the README's).
The standard is the model mean, the regions eyes + mouth.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from _table import Row, print_table  # also makes the repository root importable (tests/)

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.geometry.layout import GridLayout, ResampledFace
from pipeline.model import regions as R
from pipeline.project import Project
from pipeline.records import Subject
from pipeline.stages import face as face_stage
from pipeline.stages import pca as pca_stage
from pipeline.stages import standardise as S
from pipeline.usd.resample_layer import read_face_layer, write_face_layer

TITLE = "bench_regions: feature standardisation (regions, exactness, border slope, cost)"
REGIONS = "eyes,mouth"
BLENDS = (4.0, 8.0, 12.0, 16.0)


def _synthetic_project(root: Path) -> None:
    from tests.synthetic_faces import synthetic_training_faces

    layout = GridLayout()
    project = Project(root)
    points, colors, subjects, sex, age = synthetic_training_faces(layout, 5, 5, seed=3)
    for i, sid in enumerate(subjects):
        names, lattice = R.grid_lattice(points[i], layout)
        write_face_layer(project.resample_layer(sid), ResampledFace(
            points[i], np.clip(colors[i], 0, 1).astype(np.float32), np.zeros(layout.n_points, bool), layout, sid,
            list(names), lattice, Subject(sex=sex[i], age_years=float(age[i]))))
    pca_stage.run(project, pca_stage.Config(components=99))


def rows(argv=None) -> list[Row]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--project", type=Path)
    parser.add_argument("--faces", help="comma-separated face names of the project")
    parser.add_argument("--figures", type=Path, help="write regions.png, standardise.png, blend.png here")
    args = parser.parse_args(argv)
    out: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "p"
        if args.project:
            root.mkdir()
            shutil.copy2(Project(args.project).model_layer, Project(root).model_layer)
            given = [f for f in (args.faces or "").split(",") if f]
            for name in given:
                target = Project(root).face_layer(name)
                target.parent.mkdir(parents=True)
                shutil.copy2(Project(args.project).face_layer(name), target)
        else:
            _synthetic_project(root)
            given = []
        if not given:
            face_stage.random_face(root, "rand1", 4.0, 1)
            face_stage.random_face(root, "rand2", 4.0, 2)
            given = ["rand1", "rand2"]
            if args.project and Project(args.project).face_layer("average_female").is_file():
                target = Project(root).face_layer("average_female")
                target.parent.mkdir(parents=True)
                shutil.copy2(Project(args.project).face_layer("average_female"), target)
                given.append("average_female")
        model = face_stage.load_model(root)
        source = "project" if args.project else "synthetic"
        t = time.perf_counter()
        regions = R.model_regions(model)
        w = regions.weights(REGIONS, R.DEFAULT_BLEND_MM)
        out.append(Row("regions", f"masks + weights on the mean face ({source})", f"{time.perf_counter() - t:.2f} s"))
        for r in R.PRIORITY:
            out.append(Row("regions", f"{r} samples", f"{int(regions.hard[r].sum())}"))
        out.append(Row("regions", "samples in no region", f"{int((regions.label_image() < 0).sum())}"))
        t = time.perf_counter()
        results = S.standardise(root, given, "average", REGIONS, prefix="std_")
        seconds = time.perf_counter() - t
        out.append(Row("standardise", f"{len(given)} faces, {REGIONS}, blend {R.DEFAULT_BLEND_MM:g} mm (read, blend, "
                                      "project, write)", f"{seconds:.2f} s"))
        written = [read_face_layer(r.path) for r in results]
        hard = w == 1.0
        spread = max(float(np.abs(f.points[hard] - written[0].points[hard]).max()) for f in written)
        same = all(np.array_equal(f.colors[hard], written[0].colors[hard]) for f in written)
        out.append(Row("standardise", "samples exactly the standard's / changed", f"{results[0].exact} / {results[0].changed}"))
        out.append(Row("standardise", "region spread across the set (points)", f"{spread:.1e} mm", "<= 1e-6 mm"))
        out.append(Row("standardise", "region texture identical across the set", str(same), "True"))
        for r in results:
            out.append(Row("standardise", f"{r.source}: lost as coefficients (shape, texture)",
                           f"{r.shape_rms_mm:.3f} mm, {r.texture_rms:.4f}"))
        own = {n: S.load_face(root, model, n) for n in given}
        mean = S.load_face(root, model, "average")
        neighbours = {"brows (from eyes)": ("eyes", regions.mask("brows")), "nose": (REGIONS, regions.mask("nose")),
                      "cheeks": (REGIONS, regions.mask("cheeks"))}
        for blend in BLENDS:
            wb = regions.weights(REGIONS, blend)
            slopes = [R.border_slope(regions, R.blend_faces(f.points, mean.points, wb) - f.points, wb) for f in own.values()]
            leak = ", ".join(f"{k} {regions.weights(names, blend)[m].mean():.2f}" for k, (names, m) in neighbours.items())
            out.append(Row("blend", f"{blend:g} mm: border slope p99 ({', '.join(own)})",
                           ", ".join(f"{s:.2f}" for s in slopes)))
            out.append(Row("blend", f"{blend:g} mm: mean weight on the neighbours", leak))
        if args.figures:
            from pipeline.render.region_figure import faces_figure, write_region_figure

            args.figures.mkdir(parents=True, exist_ok=True)
            write_region_figure(model, args.figures / "regions.png")
            grid = [[(own[n].points, own[n].colors) for n in given], [(f.points, f.colors) for f in written]]
            faces_figure(model, grid, ["own", "eyes+mouth\nof average"], given,
                         f"Standardised: eyes and mouth of the average face (blend {R.DEFAULT_BLEND_MM:g} mm)").save(
                args.figures / "standardise.png")
            face = own[given[-1]]
            row = [(face.points, face.colors)]
            for blend in (4.0, 8.0, 16.0):
                wb = regions.weights(REGIONS, blend)
                row.append((R.blend_faces(face.points, mean.points, wb), R.blend_faces(face.colors, mean.colors, wb)))
            faces_figure(model, [row], [""], ["own", "blend 4 mm", "blend 8 mm", "blend 16 mm"],
                         f"{given[-1]} with the eyes and mouth of the average: the blend band", size=220).save(
                args.figures / "blend.png")
    return out


def main() -> None:
    print_table(rows(), TITLE)


if __name__ == "__main__":
    main()
