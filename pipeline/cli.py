"""Command line: ``facestim demo | cohort | build | scan | normalize | resample | pca | fit | face | rig | render |
figures | expression | gaze | morph | revcorr | standardise | swap | regions | serve``.

Thin: parses, calls library functions, maps errors to exit codes (2: bad input or data, with one
line naming the file and the problem). Stage options, their defaults and help come from each
stage's ``Config`` (:mod:`pipeline.config`).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from pipeline import __version__
from pipeline.config import add_config_options, config_from_args
from pipeline.errors import FaceStimError, InputError

log = logging.getLogger("facestim")

DEFAULT_PROJECT = "facestim-demo"


@contextmanager
def progress_bar(label: str, total: int, quiet: bool):
    """A rich progress bar on stderr; yields a callback taking the item just finished."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.fields[item]}"), console=console, disable=quiet, transient=False) as bar:
        task = bar.add_task(label, total=total, item="")
        yield lambda item: bar.update(task, advance=1, item=item)


def _stage_modules():
    from pipeline.stages import STAGES

    return {stage.NAME: stage for stage in STAGES}


def _project(args):
    from pipeline.project import Project

    return Project(args.project, getattr(args, "scans", None))


# ============================================================================ cohort


def _cohort_config(args):
    from pipeline.cohort.config import CohortConfig

    ethnicity = []
    for part in args.ethnicity.split(","):
        name, _, share = part.partition("=")
        try:
            ethnicity.append((name.strip(), float(share or 1.0)))
        except ValueError:
            raise InputError(f"--ethnicity: share {share!r} of {name!r} is not a number") from None
    low, _, high = args.age.partition("-")
    try:
        age = (float(low), float(high or low))
    except ValueError:
        raise InputError(f"--age: {args.age!r} is not a range like 20-29") from None
    return CohortConfig(groups=(("female", args.women), ("male", args.men)), ethnicity=tuple(ethnicity),
                        age_years=age, detail_sd=args.detail_sd, seed=args.seed)


def _finder_config(args):
    from pipeline.cohort.config import RangeFinderConfig

    return RangeFinderConfig(distance_mm=args.distance_mm, width=args.width, height=args.height,
                             noise_mm=args.noise_mm, pose_deg=args.pose_deg, holes=args.holes)


def cmd_cohort(args) -> int:
    from pipeline.cohort.writer import write_cohort

    config, finder = _cohort_config(args), _finder_config(args)
    with progress_bar("cohort + virtual scans", config.count, args.quiet) as advance:
        written = write_cohort(args.out, config, finder, cache=args.cache, progress=advance)
    log.info("wrote %d virtual scans to %s", len(written), args.out)
    return 0


def _add_cohort_options(p: argparse.ArgumentParser) -> None:
    from pipeline.cohort.config import COHORT_POSE_DEG, CohortConfig, RangeFinderConfig

    cohort, finder = CohortConfig(), RangeFinderConfig()
    counts = dict(cohort.groups)
    low, high = cohort.age_years
    g = p.add_argument_group("cohort")
    g.add_argument("--women", type=int, default=counts["female"], help=f"number of female subjects (default {counts['female']})")
    g.add_argument("--men", type=int, default=counts["male"], help=f"number of male subjects (default {counts['male']})")
    mix = ",".join(f"{name}={share:g}" for name, share in cohort.ethnicity)
    g.add_argument("--ethnicity", default=mix, help=f"ethnicity mix, e.g. asian=0.5,caucasian=0.5 "
                   f"(african, asian, caucasian; default {mix})")
    g.add_argument("--age", default=f"{low:g}-{high:g}", help=f"age range in years (default {low:g}-{high:g})")
    g.add_argument("--detail-sd", type=float, default=cohort.detail_sd,
                   help=f"SD of face-detail modifiers (default {cohort.detail_sd:g})")
    g.add_argument("--seed", type=int, default=cohort.seed, help=f"cohort seed (default {cohort.seed})")
    g.add_argument("--cache", help="folder of the cached CC0 data wheel (default $FACESTIM_CACHE or ~/.cache/facestim)")
    f = p.add_argument_group("virtual range finder")
    for name, help_text in (("distance_mm", "sensor distance (mm)"), ("width", "sensor width in pixels"),
                            ("height", "sensor height in pixels"), ("noise_mm", "range noise SD (mm)"),
                            ("holes", "random holes per scan")):
        value = getattr(finder, name)
        f.add_argument("--" + name.replace("_", "-"), type=type(value), default=value,
                       help=f"{help_text} (default {value:g})")
    f.add_argument("--pose-deg", type=float, default=COHORT_POSE_DEG,
                   help=f"random yaw/pitch/roll limit (default {COHORT_POSE_DEG:g}; see README)")


# ============================================================================ stages and build


def _add_stage_options(p: argparse.ArgumentParser, stage, with_subjects: bool = True) -> None:
    if with_subjects:
        p.add_argument("--subjects", help="comma-separated subject ids (default: all)")
    p.add_argument("--force", action="store_true", help="rebuild even the layers that are up to date")
    add_config_options(p, stage.Config, title=f"{stage.NAME} options")


def cmd_stage(args) -> int:
    """One stage over the project (``facestim scan | normalize | resample | pca``)."""
    stage = _stage_modules()[args.command]
    config = config_from_args(stage.Config, args)
    project = _project(args)
    with progress_bar(stage.NAME, _stage_total(stage.NAME, project, args.subjects), args.quiet) as advance:
        report = stage.run(project, config, args.subjects, force=args.force, progress=advance)
    log.info("%s", report.summary())
    return 0


def _stage_total(name: str, project, subjects) -> int:
    """How many items a stage run will report (for the progress bar)."""
    from pipeline.io.scans_folder import find_scans
    from pipeline.project import NORMALIZE_LAYER, SCAN_LAYER

    if name == "pca":
        return 1
    if subjects:
        return len([s for s in subjects.split(",") if s.strip()])
    if name == "scan":
        return len(find_scans(project.scans))
    return len(project.subject_ids(SCAN_LAYER if name == "normalize" else NORMALIZE_LAYER))


def print_build_summary(reports, project, quiet: bool) -> None:
    """The summary table at the end of a build (stdout)."""
    from rich.console import Console
    from rich.table import Table

    if quiet:
        return
    console = Console()
    if not any(r.written for r in reports):
        console.print(f"facestim build: {project.root}: up to date "
                      f"({sum(len(r.up_to_date) for r in reports)} layers unchanged)")
        return
    table = Table(title=f"facestim build: {project.root}")
    for column, justify in (("stage", "left"), ("written", "right"), ("up to date", "right"), ("seconds", "right")):
        table.add_column(column, justify=justify)
    for r in reports:
        table.add_row(r.stage, str(len(r.written)), str(len(r.up_to_date)), f"{r.seconds:.2f}")
    table.add_row("total", "", "", f"{sum(r.seconds for r in reports):.2f}")
    console.print(table)
    by_stage = {r.stage: r for r in reports}
    faces = by_stage.get("resample")
    if faces and faces.details:
        filled = [v["filled_percent"] for v in faces.details.values()]
        mirrored = [v.get("mirrored_percent", 0.0) for v in faces.details.values()]
        sexes = [v["sex"] for v in faces.details.values()]
        console.print(f"{len(filled)} faces resampled ({sexes.count('female')} female, {sexes.count('male')} male); "
                      f"filled points {min(filled):.2f}-{max(filled):.2f} % (mean {sum(filled) / len(filled):.2f} %), "
                      f"mirrored {min(mirrored):.2f}-{max(mirrored):.2f} % (mean {sum(mirrored) / len(mirrored):.2f} %)")
    model = by_stage.get("pca")
    if model and model.details:
        m = next(iter(model.details.values()))
        console.print(f"model: {m['faces']} faces, {m['shape_components']} shape components "
                      f"({100 * m['shape_variance']:.1f} % of the variance), {m['texture_components']} texture "
                      f"components ({100 * m['texture_variance']:.1f} %)")


def cmd_build(args) -> int:
    from pipeline.build import build
    from pipeline.io.scans_folder import find_scans

    stages = _stage_modules()
    configs = {name: config_from_args(stage.Config, args) for name, stage in stages.items()}
    project = _project(args)
    n = len(find_scans(project.scans))
    with progress_bar("build", 3 * n + 1, args.quiet) as advance:
        reports = build(project, configs, force=args.force, progress=lambda stage, item: advance(f"{stage} {item}"))
    print_build_summary(reports, project, args.quiet)
    return 0


def cmd_demo(args) -> int:
    from pipeline.project import Project
    from pipeline.render.figures import MIN_PANEL_SIZE, PANEL_SIZE, write_figures

    split = {}
    start = last = time.perf_counter()

    def lap(name):
        nonlocal last
        now = time.perf_counter()
        split[name] = now - last
        last = now

    args.out = args.scans = Project(args.project).demo_scans_dir
    cmd_cohort(args)
    lap("cohort")
    cmd_build(args)
    lap("build")
    project = _project(args)
    # a small preview demo (--size below the panels' size) gets panels of its size too
    panel = PANEL_SIZE if args.size is None else max(MIN_PANEL_SIZE, min(PANEL_SIZE, args.size))
    written = write_figures(project.root, project.figures_dir, size=panel)
    log.info("wrote %d figures to %s", len(written), project.figures_dir)
    lap("figures")
    rigs = demo_rigs(project)
    lap("rigs")
    if rigs:
        from dataclasses import replace

        from pipeline.render.batch import demo_design

        design = demo_design(project)
        settings = design.render
        if args.size is not None:
            settings = replace(settings, width=args.size, height=args.size)
        if args.spp is not None:
            settings = replace(settings, spp=args.spp)
        report = render_with_progress(replace(design, render=settings), project, args.jobs, None, args.force,
                                      args.quiet)
        log.info("%s", report.summary())
        lap("renders")
    log.info("demo finished in %.1f s (%s): project %s", time.perf_counter() - start,
             ", ".join(f"{k} {v:.1f} s" for k, v in split.items()), project.root)
    return 0


def render_with_progress(design, project, jobs: int, scheduler, force: bool, quiet: bool, prune: bool = False):
    """Render a design (or design file) with :func:`pipeline.render.batch.render_design` and a
    progress bar over the images it has to render."""
    from contextlib import ExitStack

    from pipeline.render.batch import render_design
    from pipeline.render.design import Design, load_design

    design = design if isinstance(design, Design) else load_design(design)
    with ExitStack() as stack:
        advance = []

        def on_plan(plan):
            advance.append(stack.enter_context(progress_bar(f"render {design.name}", len(plan.todo), quiet)))

        return render_design(design, project, jobs=jobs, scheduler=scheduler, force=force, on_plan=on_plan,
                             progress=lambda stem: advance[0](stem), prune=prune)


def cmd_render(args) -> int:
    """``facestim render``: a design's images into renders/<design>/ (:mod:`pipeline.render.batch`)."""
    report = render_with_progress(args.design, _project(args), args.jobs, args.scheduler, args.force, args.quiet,
                                  args.prune)
    print(report.summary())
    from pipeline.render import design, morph

    for spec in morph.design_morphs(design.load_design(args.design)):   # [morphs.NAME] tables
        print(morph.render_morph(spec, _project(args), force=args.force).summary())
    return 0


def demo_rigs(project, sexes=("female", "male")) -> list:
    """The demo's last step: fit.usdc, the average face of each sex (``faces/average_<sex>``) and its
    rig. Best effort: a failure (no subject of a sex, a fit that does not converge, no generic
    model) is logged as a warning and the demo still succeeds with its model and figures. Returns
    the rig layers written."""
    from pipeline.stages import face, fit, rig

    written = []
    try:
        fit.run(project)
        for sex in sexes:
            name = f"average_{sex}"
            try:
                face.average(project, name, sex=sex)
            except InputError as exc:
                log.warning("demo: no %s: %s", name, exc)
                continue
            report = rig.run(project, name)
            for layer, d in report.details.items():
                log.info("wrote %s (%d AUs, seam %.2f %%, %.1f s)%s", layer, d["aus"], d["seam_percent"], d["seconds"],
                         _eye_summary(d))
            written.append(project.rig_layer(name))
    except (FaceStimError, ValueError) as exc:
        log.warning("demo: no rigs: %s", exc)
    return written


# ============================================================================ fit


def cmd_fit(args) -> int:
    """``facestim fit``: the generic model through the sample face (:mod:`pipeline.stages.fit`)."""
    from pipeline.stages import fit

    config = config_from_args(fit.Config, args)
    report = fit.run(_project(args), config, args.subjects, force=args.force)
    for layer, d in report.details.items():
        print(f"{layer}: {d['model']} fitted through {d['sample']}: mean residual {d['residual_mean_mm']:.3f} mm, "
              f"p95 {d['residual_p95_mm']:.3f} mm, max {d['residual_max_mm']:.3f} mm over {d['face_vertices']} "
              f"face-region vertices ({100 * d['coverage']:.0f}% of the face region) in {report.seconds:.1f} s")
    log.info("%s", report.summary())
    return 0


# ============================================================================ faces and figures


def _eye_summary(d: dict) -> str:
    """The eyes part of a rig report line ('' without eyes)."""
    if "ipd_mm" not in d:
        return ""
    return (f"; eyes: IPD {d['ipd_mm']:.1f} mm, scale {d['eye_scale']['L']:.3f}/{d['eye_scale']['R']:.3f}, lid "
            f"clearance >= {d['min_clearance_mm']:.2f} mm (lids pushed up to {d['max_lid_push_mm']:.2f} mm, AU offsets "
            f"changed up to {d['max_offset_change_mm']:.2f} mm)")


def _conform_summary(d: dict) -> str:
    """The scan-conform part of a rig report line ('' when the head was not conformed)."""
    c = d.get("scan_conform")
    if not c:
        return ""
    return (f"; scan conform: {c['conformed_vertices']} of {c['candidates']} skin vertices beyond the resampled "
            f"region ({100 * c['conformed_share']:.0f} %) moved onto the scan, {c['before_mean_mm']:.2f} -> "
            f"{c['residual_mean_mm']:.2f} mm from it")


def cmd_rig(args) -> int:
    """``facestim rig``: the FACS rig of one face (:mod:`pipeline.stages.rig`)."""
    from pipeline.stages import rig

    config = config_from_args(rig.Config, args)
    report = rig.run(_project(args), args.face, config, force=args.force)
    for layer, d in report.details.items():
        print(f"{layer}: {d['aus']} AU blend shapes on {d['vertices']} vertices, {d['texture_size']}^2 albedo "
              f"(seam {d['seam_percent']:.2f} %) in {d['seconds']:.1f} s{_eye_summary(d)}{_conform_summary(d)}")
    for layer in report.up_to_date:
        print(f"{layer}: up to date")
    return 0


def cmd_face(args) -> int:
    from pipeline.stages import face

    config = config_from_args(face.Config, args)
    result = face.run(_project(args), args.name, config)
    if result.shape_rms_mm is not None:
        print(f"{config.project_scan}: reconstruction error {result.shape_rms_mm:.4f} mm RMS (shape), "
              f"{result.texture_rms:.5f} RMS linear RGB (texture)")
    log.info("wrote %s: %s", result.path, result.description)
    return 0


def cmd_figures(args) -> int:
    from pipeline.render.figures import write_figures

    written = write_figures(args.project, args.out, size=args.size)
    log.info("wrote %d figures to %s: %s", len(written), args.out, ", ".join(p.name for p in written))
    return 0


# ============================================================================ gaze


def _numbers(text: str, counts: tuple[int, ...], option: str, what: str) -> list[float]:
    """Comma-separated finite numbers; InputError naming the option."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in counts or not all(math.isfinite(v) for v in values):
        raise InputError(f"{option} {text!r} must be {what}")
    return values


def cmd_gaze(args) -> int:
    """``facestim gaze RIG``: aim the rig's eyes (:func:`pipeline.usd.gaze_layer.author_gaze`)."""
    from pipeline.io.fixations import read_fixations
    from pipeline.model.gaze import GazeRules, target_from_angles
    from pipeline.usd.gaze_layer import author_gaze, find_eyes
    from pipeline.usd.layers import open_stage

    rules = GazeRules(kappa_deg=args.kappa, listing=not args.no_listing, clamp=args.clamp)
    rig = Path(args.rig)
    if not rig.is_file():
        raise InputError("no such rig or stage file", rig)
    kwargs: dict = {}
    times = None if args.time is None else [args.time]
    space = args.space
    if args.target is not None:
        kwargs["target"] = _numbers(args.target, (3,), "--target", "three numbers x,y,z (mm)")
    elif args.angles is not None:
        kwargs["angles"] = _numbers(args.angles, (2, 3), "--angles", "az,el or az,el,distance (degrees, mm)")
    elif args.camera or args.camera_prim:
        kwargs["camera"] = args.camera_prim or True
    else:
        spec = read_fixations(args.sequence)
        space = spec.space or space
        centres = find_eyes(open_stage(rig), args.rig_prim).centres
        fixations = []
        for t, kind, values in spec.fixations:
            if kind == "angles" and space == "stage":
                raise InputError("angles are head-frame; a sequence in stage space takes targets only", args.sequence)
            fixations.append((t, list(values) if kind == "target" else target_from_angles(*values, centres)))
        kwargs["fixations"] = fixations
        kwargs["fps"] = spec.fps or args.fps or float(open_stage(rig).GetTimeCodesPerSecond())
        if spec.start is not None and times is None:
            times = [spec.start]
    result = author_gaze(rig, times=times, space=space, rules=rules, rig=args.rig_prim, **kwargs)
    first, last = result.times[0], result.times[-1]
    span = f"time code {first:g}" if len(result.times) == 1 else f"{len(result.times)} time codes {first:g}-{last:g}"
    print(f"{rig}: gaze at {span}: target ({', '.join(f'{v:.1f}' for v in result.targets[0])}) mm; "
          f"L az {result.azimuth_deg['L'][0]:+.2f} el {result.elevation_deg['L'][0]:+.2f}, "
          f"R az {result.azimuth_deg['R'][0]:+.2f} el {result.elevation_deg['R'][0]:+.2f} deg, "
          f"vergence {result.vergence_deg[0]:.3f} deg" + (", clamped" if result.clamped.any() else ""))
    return 0


def _add_gaze_parser(sub) -> None:
    g = sub.add_parser("gaze", help="aim a rig's eyes at a target, at angles, at the camera, or through a sequence",
                       description="Author the eyes' gaze (xformOp:orient time samples, FaceStimGazeAPI, lids that "
                                   "follow gaze in the SkelAnimation) in RIG (a rig.usdc, or a stage that holds "
                                   "one), saved in place atomically. Targets in mm; angles in degrees from the "
                                   "cyclopean point (azimuth + toward the subject's left, elevation + up). A "
                                   "sequence FILE (.toml or .csv) lists fixations joined by main-sequence saccades "
                                   "(format: pipeline/io/fixations.py, README).")
    g.add_argument("rig", metavar="RIG", help="the rig or stage file")
    what = g.add_mutually_exclusive_group(required=True)
    what.add_argument("--target", metavar="X,Y,Z", help="look at this point (mm, --space frame)")
    what.add_argument("--angles", metavar="AZ,EL[,DIST]", help="look in this direction, DIST mm away (default 1000)")
    what.add_argument("--camera", action="store_true", help="look at the stage's (first) camera")
    what.add_argument("--camera-prim", metavar="PATH", help="look at this camera prim")
    what.add_argument("--sequence", metavar="FILE", help="a fixation sequence (.toml or .csv) for dynamic gaze")
    g.add_argument("--space", choices=("head", "stage"), default="head",
                   help="frame of --target and sequence targets: the rig's head frame (default) or stage space")
    g.add_argument("--time", type=float, metavar="T", help="time code of the (first) sample (default: the start)")
    g.add_argument("--fps", metavar="FPS", help="frame rate of a CSV sequence's samples (default: the stage's)")
    g.add_argument("--rig-prim", metavar="PATH", help="the rig prim when the stage holds several rigs")
    g.add_argument("--kappa", type=float, default=5.0, help="angle kappa in degrees (0 = off; default 5)")
    g.add_argument("--no-listing", action="store_true", help="Fick gimbal instead of Listing's law")
    g.add_argument("--clamp", action="store_true",
                   help="move a target behind or too near the eyes onto the nearest allowed point (warns)")
    g.set_defaults(func=cmd_gaze)


# ============================================================================ expressions


def cmd_expression(args) -> int:
    """``facestim expression show | presets | curve`` (:mod:`pipeline.model.facs`)."""
    from pipeline.atomic import atomic_write_bytes
    from pipeline.model import facs

    scale = config_from_args(facs.IntensityScale, args)
    presets = facs.all_presets(args.presets, scale)
    if args.action == "presets":
        if args.write:
            facs.save_presets(args.write, presets.values())
            log.info("wrote %d presets to %s", len(presets), args.write)
        print(facs.format_presets(presets, scale))
        return 0
    weights = facs.parse_expression(args.spec, presets, scale)
    if args.sided:
        weights = facs.split_sides(weights)
    if args.action == "show":
        print(facs.format_weights(weights))
        return 0
    curve = config_from_args(facs.CurveConfig, args)
    samples = facs.Timeline.from_expression(weights, curve.envelope()).sample(curve.fps, curve.duration)
    if args.csv:
        atomic_write_bytes(args.csv, samples.to_csv().encode("utf-8"))
        log.info("wrote %d frames x %d AUs at %s fps to %s", len(samples.weights), len(samples.tokens),
                 samples.fps, args.csv)
    else:
        sys.stdout.write(samples.to_csv())
    return 0


def _add_expression_parser(sub) -> None:
    from pipeline.model import facs

    x = sub.add_parser("expression", help="FACS expressions: resolve AU codes and presets, sample time curves",
                       description="Expressions as FACS action units (Ekman, Friesen & Hager 2002): SPEC is "
                                   "terms joined by + or commas, e.g. \"happiness\", \"6C+12E\", "
                                   "\"AU12_L:0.4, AU45B\", \"fear:0.5 + 26B\" (see README, Expressions).")
    actions = x.add_subparsers(dest="action", required=True, metavar="ACTION")
    show = actions.add_parser("show", help="print the token -> weight table of an expression")
    presets = actions.add_parser("presets", help="list the presets (built-in and from --presets FILE)")
    curve = actions.add_parser("curve", help="sample an expression's onset-apex-offset curve at a frame rate (CSV)")
    for p in (show, curve):
        p.add_argument("spec", metavar="SPEC", help="the expression, e.g. \"6C+12E\" or \"happiness\"")
        p.add_argument("--sided", action="store_true", help="give bilateral AUs as _L and _R tokens")
    for p in (show, presets, curve):
        p.add_argument("--presets", "--file", dest="presets", metavar="TOML",
                       help="presets file overriding and extending the built-ins")
        add_config_options(p, facs.IntensityScale, title="intensity letters")
    presets.add_argument("--write", metavar="TOML", help="also write the listed presets to this file")
    add_config_options(curve, facs.CurveConfig, title="time curve")
    curve.add_argument("--csv", metavar="FILE", help="write the samples here (default: print them)")
    x.set_defaults(func=cmd_expression)


# ============================================================================ reverse correlation


def _template(text: str, labels) -> list[float]:
    """``"shape_pc1=1,shape_pc3=-0.5"`` (label=weight, others 0) -> a template over ``labels``."""
    values = dict.fromkeys(labels, 0.0)
    for part in filter(None, (p.strip() for p in text.split(","))):
        label, sep, weight = part.partition("=")
        if not sep or label.strip() not in values:
            raise InputError(f"--template: {part!r} is not LABEL=WEIGHT with a label of the study "
                             f"({', '.join(list(labels)[:4])}, ...)")
        values[label.strip()] = _numbers(weight, (1,), "--template", "a number")[0]
    return list(values.values())


def cmd_revcorr(args) -> int:
    """``facestim revcorr stimuli | simulate | analyse`` (:mod:`pipeline.render.revcorr`)."""
    from pipeline.atomic import atomic_write_bytes
    from pipeline.model import revcorr as rc
    from pipeline.render import revcorr as study

    if args.action == "stimuli" and args.dynamic:
        return _dynamic_stimuli(args)
    dynamic_only = [f"--{k.replace('_', '-')}" for k in _DYNAMIC_OPTIONS if getattr(args, k, None) is not None]
    if args.action == "stimuli" and dynamic_only:
        raise InputError(f"{dynamic_only[0]} applies to dynamic studies (give --dynamic)")
    if args.action != "stimuli":
        stimuli = rc.read_stimulus_table(study.study_dir(args.project, args.stimuli) / "stimuli.npz")
        if isinstance(stimuli, rc.DynamicStimulusSet):
            return _dynamic_simulate(args, stimuli) if args.action == "simulate" else _dynamic_analyse(args)
        if getattr(args, "dynamic", False):
            raise InputError(f"study {args.stimuli!r} is a static study (leave out --dynamic)")
        if args.action != "simulate" and (args.spp or args.no_video):
            raise InputError(f"--spp and --no-video apply to dynamic studies ({args.stimuli!r} is static)")
    if args.action == "stimuli":
        if args.space is None:
            raise InputError(f"--space is required ({', '.join(rc.SPACES)}), or --dynamic for AU time curves")
        aus = [a.strip() for a in args.aus.split(",") if a.strip()] if args.aus else None
        stimuli = study.make_study(args.project, args.space, args.base, args.trials, args.seed, args.pairs,
                                   args.sigma, args.components, aus, args.expression)
        report = study.write_study(args.project, args.out, stimuli, args.size, not args.no_render, args.limit,
                                   args.force)
        kind = "pairs" if stimuli.pairs else "single images"
        cost = f", {report.seconds_per_image:.3f} s per image" if report.images else ""
        print(f"{report.folder}: {stimuli.n_trials} trials ({kind}) in {stimuli.space} space, "
              f"{len(stimuli.labels)} dimensions, sigma {stimuli.sigma:g}, seed {stimuli.seed}; "
              f"{report.images} images{cost}")
        return 0
    if args.action == "simulate":
        answers = rc.simulate_observer(stimuli, _template(args.template, stimuli.labels.tolist()),
                                       args.internal_noise, args.seed)
        atomic_write_bytes(args.out, rc.responses_csv(stimuli, answers).encode("utf-8"))
        print(f"{args.out}: {stimuli.n_trials} simulated answers (internal noise {args.internal_noise:g})")
        return 0
    report = study.analyse(args.project, args.stimuli, args.responses, args.method or "difference", args.size,
                           args.scale, args.allow_missing)
    ci = report.ci
    top = sorted(range(len(ci.ci)), key=lambda i: -abs(ci.z[i]))[:3]
    print(f"{report.folder}: classification image of {ci.n_trials} trials ({ci.method}); strongest: " +
          ", ".join(f"{ci.labels[i]} {ci.ci[i]:+.3g} (z {ci.z[i]:+.1f})" for i in top) +
          f"; face at base +/- {report.scale:.3g} CI, heat map limit {report.heat_limit:.3g}")
    if args.face_layer:
        stimuli = rc.read_stimulus_table(report.folder.parent / "stimuli.npz")
        vector = stimuli.base + report.scale * ci.ci
        path = study.write_ci_face_layer(args.project, args.face_layer, stimuli, vector,
                                         f"base + {report.scale:.3g} x classification image of revcorr study "
                                         f"{args.stimuli} ({ci.n_trials} trials)")
        print(f"{path}: the CI face (rig it with `facestim rig --face {args.face_layer}` to render it)")
    return 0


#: ``revcorr stimuli`` options of dynamic studies only (None unless given).
_DYNAMIC_OPTIONS = ("curves", "duration", "fps", "bins", "max_aus", "min_peak", "spp", "video")
#: Trial counts of the simulated recovery curve (as benchmarks/bench_revcorr.py).
_CURVE_COUNTS = (100, 200, 500, 1000, 2000)


def _dynamic_stimuli(args) -> int:
    """``revcorr stimuli --dynamic``: AU time-curve clips (:func:`pipeline.render.revcorr.make_dynamic_study`)."""
    from pipeline.model import revcorr as rc
    from pipeline.render import revcorr as study

    if args.space not in (None, "au"):
        raise InputError(f"--dynamic studies put noise on AU time curves (--space au or none), not {args.space}")
    if args.components is not None:
        raise InputError("--components applies to shape and texture studies (dynamic studies take --aus)")
    value = {k: getattr(args, k) for k in _DYNAMIC_OPTIONS}
    aus = [a.strip() for a in args.aus.split(",") if a.strip()] if args.aus else None
    stimuli = study.make_dynamic_study(
        args.project, args.base, args.trials, args.seed, args.pairs, value["curves"] or "pulses", aus, args.expression,
        study.DYNAMIC_DURATION if value["duration"] is None else value["duration"], value["fps"] or study.DYNAMIC_FPS,
        study.DYNAMIC_BINS if value["bins"] is None else value["bins"], args.sigma, value["max_aus"],
        rc.PULSE_MIN_PEAK if value["min_peak"] is None else value["min_peak"])
    report = study.write_dynamic_study(args.project, args.out, stimuli, study.DYNAMIC_SIZE if args.size is None
                                       else args.size, value["spp"] or study.DYNAMIC_SPP,
                                       study.VIDEO_OUTPUTS[value["video"] or "mp4"], not args.no_render, args.limit,
                                       args.force)
    kind = "pairs" if stimuli.pairs else "single clips"
    cost = (f" (scene build {report.build_seconds:.2f} s, then {report.seconds_per_trial:.2f} s per trial)"
            if report.videos else "")
    print(f"{report.folder}: {stimuli.n_trials} trials ({kind}) of {stimuli.kind} AU curves, {len(stimuli.tokens)} AUs "
          f"x {stimuli.n_bins} time bins, {stimuli.n_frames} frames at {stimuli.fps} fps, seed {stimuli.seed}; "
          f"{report.videos} clips{cost}")
    return 0


def _dynamic_simulate(args, stimuli) -> int:
    """``revcorr simulate`` of a dynamic study: responses and the recovery curve."""
    from pipeline.atomic import atomic_write_bytes
    from pipeline.model import revcorr as rc
    from pipeline.render import revcorr as study

    template = study.dynamic_template(args.template, stimuli)
    answers = rc.simulate_observer(stimuli, template, args.internal_noise, args.seed)
    atomic_write_bytes(args.out, rc.responses_csv(stimuli, answers).encode("utf-8"))
    counts = sorted({n for n in _CURVE_COUNTS if n <= stimuli.n_trials} | {stimuli.n_trials})
    method = args.method or study.DYNAMIC_METHOD
    counts = [n for n in counts if method != "regression" or n > len(template) + 1]
    curve = rc.recovery_curve(stimuli, template, counts, args.internal_noise, args.seed, method)  # same answers
    print(f"{args.out}: {stimuli.n_trials} simulated answers (internal noise {args.internal_noise:g}); "
          f"r(CI, template) by trials ({method}): " + "  ".join(f"{n}: {r:.3f}" for n, r in curve.items()))
    return 0


def _dynamic_analyse(args) -> int:
    """``revcorr analyse`` of a dynamic study: the CI per AU and time bin, heat map, CI clip."""
    from pipeline.render import revcorr as study

    if args.face_layer:
        raise InputError("--face-layer applies to shape and texture studies (a dynamic CI is AU curves)")
    report = study.analyse_dynamic(args.project, args.stimuli, args.responses, args.method or study.DYNAMIC_METHOD,
                                   study.DYNAMIC_SIZE if args.size is None else args.size,
                                   args.spp or study.DYNAMIC_SPP, args.scale, args.allow_missing, not args.no_video)
    ci = report.ci
    top = sorted(range(len(ci.ci)), key=lambda i: -abs(ci.z[i]))[:3]
    print(f"{report.folder}: classification image of {ci.n_trials} trials ({ci.method}) over AU x time bin; "
          "strongest: " + ", ".join(f"{ci.labels[i]} {ci.ci[i]:+.3g} (z {ci.z[i]:+.1f})" for i in top) +
          f"; heat map limit {report.heat_limit:.3g}" +
          (f", CI expression base + {report.scale:.3g} CI" if not args.no_video else ""))
    return 0


def _add_revcorr_parser(sub) -> None:
    from pipeline.model.revcorr import DYNAMIC_KINDS, METHODS, SPACES

    x = sub.add_parser("revcorr", help="reverse correlation: noise stimuli in model space, classification images",
                       description="Reverse correlation in model space (README, Reverse correlation): `stimuli` "
                                   "draws seeded noise around a base face and renders it into "
                                   "<project>/revcorr/NAME/; `analyse` turns a responses CSV into the "
                                   "classification image, its face and heat map; `simulate` answers a study "
                                   "with a template observer. `stimuli --dynamic` puts random AU time curves on a "
                                   "rig and renders one clip per stimulus; its CI is per AU and time bin.")
    actions = x.add_subparsers(dest="action", required=True, metavar="ACTION")
    st = actions.add_parser("stimuli", help="draw and render a study's noise stimuli")
    st.add_argument("--project", required=True, help="project directory")
    st.add_argument("--base", default="average",
                    help="base face: average (model mean), a subject id or a face name; AU studies: a rig name")
    st.add_argument("--space", choices=SPACES, help="where the noise goes (required unless --dynamic)")
    st.add_argument("--trials", type=_positive_int, required=True, metavar="N")
    st.add_argument("--seed", type=int, default=0, metavar="S")
    st.add_argument("--out", required=True, metavar="NAME", help="study name (revcorr/NAME/)")
    st.add_argument("--pairs", action="store_true", help="two-alternative pairs: base + noise, base - noise")
    st.add_argument("--sigma", type=float, help="noise SD (SD units; AU weights), default 1 (AU 0.25)")
    st.add_argument("--components", type=_positive_int, metavar="K",
                    help="shape/texture: noise on the first K components (default all)")
    st.add_argument("--aus", metavar="LIST", help="AU study: comma-separated AU tokens (default the rig's bilateral)")
    st.add_argument("--expression", metavar="SPEC", help="AU study: base expression (default neutral)")
    st.add_argument("--size", type=int, default=256, help="image size in pixels (default 256)")
    st.add_argument("--limit", type=_positive_int, metavar="N", help="render only the first N trials' images")
    st.add_argument("--no-render", action="store_true", help="write the stimulus table only")
    st.add_argument("--force", action="store_true", help="replace an existing study of that name")
    dy = st.add_argument_group("dynamic studies (AU time curves on a rig, rendered as clips)")
    dy.add_argument("--dynamic", action="store_true", help="random AU time curves around --base (a rig) per trial")
    dy.add_argument("--curves", choices=DYNAMIC_KINDS,
                    help="pulses (default: random AUs, peaks and onset / apex / offset times per clip) or bins "
                         "(white noise per time bin, --sigma)")
    dy.add_argument("--duration", type=float, metavar="S", help="clip length in seconds (default 1)")
    dy.add_argument("--fps", metavar="RATE", help="frame rate, exact (12, 30000/1001; default 12)")
    dy.add_argument("--bins", type=int, metavar="N", help="time bins of the classification image (default 4)")
    dy.add_argument("--max-aus", type=int, metavar="K", help="pulses: at most K active AUs per clip (default 3)")
    dy.add_argument("--min-peak", type=float, metavar="W", help="pulses: smallest peak weight (default 0.25)")
    dy.add_argument("--spp", type=_positive_int, help="samples per pixel of the preview render (default 8)")
    dy.add_argument("--video", choices=("mp4", "png", "both"),
                    help="mp4 (default: H.264 per clip), png (a frame folder per clip) or both")
    si = actions.add_parser("simulate", help="answer a study with a simulated template observer (responses CSV)")
    si.add_argument("--project", required=True, help="project directory")
    si.add_argument("--stimuli", required=True, metavar="NAME", help="the study")
    si.add_argument("--template", required=True, metavar="L=W,...", help="template, e.g. shape_pc1=1,shape_pc3=-0.5")
    si.add_argument("--internal-noise", type=float, default=1.0,
                    help="internal noise SD in units of the template response's SD (default 1)")
    si.add_argument("--seed", type=int, default=0, metavar="S")
    si.add_argument("--out", required=True, metavar="FILE.csv")
    si.add_argument("--method", choices=METHODS,
                    help="dynamic studies: CI method of the printed recovery curve (default whitened)")
    an = actions.add_parser("analyse", aliases=["analyze"], help="classification image of a responses CSV")
    an.add_argument("--project", required=True, help="project directory")
    an.add_argument("--stimuli", required=True, metavar="NAME", help="the study")
    an.add_argument("--responses", required=True, metavar="FILE.csv",
                    help="trial,chosen (pairs: image file or plus/minus) or trial,response (single: a number)")
    an.add_argument("--method", choices=METHODS,
                    help="default difference; dynamic studies whitened (undoes the AU pulses' correlation)")
    an.add_argument("--size", type=int, default=256, help="face panel size in pixels (default 256)")
    an.add_argument("--scale", type=float, help="k of the CI face base +/- k CI (default: a typical noise length)")
    an.add_argument("--allow-missing", action="store_true", help="accept trials without a response")
    an.add_argument("--face-layer", metavar="NAME", help="also write faces/NAME/face.usdc of base + k CI")
    an.add_argument("--dynamic", action="store_true", help="insist on a dynamic study (found from the study anyway)")
    an.add_argument("--spp", type=_positive_int, help="dynamic: samples per pixel of the CI clip (default 8)")
    an.add_argument("--no-video", action="store_true", help="dynamic: no CI expression clip (tables and heat map)")
    x.set_defaults(func=cmd_revcorr)


# ============================================================================ parser


# ============================================================================ serve


def cmd_serve(args) -> int:
    """``facestim serve``: render requested stimuli over local HTTP (:mod:`pipeline.serve.server`)."""
    from pipeline.serve.server import make_server

    server = make_server(args.project, args.host, args.port, allow_remote=args.allow_remote)
    if args.basis:
        from pipeline.stages.basis import build_basis

        def progress(done, total, seconds):
            print(f"facestim serve: rig basis {done}/{total} rigs ({seconds:.0f} s)", file=sys.stderr, flush=True)

        try:
            server.engine.basis = build_basis(server.engine.project, args.basis, central=args.basis_central,
                                              progress=progress)
        except BaseException:
            server.server_close()
            raise
        log.info("rig basis of %d shape components ready (identity sliders)", args.basis)
    faces = server.engine.faces()
    if not faces:
        log.warning("%s has no faces/<name>/rig.usdc yet: every render request will fail until one is made "
                    "(facestim rig --face NAME)", args.project)
    if args.warm != "off" and faces:
        def prepared(warm_up):
            failed = f"; failed: {', '.join(warm_up.errors)} (see the log)" if warm_up.errors else ""
            print(f"facestim serve: {len(warm_up.seconds)} of {len(warm_up.faces)} faces' preview scenes prepared in "
                  f"{warm_up.finished - warm_up.started:.1f} s{failed}", flush=True)

        warming = server.engine.start_warm_up(faces, on_done=prepared)   # background: requests answered meanwhile
        if args.warm == "wait":
            warming.wait()
    note = "" if args.warm != "background" or not faces else " (preparing their preview scenes in the background)"
    print(f"facestim serve: {server.url}/ (explorer) and {server.url}/api/render; faces: {', '.join(faces) or 'none'}"
          f"{note}; Ctrl-C stops", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        print("facestim serve: stopped", file=sys.stderr)
    finally:
        server.server_close()
    return 0


def _add_serve_parser(sub) -> None:
    from pipeline.serve.server import DEFAULT_HOST, DEFAULT_PORT

    s = sub.add_parser("serve", help="render faces on request over local HTTP (experiments, the browser explorer)",
                       description="Serve renders of the project's rigs: POST /api/render with a JSON request "
                                   "(face, expression, gaze, view, quality, size, spp, seed) answers a PNG with "
                                   "its latency in X-FaceStim-Latency-Ms; / is a browser explorer with sliders. "
                                   "Loopback only unless --allow-remote.")
    s.add_argument("--project", required=True, help="project directory (its faces/<name>/rig.usdc)")
    s.add_argument("--host", default=DEFAULT_HOST, help=f"address to listen on (default {DEFAULT_HOST})")
    s.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0 picks a free one)")
    s.add_argument("--allow-remote", action="store_true",
                   help="allow a non-loopback --host (anyone who reaches it can render on this machine)")
    warm = s.add_mutually_exclusive_group()
    warm.add_argument("--no-warm", dest="warm", action="store_const", const="off", default="background",
                      help="do not prepare the faces' 256x256 preview scenes at start-up (by default they are "
                           "prepared in the background while requests are answered)")
    warm.add_argument("--warm", dest="warm", action="store_const", const="wait",
                      help="prepare the faces' 256x256 preview scenes before listening")
    s.add_argument("--basis", type=int, default=0, metavar="K",
                   help="build (or read from faces/_basis/) the rig basis of the first K shape components before "
                        "serving: identity sliders in the explorer (K + 1 rig runs, ~15-30 s each; 0: none)")
    s.add_argument("--basis-central", action="store_true",
                   help="central differences for the rig basis (2K + 1 rig runs)")
    s.set_defaults(func=cmd_serve)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


# ============================================================================ morph


def cmd_morph(args) -> int:
    """``facestim morph``: a morph file, or --from/--to, into renders/<name>/ (:mod:`pipeline.render.morph`)."""
    from pipeline.render import morph

    if args.continuum is not None:
        if args.spec is not None or args.source or args.target:
            raise InputError("give --continuum FACE alone (not with a morph file or --from/--to)")
        values = _numbers(args.strengths, tuple(range(2, 101)), "--strengths",
                          "2 to 100 comma-separated strengths such as -1,0,1,1.5")
        steps = morph.continuum_faces(_project(args), args.continuum, values, args.reference)
        for step in steps:
            print(f"{step.name}: strength {step.strength:g}, model distance from the {args.reference} mean "
                  f"{step.distance:.3f} SD (shape {step.shape_distance:.3f}, texture {step.texture_distance:.3f}), "
                  f"{step.seconds:.1f} s")
        outputs = ["mp4"] + ["gif"] * args.gif + ["png"] * (not args.no_png)
        spec = morph.continuum_morph(steps, max(1, (args.frames - 1) // (len(steps) - 1)), args.fps,
                                     args.out or f"{args.continuum}_continuum", outputs, (args.size, args.size),
                                     args.spp)
    elif args.spec is not None:
        if args.source or args.target:
            raise InputError("give a morph file or --from/--to, not both")
        spec = morph.load_morph(args.spec)
    else:
        if not (args.source and args.target):
            raise InputError("give a morph file, or both --from FACE and --to FACE")
        expression = tuple(args.expression.split(":", 1)) if args.expression else None
        if expression is not None and len(expression) != 2:
            raise InputError(f"--expression {args.expression!r} must be FROM:TO, e.g. neutral:happiness")
        outputs = ["mp4"] + ["gif"] * args.gif + ["png"] * (not args.no_png)
        spec = morph.simple_morph(args.source, args.target, args.frames, args.fps, args.out, expression,
                                  args.easing, outputs, (args.size, args.size), args.spp, args.quality)
    report = morph.render_morph(spec, _project(args), force=args.force)
    print(report.summary())
    return 0


def _add_morph_parser(sub) -> None:
    m = sub.add_parser("morph", help="render a morph video (identity, expression, gaze, pose, camera key frames)",
                       description="Render a morph into <project>/renders/<name>/: an MP4 (H.264, exact frame "
                                   "rate), optionally a GIF and every frame as PNG, and manifest.csv with each "
                                   "frame's recipe. Give a morph file (TOML; format in pipeline/render/morph.py) "
                                   "or --from/--to for a plain identity morph.")
    m.add_argument("spec", nargs="?", help="morph file (.toml)")
    m.add_argument("--project", required=True, help="project directory (its faces/<name>/rig.usdc)")
    m.add_argument("--from", dest="source", metavar="FACE", help="first face (faces/FACE/rig.usdc)")
    m.add_argument("--to", dest="target", metavar="FACE", help="last face")
    m.add_argument("--frames", type=_positive_int, default=60, help="number of frames (default 60)")
    m.add_argument("--fps", default="30", help="frame rate, exact: 30, 29.97 or 30000/1001 (default 30)")
    m.add_argument("--expression", metavar="FROM:TO", help="also morph the expression, e.g. neutral:happiness")
    m.add_argument("--easing", default="smoothstep", help="easing (pipeline.model.morph.EASINGS; default smoothstep)")
    m.add_argument("--size", type=_positive_int, default=256,
                   help="frame width and height in pixels (even; default 256)")
    m.add_argument("--spp", type=_positive_int, default=16, help="samples per pixel (default 16)")
    m.add_argument("--quality", choices=("preview", "photoreal"), default="preview")
    m.add_argument("--gif", action="store_true", help="also write a GIF")
    m.add_argument("--no-png", action="store_true", help="do not write every frame as PNG (frames/)")
    m.add_argument("--out", metavar="NAME", help="output name: renders/NAME/ (default FROM_to_TO)")
    m.add_argument("--force", action="store_true", help="render again even when the recipe is unchanged")
    m.add_argument("--continuum", metavar="FACE",
                   help="identity-strength continuum of FACE: writes faces/FACE_s<s>/ (face and rig, one real rig "
                        "per step) for each --strengths value and renders a morph through them")
    m.add_argument("--strengths", default="-1,-0.5,0,0.5,1,1.5",
                   help="continuum strengths, written --strengths=-1,0,1 (-1 anti-face, 0 reference mean, 1 the "
                        "face, >1 caricature; equally "
                        "spaced = equal Mahalanobis steps; default -1,-0.5,0,0.5,1,1.5)")
    m.add_argument("--reference", choices=("all", "female", "male"), default="all",
                   help="continuum reference: the model mean (all) or a sex's average")
    m.set_defaults(func=cmd_morph)


def build_parser() -> argparse.ArgumentParser:
    stages = _stage_modules()
    parser = argparse.ArgumentParser(prog="facestim", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"facestim {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings only")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def with_build_options(p):
        p.add_argument("--force", action="store_true", help="rebuild even the layers that are up to date")
        for stage in stages.values():
            add_config_options(p, stage.Config, title=f"{stage.NAME} options")

    demo = sub.add_parser("demo", help="run the pipeline on the built-in CC0 default cohort",
                          description="Generate the default cohort (30 young Asian women, 30 men), scan "
                                      "it with the virtual range finder, build the morphable model "
                                      "(scan -> normalize -> resample -> pca), write its figures, rig the "
                                      "average female and male faces and render the demo design (2 faces x "
                                      "7 expressions x 3 gaze directions x 2 views) into renders/demo/.")
    demo.add_argument("--project", default=DEFAULT_PROJECT, help=f"project directory (default ./{DEFAULT_PROJECT})")
    demo.add_argument("--jobs", type=_positive_int, default=1, metavar="N",
                      help="render processes (default 1: Mitsuba's LLVM backend already uses every core)")
    demo.add_argument("--size", type=_positive_int, metavar="PX",
                      help="render the demo design at PX x PX pixels (default: the design's 512); below 256, "
                           "the model figures' face panels are PX (at least 32) instead of 256")
    demo.add_argument("--spp", type=_positive_int, help="samples per pixel of the demo renders (default: the design's 32)")
    _add_cohort_options(demo)
    with_build_options(demo)
    demo.set_defaults(func=cmd_demo)

    cohort = sub.add_parser("cohort", help="generate the default cohort as a folder of virtual scans",
                            description="Seeded virtual subjects from MakeHuman hm08 (CC0), scanned by "
                                        "the virtual range finder into a scans folder.")
    cohort.add_argument("--out", required=True, help="scans folder to write")
    _add_cohort_options(cohort)
    cohort.set_defaults(func=cmd_cohort)

    build = sub.add_parser("build", help="scan -> normalize -> resample -> pca over a folder of scans",
                           description="Build the morphable model of a folder of scans into a project. Layers "
                                       "whose inputs and options are unchanged are kept (\"up to date\").")
    build.add_argument("scans", help="scans folder")
    build.add_argument("--project", required=True, help="project directory")
    with_build_options(build)
    build.set_defaults(func=cmd_build)

    descriptions = {
        "scan": ("import a folder of scans into a project",
                 "Import each scan of a folder (PLY, OBJ + texture, XYZRGB, depth + colour images with "
                 "<id>.intrinsics.json), each beside a landmark file of the same stem (.pp, .json, .csv), "
                 "into <project>/subjects/<id>/scan.usdc."),
        "normalize": ("normalise pose and scale of imported scans (paper 4.2)",
                      "Write subjects/<id>/normalize.usda: scan.usdc plus the similarity transform that puts "
                      "the face in the normalised frame."),
        "resample": ("resample normalised scans into the shared 30-patch layout (paper 4.3)",
                     "Write subjects/<id>/resample.usdc: 5 x 6 patches x 60 x 50 = 90,000 points in the same "
                     "order for every face."),
        "pca": ("build the morphable model (shape and texture PCA, paper 4.4)",
                "Read every subjects/<id>/resample.usdc and write model.usdc: the mean face, shape components "
                "as UsdSkel blend shapes (weights in SD units) and texture components as primvars."),
    }
    for name, stage in stages.items():
        short, long = descriptions[name]
        p = sub.add_parser(name, help=short, description=long)
        if name == "scan":
            p.add_argument("scans", help="scans folder")
        p.add_argument("--project", required=True, help="project directory")
        _add_stage_options(p, stage, with_subjects=name != "pca")
        p.set_defaults(func=cmd_stage, subjects=None)

    from pipeline.stages import face, fit, rig

    t = sub.add_parser("fit", help="fit the generic expression model through a sample face (paper 5.1-5.2)",
                       description="Write fit.usdc: the generic expression model fitted through the sample face "
                                   "(landmark alignment, then non-rigid registration) and its correspondence "
                                   "with the 90,000-point layout, which every face of the model reuses. Not part "
                                   "of build; run it after resample (or pca).")
    t.add_argument("--project", required=True, help="project directory")
    t.add_argument("--subjects", help="comma-separated candidates for the default sample (default: all)")
    t.add_argument("--force", action="store_true", help="refit even when fit.usdc is up to date")
    add_config_options(t, fit.Config)
    t.set_defaults(func=cmd_fit)

    f = sub.add_parser("face", help="synthesise a face from the model (average, caricature, random, ...)",
                       description="Write faces/<NAME>/face.usdc, a face in the resampled layout made from "
                                   "model.usdc. Coefficients, radii and factors are in SD units.")
    f.add_argument("--project", required=True, help="project directory")
    f.add_argument("--name", required=True, help="name of the face (folder under faces/)")
    add_config_options(f, face.Config)
    f.set_defaults(func=cmd_face)

    r = sub.add_parser("rig", help="write the FACS rig of a face (faces/NAME/rig.usdc)",
                       description="Write faces/<NAME>/rig.usdc: the generic expression model's head fitted to "
                                   "the face (via fit.usdc), its AUs carried onto the identity as blend shapes, "
                                   "and the face's albedo baked into the head's UV map. NAME is a face made with "
                                   "`facestim face`, or a resampled subject id.")
    r.add_argument("--project", required=True, help="project directory")
    r.add_argument("--face", required=True, help="the face's name (faces/NAME/face.usdc) or a subject id")
    r.add_argument("--force", action="store_true", help="rewrite even when rig.usdc is up to date")
    add_config_options(r, rig.Config)
    r.set_defaults(func=cmd_rig)

    rd = sub.add_parser("render", help="render a design file into renders/<design>/ (images, manifest.csv)",
                        description="Render every image of a TOML design (identities x expressions x gaze x pose "
                                    "x view x lighting; format in pipeline/render/design.py) from the project's "
                                    "rigs into <project>/renders/<design>/: EXR and/or PNG per image, "
                                    "manifest.csv (PsychoPy conditions file), contact_sheet.png. Images whose "
                                    "recipe is unchanged are kept.")
    rd.add_argument("design", help="design file (.toml)")
    rd.add_argument("--project", required=True, help="project directory (its faces/<name>/rig.usdc)")
    rd.add_argument("--jobs", type=_positive_int, default=1, metavar="N",
                    help="local render processes (default 1: Mitsuba's LLVM backend already uses every core)")
    rd.add_argument("--scheduler", metavar="ADDR",
                    help="Dask distributed scheduler address (tcp://host:port) to render on instead; its "
                         "workers must see the project folder (pip install 'facestim[dask]')")
    rd.add_argument("--force", action="store_true", help="render every image again")
    rd.add_argument("--prune", action="store_true",
                    help="move files in renders/<design>/ that the design no longer makes into "
                         "renders/<design>/stale/ (without it they are kept and listed in a warning)")
    rd.set_defaults(func=cmd_render)

    g = sub.add_parser("figures", help="write PNG figures of the model (scree plot, components, averages)",
                       description="Render the model's figures (face panels with Mitsuba through the USD bridge).")
    g.add_argument("--project", required=True, help="project directory")
    g.add_argument("--out", required=True, help="folder for the PNG files")
    g.add_argument("--size", type=int, default=256, help="face panel size in pixels (default 256)")
    g.set_defaults(func=cmd_figures)

    _add_expression_parser(sub)
    _add_gaze_parser(sub)
    _add_revcorr_parser(sub)
    _add_standardise_parser(sub)
    _add_morph_parser(sub)
    _add_serve_parser(sub)
    return parser


# ============================================================================ regions, standardise, swap


def _part_of(args) -> str:
    return "shape" if args.shape else "texture" if args.texture else "both"


def _print_standardised(results, rig_them: bool, args) -> None:
    from pipeline.stages import rig

    for r in results:
        print(f"{r.path}: {r.description}; {r.exact} samples exactly the standard's, {r.changed} changed, "
              f"border slope {r.border_slope:.2f} (p99; a wider --blend lowers it); as coefficients it would lose "
              f"{r.shape_rms_mm:.3f} mm RMS (shape), {r.texture_rms:.4f} (texture)")
        if rig_them:
            report = rig.run(_project(args), r.name, rig.Config(), force=True)
            for layer in report.details:
                print(f"{layer}: rigged")


def cmd_standardise(args) -> int:
    """``facestim standardise``: faces sharing regions of a standard (:mod:`pipeline.stages.standardise`)."""
    from pipeline.stages import standardise

    results = standardise.standardise(_project(args), args.faces, args.standard, args.regions, part=_part_of(args),
                                      blend_mm=args.blend, prefix=args.out_prefix)
    _print_standardised(results, args.rig, args)
    return 0


def cmd_swap(args) -> int:
    """``facestim swap``: the donor's regions in the host's face, or a whole swap set (--faces)."""
    from pipeline.atomic import atomic_write_bytes
    from pipeline.stages import standardise

    if args.faces:
        if args.donor or args.host or args.name:
            raise InputError("give either --faces (a swap set) or --donor, --host and --name")
        results = standardise.swap_set(_project(args), args.faces, args.regions, part=_part_of(args),
                                       blend_mm=args.blend)
    elif args.donor and args.host and args.name:
        if args.design:
            raise InputError("--design goes with --faces (a swap set)")
        results = [standardise.swap(_project(args), args.donor, args.host, args.regions, args.name,
                                    part=_part_of(args), blend_mm=args.blend)]
    else:
        raise InputError("swap needs --donor, --host and --name, or --faces A,B,... for a swap set")
    _print_standardised(results, args.rig, args)
    if args.design:
        from pathlib import Path

        originals = list(dict.fromkeys(r.source for r in results))
        text = standardise.design_toml(Path(args.design).stem, originals + [r.name for r in results])
        print(f"wrote {atomic_write_bytes(args.design, text.encode())} (rig every face before rendering it)")
    return 0


def cmd_regions(args) -> int:
    """``facestim regions``: the region masks of the model's layout (counts; optional figure)."""
    from pipeline.model import regions as R
    from pipeline.stages.face import load_model

    model = load_model(_project(args).root)
    region_set = R.model_regions(model)
    for name in R.PRIORITY:
        print(f"{name}: {int(region_set.hard[name].sum())} samples")
    print(f"(none): {int((region_set.label_image() < 0).sum())} samples")
    if args.figure:
        from pipeline.render.region_figure import write_region_figure

        print(f"wrote {write_region_figure(model, args.figure)}")
    return 0


def _add_standardise_parser(sub) -> None:
    from pipeline.model import regions as R

    names = ", ".join(R.REGION_NAMES)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--project", required=True, help="project directory")
    common.add_argument("--regions", required=True, help=f"comma-separated regions: {names}")
    part = common.add_mutually_exclusive_group()
    part.add_argument("--shape", action="store_true", help="take only the shape of the regions")
    part.add_argument("--texture", action="store_true", help="take only the texture (colours) of the regions")
    part.add_argument("--both", action="store_true", help="take shape and texture (the default)")
    common.add_argument("--blend", type=float, default=R.DEFAULT_BLEND_MM, metavar="MM",
                        help=f"width of the smooth border band in mm (default {R.DEFAULT_BLEND_MM:g}; 0 = hard cut)")
    common.add_argument("--rig", action="store_true", help="also write each output's rig.usdc (facestim rig defaults)")
    s = sub.add_parser("standardise", parents=[common], help="make faces share regions of a standard face",
                       description="Write faces/<PREFIX><FACE>/face.usdc for each face: the chosen regions of the "
                                   "standard (shape, texture or both), the rest the face's own, blended smoothly "
                                   "over --blend mm. Faces and the standard: 'average' (the model mean), a face "
                                   "under faces/, or a training subject id.")
    s.add_argument("--faces", required=True, help="comma-separated face names")
    s.add_argument("--standard", default="average", help="the standard face (default: average)")
    s.add_argument("--out-prefix", default="std_", help="output names are PREFIX + face name (default std_)")
    s.set_defaults(func=cmd_standardise)
    w = sub.add_parser("swap", parents=[common], help="put the regions of one face into another",
                       description="Write faces/<NAME>/face.usdc: the host face with the donor's regions "
                                   "(e.g. --regions eyes: the eyes of the donor in the face of the host); with "
                                   "--faces, every ordered pair of the faces (a feature-swap design).")
    w.add_argument("--donor", help="the face whose regions are taken")
    w.add_argument("--host", help="the face that receives them")
    w.add_argument("--name", help="name of the new face (folder under faces/)")
    w.add_argument("--faces", help="instead: a swap set, every face with the regions of every other "
                                   "(faces/HOST-REGIONS-of-DONOR)")
    w.add_argument("--design", metavar="TOML", help="with --faces: also write a starter design file that renders "
                                                    "the originals and the swaps")
    w.set_defaults(func=cmd_swap)
    g = sub.add_parser("regions", help="list the facial regions of the model's layout (optionally draw them)",
                       description="Print the sample count of each region (pipeline/model/regions.py) on the "
                                   "model's mean face; --figure writes a PNG of the regions and a blend band.")
    g.add_argument("--project", required=True, help="project directory")
    g.add_argument("--figure", metavar="PNG", help="write the region figure here")
    g.set_defaults(func=cmd_regions)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO,
                        format="facestim: %(levelname)s: %(message)s", stream=sys.stderr)
    try:
        return args.func(args)
    except FaceStimError as exc:
        print(f"facestim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("facestim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
