"""Time the USD -> Mitsuba bridge (pipeline.render.bridge): ``mi.render`` alone vs the whole
per-image pipeline, scene reuse over a batch of expressions, and photoreal cost; prints a table.

    python benchmarks/bench_render.py [--size 512] [--spp 64] [--batch 20] [--repeat 3] [--rig rig.usdc]

The rig is the CC0 default expression model's head (pipeline.assets.expression, ~13k vertices,
its AU blend shapes) written by write_rig_layer with a 1024 x 1024 procedural albedo, unless
``--rig`` names one (copy it first); the animation gives ``--batch`` time codes, each a seeded
expression of 3-6 AUs at weights 0.3-1. The stimulus stage (a .usda in a temporary folder)
references the rig and adds a UsdGeom.Camera and two lights (a RectLight key, a DomeLight fill).

Figures (preview quality, ``--size``\\ :sup:`2`, ``--spp``):

* ``mi.render`` alone: StageRenderer.render on a built scene (median of ``--repeat`` after one
  warm-up render that compiles the kernels);
* whole per-image pipeline: Usd.Stage.Open of the stimulus stage (compose) + StageRenderer.update
  (blend shapes in numpy, xforms, mi.traverse update) + render + write PNG (8 bit) and EXR
  (float32, recipe header); overhead = pipeline / render - 1 (target <= 5 %);
* batch of ``--batch`` expressions of one identity through one StageRenderer: per-image cost /
  one mi.render (target <= 1.15);
* photoreal: per-image cost at the same size and spp for each skin boundary (build excluded),
  and the build; ``--photoreal-only`` measures just these against mi.render.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from _table import Row, print_table  # also makes the repository root importable
from bench_rangefinder import time_it
from bench_rig import procedural_png
from pxr import Gf, Usd, UsdGeom, UsdLux

import pipeline.usd  # noqa: F401  (registers the schema plugin first)

TITLE = "bench_render: USD -> Mitsuba bridge, per-image overhead and scene reuse"
TARGET_OVERHEAD = 0.05
TARGET_BATCH_RATIO = 1.15


def _rig(folder: Path, batch: int, seed: int = 0) -> Path:
    from pipeline.assets.expression import load_expression_model
    from pipeline.model.rig import RigHead
    from pipeline.usd import rig_layer as rl

    head = RigHead.from_expression_model(load_expression_model(None))
    rng = np.random.default_rng(seed)
    animation = {}
    for t in range(batch):
        chosen = rng.choice(len(head.tokens), size=rng.integers(3, 7), replace=False)
        animation[t] = {head.tokens[i]: float(rng.uniform(0.3, 1.0)) for i in chosen}
    return rl.write_rig_layer(folder / "rig.usdc", head, procedural_png(), animation, fps=30)


def stimulus_stage(folder: Path, rig: Path) -> Path:
    """A stimulus-like stage at ``folder/stimulus.usda`` referencing ``rig`` (camera, key, fill)."""
    path = folder / "stimulus.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 0.001)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    face = stage.DefinePrim("/Stimulus/Face")
    face.GetReferences().AddReference(str(rig))
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Stimulus"))
    cam = UsdGeom.Camera.Define(stage, "/Stimulus/Camera")
    cam.CreateFocalLengthAttr(85.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(36.0)
    cam.CreateClippingRangeAttr(Gf.Vec2f(10, 10000))
    UsdGeom.XformCommonAPI(cam).SetTranslate(Gf.Vec3d(0, 30, 650))
    key = UsdLux.RectLight.Define(stage, "/Stimulus/Lights/Key")
    key.CreateWidthAttr(400.0)
    key.CreateHeightAttr(400.0)
    key.CreateIntensityAttr(12.0)
    UsdGeom.XformCommonAPI(key).SetTranslate(Gf.Vec3d(-400, 300, 500))
    UsdGeom.XformCommonAPI(key).SetRotate(Gf.Vec3f(-25, -38, 0))
    UsdLux.DomeLight.Define(stage, "/Stimulus/Lights/Fill").CreateIntensityAttr(0.3)
    stage.GetRootLayer().Save()
    return path


def rows(argv=None) -> list[Row]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--batch", type=int, default=20)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--rig", type=Path, help="a rig.usdc to use (default: the CC0 default head)")
    parser.add_argument("--no-photoreal", action="store_true")
    parser.add_argument("--photoreal-only", action="store_true", help="mi.render preview vs photoreal only")
    args = parser.parse_args(argv)

    from pipeline.render.bridge import RenderOptions, StageRenderer
    from pipeline.render.colour import write_exr, write_png
    from pipeline.render.skin import BOUNDARIES

    out: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        rig = args.rig.resolve() if args.rig else _rig(folder, args.batch)
        stimulus = stimulus_stage(folder, rig)
        stage = Usd.Stage.Open(str(stimulus))
        times = list(range(args.batch)) if not args.rig else [stage.GetStartTimeCode()] * args.batch
        options = RenderOptions(width=args.size, height=args.size, spp=args.spp, seed=0)

        start = time.perf_counter()
        renderer = StageRenderer(stage, options, Usd.TimeCode(times[0]))
        build = time.perf_counter() - start
        n_vertices = sum(len(s.split) for s in renderer.sources)
        render_alone = time_it(renderer.render, args.repeat)      # after a warm-up (kernel compilation)

        label = f"{args.size}², {args.spp} spp, preview, {renderer.variant}"
        out.append(Row("render", f"mi.render alone ({label})", f"{render_alone:.3f} s"))
        if not args.photoreal_only:
            def pipeline_image(index: int, open_stage: bool) -> None:
                nonlocal stage
                if open_stage:
                    stage = Usd.Stage.Open(str(stimulus))                # USD compose
                renderer.update(stage, Usd.TimeCode(times[index % len(times)]))  # skel eval + scene update
                image = renderer.render()
                write_png(folder / f"image_{index}.png", image)
                write_exr(folder / f"image_{index}.exr", image, {"time": times[index % len(times)], "seed": 0})

            per_image = time_it(lambda: pipeline_image(1, True), args.repeat)
            start = time.perf_counter()
            for i in range(args.batch):
                pipeline_image(i, False)
            batch_per_image = (time.perf_counter() - start) / args.batch
            # the split of one pipeline image, outside the render
            start = time.perf_counter()
            stage = Usd.Stage.Open(str(stimulus))
            t_open = time.perf_counter() - start
            start = time.perf_counter()
            renderer.update(stage, Usd.TimeCode(times[-1]))
            t_update = time.perf_counter() - start
            image = renderer.render()
            start = time.perf_counter()
            write_png(folder / "split.png", image)
            write_exr(folder / "split.exr", image, {})
            t_write = time.perf_counter() - start

            out += [Row("render", "scene build (first image)", f"{build:.2f} s ({n_vertices} vertices)"),
                    Row("render", "whole per-image pipeline (open + update + render + PNG + EXR)", f"{per_image:.3f} s"),
                    Row("render", "  split: compose / skel eval + scene update / write",
                        f"{t_open * 1e3:.0f} / {t_update * 1e3:.0f} / {t_write * 1e3:.0f} ms"),
                    Row("render", "per-image overhead over mi.render", f"{(per_image / render_alone - 1) * 100:+.1f} %",
                        f"<= {TARGET_OVERHEAD:.0%}"),
                    Row("render", "  the same from the split ((compose + update + write) / mi.render; steady under load)",
                        f"{(t_open + t_update + t_write) / render_alone * 100:.1f} %", f"<= {TARGET_OVERHEAD:.0%}"),
                    Row("render", f"batch of {args.batch} expressions, one identity: per image / mi.render",
                        f"{batch_per_image:.3f} s = {batch_per_image / render_alone:.3f} x", f"<= {TARGET_BATCH_RATIO}")]
        if not args.no_photoreal:
            for boundary in BOUNDARIES:
                photo = RenderOptions(width=args.size, height=args.size, spp=args.spp, seed=0, quality="photoreal",
                                      skin_boundary=boundary)
                start = time.perf_counter()
                real = StageRenderer(stage, photo, Usd.TimeCode(times[-1]))
                photo_build = time.perf_counter() - start
                photo_render = time_it(real.render, max(1, args.repeat - 2))
                out.append(Row("render", f"photoreal per image ({args.size}², {args.spp} spp, volpath SSS, {boundary})",
                               f"{photo_render:.2f} s = {photo_render / render_alone:.1f} x preview "
                               f"(build {photo_build:.2f} s)"))
    return out


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
