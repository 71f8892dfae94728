"""Time a morph video (pipeline.render.morph) and measure how far a rig interpolated between two
rigs is from a real rig of the midpoint face; prints a table.

    python benchmarks/bench_morph.py [--project DIR] [--from A] [--to B] [--frames 60] [--size 256]
                                     [--spp 16] [--midpoint]

Without ``--project`` the rigs are two rigs of the CC0 generic head written directly (the tests'
tests/stimulus_rigs.py, with stand-in eyes). With ``--project`` (a copy is made in a temporary
folder; the given one is never changed) its faces/<A|B>/rig.usdc are used.

Figures:

* a ``--frames`` morph A -> B with the expression neutral -> happiness (smoothstep), preview
  quality, ``--size``\\ :sup:`2`, ``--spp``, MP4 + GIF + PNG frames: frames per second over the
  whole call and the cost split (rig: faces given by coefficients rigged first, 0 here; load:
  rigs, textures and stimulus stage; build: the Mitsuba scene,
  once; compose: the session-layer overrides per frame; evaluate: rig mix, gaze and texture mix
  in numpy; render: StageRenderer.update + mi.render; encode: sRGB, PNG, MP4, GIF, manifest);
  the MP4 read back (frames, fps);
* ``--midpoint`` (a project with model.usdc, fit.usdc and faces made by ``facestim face``): the
  midpoint face of A and B in the model (mean of their coefficients, written by the face stage)
  rigged by the rig stage, against the 50/50 mix of A's and B's rigs: neutral head (max and RMS
  vertex distance, mm), AU offsets (largest per-AU RMS and max difference, mm), eye rotation
  centres (mm), eye mesh points (mm), albedo texture (max and RMS linear difference), and what
  the rig stage cost (s).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from _table import Row, print_table  # also makes the repository root importable

import pipeline.usd  # noqa: F401  (registers the schema plugin first)

TITLE = "bench_morph: morph video cost split and rig interpolation vs a real midpoint rig"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=TITLE)
    p.add_argument("--project", type=Path, help="a project with faces/<from|to>/rig.usdc (copied first)")
    p.add_argument("--from", dest="source", default="average_female")
    p.add_argument("--to", dest="target", default="average_male")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--midpoint", action="store_true", help="rig the midpoint face and compare (needs --project)")
    return p


def _copy_project(source: Path, folder: Path, faces: list[str]) -> Path:
    """The project's model, fit and the named faces (not subjects, renders, stimuli) under ``folder``."""
    root = folder / "project"
    root.mkdir()
    for name in ("model.usdc", "fit.usdc"):
        if (source / name).is_file():
            shutil.copy2(source / name, root / name)
    for face in faces:
        shutil.copytree(source / "faces" / face, root / "faces" / face)
    return root


def _morph_rows(root: Path, source: str, target: str, frames: int, size: int, spp: int) -> list[Row]:
    from pipeline.render import morph as rm

    spec = rm.simple_morph(source, target, frames=frames, fps="30", name="bench", expression=("neutral", "happiness"),
                           outputs=("mp4", "gif", "png"), resolution=(size, size), spp=spp)
    start = time.perf_counter()
    report = rm.render_morph(spec, root)
    wall = time.perf_counter() - start
    info = rm.read_video_info(report.folder / "bench.mp4")
    stage = f"morph {frames} frames {size}² {spp} spp"
    rows = [Row(stage, "frames per second (whole call)", f"{frames / wall:.2f} frames/s"),
            Row(stage, "wall time", f"{wall:.1f} s"),
            Row(stage, "Mitsuba variant", report.variant)]
    for key, value in report.seconds.items():
        per = f" ({1000 * value / frames:.0f} ms/frame)" if key not in ("rig", "load", "build") else ""
        rows.append(Row(stage, f"{key}", f"{value:.2f} s{per}"))
    rows.append(Row(stage, "MP4 read back", f"{info['frames']} frames, {info['fps']:g} fps, {info['size']}"))
    return rows


def _midpoint_rows(root: Path, source: str, target: str) -> list[Row]:
    from pipeline.model import morph as mm
    from pipeline.model import synthesis
    from pipeline.project import Project
    from pipeline.render import morph as rm
    from pipeline.stages import face as face_stage
    from pipeline.stages import rig as rig_stage
    from pipeline.usd.rig_layer import read_rig_layer

    project = Project(root)
    a, b = (read_rig_layer(project.rig_layer(n)).head for n in (source, target))
    if not (a.shape_coefficients.size and b.shape_coefficients.size):
        return [Row("midpoint rig", "skipped", "the rigs record no model coefficients")]
    model = face_stage.load_model(root)
    ca, cb = (synthesis.check(model, synthesis.Coefficients(h.shape_coefficients, h.texture_coefficients))
              for h in (a, b))
    mid = mm.mix_coefficients(np.array([0.5, 0.5]), [ca, cb])
    face_stage.from_coefficients(root, "midpoint", mid.shape, mid.texture)
    start = time.perf_counter()
    rig_stage.run(project, "midpoint")
    rig_seconds = time.perf_counter() - start
    sources = rm.load_sources(project, [source, target, "midpoint"])
    sa, sb, real = sources[source], sources[target], sources["midpoint"]
    w = np.array([0.5, 0.5])
    mixed = mm.mix_arrays(w, [sa.head.vertices, sb.head.vertices])
    d = np.linalg.norm(mixed - real.head.vertices, axis=1)
    rows = [Row("midpoint rig", "rig stage on the midpoint face", f"{rig_seconds:.1f} s (the cost of one real rig "
                                                                  "per continuum step)"),
            Row("midpoint rig", "neutral head: max / RMS vertex distance",
                f"{d.max():.3f} / {np.sqrt((d**2).mean()):.3f} mm"),
            Row("midpoint rig", "neutral head: A-B max distance (scale)",
                f"{np.linalg.norm(sa.head.vertices - sb.head.vertices, axis=1).max():.2f} mm")]
    au_rms, au_max, worst = 0.0, 0.0, ""
    for token in real.head.tokens:
        diff = np.linalg.norm(mm.mix_arrays(w, [sa.head.aus[token], sb.head.aus[token]]) - real.head.aus[token], axis=1)
        rms = float(np.sqrt((diff**2).mean()))
        if rms > au_rms:
            au_rms, worst = rms, token
        au_max = max(au_max, float(diff.max()))
    rows.append(Row("midpoint rig", "AU offsets: largest per-AU RMS / max difference",
                    f"{au_rms:.4f} mm ({worst}) / {au_max:.3f} mm"))
    if real.eye_centres is not None and sa.eye_centres is not None:
        centre = max(float(np.linalg.norm(mm.mix_arrays(w, [sa.eye_centres[s], sb.eye_centres[s]])
                                          - real.eye_centres[s])) for s in "LR")
        points = max(float(np.linalg.norm(mm.mix_arrays(w, [sa.eye_points[k], sb.eye_points[k]]) - v, axis=1).max())
                     for k, v in real.eye_points.items())
        rows.append(Row("midpoint rig", "eyes: rotation centre / mesh point max distance",
                        f"{centre:.3f} / {points:.3f} mm"))
    if real.albedo is not None:
        t = mm.mix_arrays(w, [sa.albedo, sb.albedo]) - real.albedo
        rows.append(Row("midpoint rig", "albedo: max / RMS linear difference",
                        f"{np.abs(t).max():.4f} / {np.sqrt((t**2).mean()):.5f}"))
    return rows


def rows(argv=None) -> list[Row]:
    args = _parser().parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        if args.project is not None:
            root = _copy_project(args.project, folder, [args.source, args.target])
            source, target = args.source, args.target
        else:
            from tests.stimulus_rigs import IDENTITIES, add_eyes, make_rigs

            project = make_rigs(folder / "project")
            for offset, name in zip((0.0, 2.0), IDENTITIES):
                add_eyes(project.rig_layer(name), offset)
            root, (source, target) = project.root, IDENTITIES
        out = _morph_rows(root, source, target, args.frames, args.size, args.spp)
        if args.midpoint:
            out += _midpoint_rows(root, source, target) if args.project else [
                Row("midpoint rig", "skipped", "needs --project (a model and faces made from it)")]
    return out


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
