"""Ground truth with ICT (issue 8 validity): ICT-FaceKit as both the scans and the generic model;
the rig's AUs of an ICT identity against that identity's true ICT expressions; prints a table per AU.

    .venv/bin/python benchmarks/bench_ict_expressions.py [--n 8] [--rigs 3] [--keep DIR] [--threshold 0.5]
        [--no-eyes] [--no-scan-conform] [--scanner rangefinder|mesh] [--scan-noise-mm 0.25]

``n`` ICT identities (``identity(kit, seed=k)``, weights ~ N(0, 1), k = 0 .. n-1, named ictNNN) are
scanned by the virtual range finder (default RangeFinderConfig, scan seed 7000 + k, the 68 iBUG
landmarks as annotated, jittered) and written as scan files (PLY + landmarks JSON + truth) into a
scans folder; ``--scanner mesh`` scans them instead all round their front half as a photogrammetry or
multi-view rig would (:func:`pipeline.cohort.multiview.scan_all_round`, seed 7000 + k: the ICT skin,
face + head_and_neck parts, remeshed to edges <= 1.5 mm, the vertices seen from a ring of views, yaw
-90..90 deg x pitch -30, 0, 30 deg, 0.25 mm normal noise (``--scan-noise-mm``), a random pose within +-20 deg, the same
landmarks and 0.5 mm jitter) and written as coloured triangle-mesh PLYs (no eyeballs, no mouth
interior); the project is built through resample (mm, metric; the pca stage is not needed), the
fit stage fits the ICT expression model (``fit.Config(model=<ICT dir>)``, default sample: the face
closest to the mean), and the rig stage rigs ``rigs`` subjects: the fit's sample first, then the
first other subjects, as a user's ``facestim rig`` would: with anatomical eyes (the eyeball helpers,
ICT region ``eyes``, are removed from the head, so the truth's vertices are taken without them;
``--no-eyes`` keeps them) and with the head conformed to the subject's scan beyond the resampled
region (:func:`pipeline.stages.rig.conform_head`; ``--no-scan-conform`` keeps the fit's
extrapolation). Per rig: the neutral surface error over the face part, on the fit's inside vertices
and the rest, and what the scan conform did.

Ground truth of AU ``a`` for identity i: the kit's neutral + identity i + the AU's offsets, i.e.
the kit's expression shapes (cm -> mm) combined by :data:`pipeline.model.expression.ARKIT_TO_FACS`
(:func:`pipeline.model.expression.arkit_to_facs`, the table the rig's AUs come from), on the
vertices the ICT expression model keeps (:data:`pipeline.assets.expression.ICT_PARTS`, in kit
order: rig vertex j is kit vertex ``keep[j]``). ICT's expression deltas do not depend on the
identity, so the truth is exact.

Frame (the KNOWN one, no fitting): the rig lies in the subject's normalised frame, so the truth
goes through the scan's pose (``scan.pose``, mesh -> sensor) and the subject's normalisation
(:func:`pipeline.geometry.normalize.normalization` of the annotated landmarks, as the normalize
stage does); distances are divided by that normalisation's scale, so they are true mm. A second
error column aligns the rig's NEUTRAL to the true neutral over the face region by a least-squares
similarity (Umeyama) and applies the same transform to the posed rig (this removes the fit's
global placement error; the offsets are compared the same way).

Moved region of AU a: the vertices of the ICT ``face`` part (the skin the scans see; eyeballs,
mouth socket and the back of the head excluded) whose true displacement exceeds ``threshold`` mm.
Per AU (one row; mm): the mean true displacement over the region | the SURFACE error (distance of
the posed rig's moved vertices to the posed true skin surface, ICT face + head_and_neck
triangles), it as % of the displacement, the neutral surface error over the same vertices | the
surface error over those moved vertices that are the fit's inside vertices (on the resampled
surface; the rest of the head is the fit's extrapolation) and their share | the surface error over
those moved vertices the subject's scan sees (their true neutral position within ``SEEN_MM`` of the
normalised scan surface, not on its edge) and their share | per-vertex errors
|posed rig - posed truth|: known frame, Umeyama, offset only (|rig offset - true offset|, the
transfer's own error), and the neutral per-vertex error; pass / fail of the issue's criteria on the
surface error (known frame): <= 20 % of the displacement AND <= 1 mm. Per-vertex errors include
tangential sliding of the fit's correspondence, which a surface error does not see.
``rows(argv)`` returns
the figures (benchmarks/_table.py).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from _table import ROOT, Row, print_table

import pipeline.usd  # noqa: F401  (registers the schema plugin)
from pipeline.assets.expression import ICT_PARTS
from pipeline.assets.ict import CM_TO_MM, KIT_FILE, identity, load_face_kit
from pipeline.build import build
from pipeline.cohort.config import RangeFinderConfig
from pipeline.cohort.rangefinder import scan_mesh
from pipeline.cohort.multiview import scan_all_round
from pipeline.cohort.writer import write_mesh_scan, write_virtual_scan
from pipeline.geometry.normalize import normalization
from pipeline.geometry.resample import scan_triangles
from pipeline.geometry.surface import distance_to_surface
from pipeline.model.conform import scan_surface
from pipeline.model.expression import arkit_to_facs, au_sort_key
from pipeline.model.rig import evaluate_rig
from pipeline.project import RESAMPLE_LAYER, Project
from pipeline.stages import fit, rig
from pipeline.usd.normalize_layer import read_normalized_scan
from pipeline.usd.rig_layer import read_rig_layer

TITLE = "bench_ict_expressions: rig AUs of ICT identities vs ICT ground truth"
ICT_DIR = ROOT.parent / "shared" / "data" / "ict-facekit-light"
TARGET = "<= 20 % and <= 1 mm"
MAX_FRACTION, MAX_MM = 0.20, 1.0
SEEN_MM = 1.0   # a moved vertex counts as seen by the scan when its true neutral lies this near the scan surface


def kit_truth(folder: Path):
    """(keep (k,) kit vertex ids of the expression model in its order, face (k,) bool: ICT face part,
    skin (k,) bool: face + head_and_neck parts,
    AU offsets token -> (k, 3) mm in the kit frame)."""
    with np.load(folder / KIT_FILE) as kit:
        n = len(kit["neutral"])
        parts = {str(p): (int(r[0]), int(r[1])) for p, r in zip(kit["part_names"], kit["part_vertex_ranges"])}
        names = [str(s) for s in kit["expression_names"]]
        deltas = np.asarray(kit["expression_deltas"], np.float64)
    keep = np.zeros(n, bool)
    for part in ICT_PARTS:
        lo, hi = parts[part]
        keep[lo:hi + 1] = True
    face, skin = np.zeros(n, bool), np.zeros(n, bool)
    lo, hi = parts["face"]
    face[lo:hi + 1] = True
    for part in ("face", "head_and_neck"):
        lo, hi = parts[part]
        skin[lo:hi + 1] = True
    ids = np.flatnonzero(keep)
    aus = arkit_to_facs({name: deltas[i][ids] * CM_TO_MM for i, name in enumerate(names)})
    return ids, face[ids], skin[ids], {k: np.asarray(v, np.float64) for k, v in aus.items()}


def kit_skin_ids(folder: Path) -> np.ndarray:
    """Kit vertex ids of the ICT face and head_and_neck parts (the skin a scanner delivers)."""
    with np.load(folder / KIT_FILE) as kit:
        ranges = {str(p): (int(r[0]), int(r[1])) for p, r in zip(kit["part_names"], kit["part_vertex_ranges"])}
    return np.concatenate([np.arange(ranges[p][0], ranges[p][1] + 1) for p in ("face", "head_and_neck")])


def umeyama(source: np.ndarray, target: np.ndarray):
    """Least-squares similarity target ~ s R source + t: returns a function applying it."""
    ms, mt = source.mean(0), target.mean(0)
    a, b = source - ms, target - mt
    u, d, vt = np.linalg.svd(b.T @ a / len(a))
    e = np.eye(3)
    if np.linalg.det(u @ vt) < 0:
        e[2, 2] = -1
    r = u @ e @ vt
    s = float(np.trace(np.diag(d) @ e) / (a ** 2).sum(1).mean())
    return lambda p: s * (np.asarray(p, np.float64) - ms) @ r.T + mt


def rows(argv: list[str] | None = None) -> list[Row]:
    parser = argparse.ArgumentParser(description=TITLE)
    parser.add_argument("--n", type=int, default=8, help="ICT identities scanned into the project (default 8)")
    parser.add_argument("--rigs", type=int, default=3, help="subjects rigged: the fit's sample + the first others")
    parser.add_argument("--threshold", type=float, default=0.5, help="moved region: true displacement > MM")
    parser.add_argument("--keep", help="folder for the scans and project (default: temporary)")
    parser.add_argument("--no-eyes", dest="eyes", action="store_false",
                        help="rig without anatomical eyes (keeps the eyeball helpers; default: the rig stage's eyes)")
    parser.add_argument("--no-scan-conform", dest="scan_conform", action="store_false",
                        help="rig without conforming the head to the subject's scan beyond the resampled region")
    parser.add_argument("--scanner", choices=("rangefinder", "mesh"), default="rangefinder",
                        help="rangefinder: one frontal range image (default); mesh: a full-coverage mesh scan "
                             "from a ring of views (photogrammetry-like)")
    parser.add_argument("--scan-noise-mm", type=float, default=0.25,
                        help="the mesh scanner's noise along the normal (default 0.25 mm)")
    args = parser.parse_args(argv)
    if not (ICT_DIR / KIT_FILE).is_file():
        return [Row("ict gt", "ICT-FaceKit Light", "skipped: ../shared/data/ict-facekit-light is absent")]
    root = Path(args.keep or tempfile.mkdtemp(prefix="bench-ict-expr-"))
    kit = load_face_kit(ICT_DIR)
    keep, face, skin, truth_aus = kit_truth(ICT_DIR)
    if args.eyes:  # the rig stage removes the eyeball helpers (region 'eyes') from the head
        from pipeline.assets.expression import load_expression_model

        bare = ~load_expression_model(str(ICT_DIR)).regions["eyes"]
        keep, face, skin = keep[bare], face[bare], skin[bare]
        truth_aus = {k: v[bare] for k, v in truth_aus.items()}
    else:
        bare = slice(None)
    scans, truth = root / "scans", {}
    scannable = np.zeros(len(kit.neutral), bool)   # the mesh scanner's skin: kit vertices of face + head_and_neck
    scannable[kit_skin_ids(ICT_DIR)] = True
    start = time.perf_counter()
    for k in range(args.n):
        sid = f"ict{k:03d}"
        mesh, lm, _ = identity(kit, k, name=sid)
        if args.scanner == "mesh":
            scan = scan_all_round(mesh, lm, 7000 + k, scannable[mesh.faces].all(axis=1), noise_mm=args.scan_noise_mm)
            write_mesh_scan(scans, sid, scan)
        else:
            scan = scan_mesh(mesh, lm, RangeFinderConfig(), 7000 + k)
            write_virtual_scan(scans, sid, scan, mesh)
        n = normalization(scan.landmarks)
        truth[sid] = (np.asarray(mesh.vertices, np.float64)[keep], scan.pose, n)
    out = [Row("ict gt", f"{args.n} ICT identities scanned (seeds 0..{args.n - 1}) by the {args.scanner} scanner",
               f"{time.perf_counter() - start:.1f} s")]
    project = Project(root / "project", scans)
    start = time.perf_counter()
    build(project, until="resample")
    out.append(Row("ict gt", "build through resample", f"{time.perf_counter() - start:.1f} s"))
    report = fit.run(project, fit.Config(model=str(ICT_DIR)), force=True)
    from pipeline.usd.fit_layer import read_fit_layer

    fitted = read_fit_layer(project.fit_layer)
    sample = fitted.sample
    inside = np.zeros(fitted.n_vertices, bool)
    inside[fitted.inside] = True
    inside = inside[bare]
    out.append(Row("ict gt", f"fit of the ICT model through {sample}", f"{report.seconds:.1f} s"))
    ids = project.subject_ids(RESAMPLE_LAYER)
    rigged = [sample] + [s for s in ids if s != sample][: max(args.rigs - 1, 0)]
    passed = total = passed_in = passed_offset = passed_seen = 0
    for sid in rigged:
        report = rig.run(project, sid, rig.Config(model=str(ICT_DIR), texture_size=64, eyes=args.eyes,
                                                   scan_conform=args.scan_conform), force=True)
        head = read_rig_layer(project.rig_layer(sid)).head
        vertices, pose, n = truth[sid]

        def to_frame(p):
            return n.apply(p @ pose[:3, :3].T + pose[:3, 3])

        rig0 = np.asarray(head.vertices, np.float64)
        gt0 = to_frame(vertices)
        align = umeyama(rig0[face], gt0[face])
        neutral = np.linalg.norm(rig0 - gt0, axis=1) / n.scale
        neutral_u = np.linalg.norm(align(rig0) - gt0, axis=1) / n.scale
        name = f"{sid}" + (" (sample)" if sid == sample else "")
        out.append(Row(name, "AU (moved vertices): disp | surface err, % of disp, neutral surface err | surface err on the fit's "
                             "inside vertices, their share | surface err on the vertices the scan sees, their share | "
                             "vertex err: known, "
                             "Umeyama, offset only, neutral (mm)", "", "surface err " + TARGET))
        out.append(Row(name, "rig stage seconds / neutral vertex error over the face part (known / Umeyama)",
                       f"{report.seconds:.1f} s / {neutral[face].mean():.2f} / {neutral_u[face].mean():.2f} mm"))
        skin_faces = head.faces[skin[head.faces].all(axis=1)]
        record, _ = read_normalized_scan(project.normalize_layer(sid))
        foot = scan_surface(record.scan.points, scan_triangles(record.scan, record.scan.points)).closest(gt0, 5.0)
        seen = (foot.distance < SEEN_MM * n.scale) & ~foot.border   # the scan has the true neutral skin there
        surface0 = distance_to_surface(rig0[face], gt0, skin_faces) / n.scale
        on_face = inside[face]
        out.append(Row(name, "neutral SURFACE error over the face part: all / the fit's inside / the rest (mean, p95)",
                       f"{surface0.mean():.2f} / {surface0[on_face].mean():.2f} / {surface0[~on_face].mean():.2f} mm, "
                       f"p95 {np.percentile(surface0[~on_face], 95):.2f}" if (~on_face).any() else "-"))
        conform = report.details[str(project.rig_layer(sid))].get("scan_conform")
        out.append(Row(name, "scan conform: skin vertices beyond the resampled region conformed to the scan, "
                             "their distance to it before -> after",
                       f"{conform['conformed_vertices']} of {conform['candidates']} ({100 * conform['conformed_share']:.0f}%), "
                       f"{conform['before_mean_mm']:.2f} -> {conform['residual_mean_mm']:.3f} mm, {conform['seconds']:.1f} s"
                       if conform else "off"))
        for token in sorted(set(head.aus) & set(truth_aus), key=au_sort_key):
            offset = truth_aus[token]
            moved = face & (np.linalg.norm(offset, axis=1) > args.threshold)
            if not moved.any():
                out.append(Row(name, f"{token}: no face vertex moves > {args.threshold:g} mm", "-"))
                continue
            posed = evaluate_rig(head, {token: 1.0})
            gt = to_frame(vertices + offset)
            disp = np.linalg.norm(gt - gt0, axis=1)[moved] / n.scale
            surf_all = distance_to_surface(posed[moved], gt, skin_faces) / n.scale
            surf = surf_all
            on = inside[moved]
            sees = seen[moved]
            surf0 = distance_to_surface(rig0[moved], gt0, skin_faces) / n.scale
            err = np.linalg.norm(posed - gt, axis=1)[moved] / n.scale
            err_u = np.linalg.norm(align(posed) - gt, axis=1)[moved] / n.scale
            err_o = np.linalg.norm((posed - rig0) - (gt - gt0), axis=1)[moved] / n.scale
            fraction = surf.mean() / disp.mean()
            ok = fraction <= MAX_FRACTION and surf.mean() <= MAX_MM
            passed += ok
            total += 1
            ok_in = bool(on.any()) and surf_all[on].mean() <= min(MAX_FRACTION * disp[on].mean(), MAX_MM)
            ok_offset = err_o.mean() <= min(MAX_FRACTION * disp.mean(), MAX_MM)
            passed_in += ok_in
            ok_seen = bool(sees.any()) and surf_all[sees].mean() <= min(MAX_FRACTION * disp[sees].mean(), MAX_MM)
            passed_seen += ok_seen
            passed_offset += ok_offset
            out.append(Row(name, f"{token} ({moved.sum()} v)",
                           f"{disp.mean():5.2f} | {surf.mean():.2f} {100 * fraction:3.0f}% {surf0.mean():.2f} | "
                           f"{surf_all[on].mean() if on.any() else np.nan:.2f} {100 * on.mean():3.0f}% | "
                           f"{surf_all[sees].mean() if sees.any() else np.nan:.2f} {100 * sees.mean():3.0f}% | "
                           f"{err.mean():.2f} {err_u.mean():.2f} {err_o.mean():.2f} {neutral[moved].mean():.2f} "
                           f"{'pass' if ok else 'FAIL'}", TARGET))
    out.append(Row("ict gt", f"AUs passing (surface error, known frame), over {len(rigged)} rigs", f"{passed} / {total}", "all"))
    out.append(Row("ict gt", "AUs passing on the fit's inside moved vertices only (surface error vs their disp)",
                   f"{passed_in} / {total}", "all"))
    out.append(Row("ict gt", f"AUs passing on the moved vertices the scan sees (true neutral within {SEEN_MM:g} mm of "
                             "the scan surface, off its edges; surface error vs their disp)", f"{passed_seen} / {total}",
                   "all"))
    out.append(Row("ict gt", "AUs passing by the offset-only vertex error (the transfer alone)",
                   f"{passed_offset} / {total}", "all"))
    return out


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
