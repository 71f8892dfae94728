"""Clouds as good as grids: the same virtual scans resampled as range grids, unorganised clouds and
meshes, side by side; prints a table (not a test).

    python benchmarks/bench_clouds.py [--n 12] [--seed 0] [--poses 15,20] [--order-seed 1] [--detail]

Subjects: ``n`` ICT-FaceKit identities (weights ~ N(0, 1) seeded by seed * 1000 + k, scan seeds
7000 + seed * 1000 + k: the identities and seeds of bench_resample, whose default seed is 0 too),
scanned by the virtual range finder (640 x 480 from 1 m, 0.2 mm noise) at random yaw, pitch
and roll within +-``pose`` deg, for each pose in ``--poses``, with the 68 iBUG landmarks
(annotated, 0.5 mm jitter) and normalised as the stages do. Each scan is resampled (group warp
from the faces' mean landmarks, the stage's default) in four forms:

* **grid**: the range image, triangulated on its sensor grid;
* **cloud**: the same points as an unorganised cloud (no grid; points in a random order seeded by
  ``--order-seed`` + k), triangulated by :func:`pipeline.geometry.cloud.triangulate_cloud`;
* **cloud + normals**: the same, with the normals a range scanner exports (area-weighted normals
  of its grid, ``tests/validation_helpers.py`` ``grid_normals``; seed ``--order-seed`` + 100 + k);
* **mesh**: the scanned head mesh itself, all of it (back of the head and its back faces, eyeballs)
  posed like the scan and normalised with the same landmarks: a photogrammetry-like mesh scan.

Figures per pose and form: seconds per scan of the pure ``resample_scan`` (triangulation, ray
casting, hole filling; mean over the scans but the first, a warm-up), the filled share (mean / max over faces, %), the
largest excess of a face's filled share over its grid's (percentage points), the faces above the
stage's 5 % limit, and correspondence (mean / p95 mm over the face outside the eye openings, as
tests/validation_helpers.py ``correspondence`` measures). Targets (issue 7): a cloud fills at
most its grid's share + 1 point and <= 5 %, matches the grid's correspondence within ~0.1 mm, and
resamples in <= 1 s per scan. ``--detail`` also prints each face's filled share per form.

``rows(argv)`` returns the figures (benchmarks/_table.py). Needs ../shared/data (ICT-FaceKit).
"""

from __future__ import annotations

import argparse
import statistics
import time

from _table import Row, print_table  # also makes the repository root importable (tests/)

import pipeline.usd  # noqa: F401  (registers the schema plugin)
from pipeline.cohort.config import RangeFinderConfig
from pipeline.geometry.resample import mean_reference, resample_scan
from tests import validation_helpers as vh

TITLE = "bench_clouds: range grids, unorganised clouds and meshes of the same scans"
FORMS = ("grid", "cloud", "cloud + normals", "mesh")


def forms_of(n: int, seed: int, pose_deg: float, order_seed: int):
    """(form -> scanned faces, reference vertices, reference faces, eye_face)."""
    grids, meshes, ref_v, ref_f, eye = vh.ict_subject_forms(n, seed, RangeFinderConfig(pose_deg=pose_deg))
    forms = {"grid": grids,
             "cloud": [vh.as_cloud(f, order_seed + k) for k, f in enumerate(grids)],
             "cloud + normals": [vh.as_cloud(f, order_seed + 100 + k, vh.grid_normals(f.scan))
                                 for k, f in enumerate(grids)],
             "mesh": meshes}
    return forms, ref_v, ref_f, eye


def measure(forms, ref_v, ref_f, eye) -> dict[str, dict]:
    """Per form: seconds per scan, filled shares (%), correspondence summary."""
    reference = mean_reference([f.landmarks for f in forms["grid"]])
    out = {}
    for name, faces in forms.items():
        seconds = []
        for f in faces:
            start = time.perf_counter()
            f.resampling = resample_scan(f.scan, f.landmarks, max_filled_fraction=1.0, subject_id=f.subject_id,
                                         reference=reference)
            seconds.append(time.perf_counter() - start)
        summary, _ = vh.correspondence(faces, ref_v, ref_f, eye)
        out[name] = {**summary, "seconds": statistics.mean(seconds[1:] or seconds),  # the first: warm-up
                     "filled": [100 * f.resampling.filled_fraction for f in faces],
                     "subjects": [f.subject_id for f in faces]}
    return out


def rows(argv: list[str] | None = None) -> list[Row]:
    """The figures for the options in ``argv`` (default: the command line)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=12, help="ICT identities (default 12)")
    parser.add_argument("--seed", type=int, default=0, help="identity and scan seed, as bench_resample's (default 0)")
    parser.add_argument("--poses", default="15,20", help="pose limits to scan at, deg, comma-separated (default 15,20)")
    parser.add_argument("--order-seed", type=int, default=1, help="seeds the clouds' random point orders (default 1)")
    parser.add_argument("--detail", action="store_true", help="also print each face's filled share per form")
    args = parser.parse_args(argv)
    poses = [float(p) for p in args.poses.split(",") if p.strip()]

    out = [Row("clouds", "ICT identities / seed / cloud order seed", f"{args.n} / {args.seed} / {args.order_seed}")]
    if not vh.ICT_PATH.exists():
        return out + [Row("clouds", "skipped", f"no {vh.ICT_PATH}")]
    for pose in poses:
        results = measure(*forms_of(args.n, args.seed, pose, args.order_seed))
        grid = results["grid"]
        if args.detail:
            print(f"\nfilled % per face at +-{pose:g} deg")
            print(f"{'form':16s}" + "".join(f"{s:>8s}" for s in grid["subjects"]))
            for name in FORMS:
                print(f"{name:16s}" + "".join(f"{v:8.2f}" for v in results[name]["filled"]))
        for name in FORMS:
            r = results[name]
            stage = f"clouds: +-{pose:g} deg / {name}"
            excess = max(c - g for c, g in zip(r["filled"], grid["filled"]))
            over = sum(v > 5.0 for v in r["filled"])
            out += [Row(stage, "s / scan (pure resample)", f"{r['seconds']:.3f} s / scan",
                        "<= 1 s / scan" if name.startswith("cloud") else ""),
                    Row(stage, "filled (mean / max)", f"{statistics.mean(r['filled']):.2f} / {max(r['filled']):.2f} %",
                        "<= 5 %"),
                    Row(stage, "faces over 5 % filled", f"{over} of {len(r['filled'])}")]
            if name != "grid":
                out += [Row(stage, "filled - grid's, worst face", f"{excess:+.2f} points", "<= +1 point"),
                        Row(stage, "correspondence mean / p95 (grid's)",
                            f"{r['mean']:.2f} / {r['p95']:.2f} ({grid['mean']:.2f} / {grid['p95']:.2f}) mm",
                            "grid's +- 0.1 mm")]
            else:
                out.append(Row(stage, "correspondence mean / p95", f"{r['mean']:.2f} / {r['p95']:.2f} mm"))
    return out


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
