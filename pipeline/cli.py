"""Command line: ``facestim demo | cohort | scan``. Thin: parses, calls library functions, maps
errors to exit codes (2: bad input or data, with one line naming the file and the problem)."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from pipeline import __version__
from pipeline.errors import FaceStimError

log = logging.getLogger("facestim")

DEFAULT_PROJECT = "facestim-demo"
#: Head-pose limit for the cohort's virtual scans. The range finder's own default is +-20 deg;
#: at 20 deg of yaw a frontal scanner loses enough of the far cheek that 2 of the 60 default
#: subjects exceed the resample stage's 5 % fill limit, so the cohort is scanned within +-15 deg.
COHORT_POSE_DEG = 15.0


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


def _cohort_config(args):
    from pipeline.model.cohort import CohortConfig

    ethnicity = []
    for part in args.ethnicity.split(","):
        name, _, share = part.partition("=")
        try:
            ethnicity.append((name.strip(), float(share or 1.0)))
        except ValueError:
            raise FaceStimError(f"--ethnicity: share {share!r} of {name!r} is not a number") from None
    low, _, high = args.age.partition("-")
    try:
        age = (float(low), float(high or low))
    except ValueError:
        raise FaceStimError(f"--age: {args.age!r} is not a range like 20-29") from None
    return CohortConfig(groups=(("female", args.women), ("male", args.men)), ethnicity=tuple(ethnicity),
                        age_years=age, detail_sd=args.detail_sd, seed=args.seed)


def _finder_config(args):
    from pipeline.geometry.rangefinder import RangeFinderConfig

    return RangeFinderConfig(distance_mm=args.distance_mm, width=args.width, height=args.height,
                             noise_mm=args.noise_mm, pose_deg=args.pose_deg, holes=args.holes)


def cmd_cohort(args) -> int:
    from pipeline.assets.default_cohort import write_cohort

    config, finder = _cohort_config(args), _finder_config(args)
    with progress_bar("cohort + virtual scans", config.count, args.quiet) as advance:
        written = write_cohort(args.out, config, finder, cache=args.cache, progress=advance)
    log.info("wrote %d virtual scans to %s", len(written), args.out)
    return 0


def cmd_scan(args) -> int:
    from pipeline.io.scans_folder import find_scans
    from pipeline.stages import scan

    entries = find_scans(args.scans)
    with progress_bar("scan", len(entries), args.quiet) as advance:
        written = scan.run_folder(args.scans, args.project, scan.Config(units=args.units), progress=advance)
    log.info("imported %d scans into %s", len(written), Path(args.project) / "subjects")
    return 0


def _subject_dirs(project: Path, subjects: str | None, layer: str) -> list[Path]:
    """The project's subject folders holding ``layer`` (all, or the comma-separated ids given)."""
    root = project / "subjects"
    if subjects:
        dirs = [root / s.strip() for s in subjects.split(",") if s.strip()]
        for d in dirs:
            if not (d / layer).is_file():
                raise FaceStimError(f"no {layer} (run the previous stage first)", d / layer)
        return dirs
    dirs = sorted(d for d in root.glob("*") if (d / layer).is_file()) if root.is_dir() else []
    if not dirs:
        raise FaceStimError(f"no subjects with {layer}", root)
    return dirs


def cmd_normalize(args) -> int:
    from pipeline.stages import normalize

    config = normalize.Config(method=args.method)
    dirs = _subject_dirs(Path(args.project), args.subjects, normalize.SCAN_LAYER)
    with progress_bar("normalize", len(dirs), args.quiet) as advance:
        for d in dirs:
            normalize.run(d, config)
            advance(d.name)
    return 0


def cmd_resample(args) -> int:
    from dataclasses import replace

    from pipeline.stages import resample

    project = Path(args.project)
    # the group reference comes from every normalised subject, so a subset resamples consistently
    everyone = _subject_dirs(project, None, "normalize.usda")
    dirs = _subject_dirs(project, args.subjects, "normalize.usda")
    config = replace(resample.Config(max_filled_fraction=args.max_filled / 100.0),
                     reference=resample.group_reference(everyone))
    with progress_bar("resample", len(dirs), args.quiet) as advance:
        resample.run_group(dirs, config, progress=advance)
    return 0


def print_build_summary(report, quiet: bool) -> None:
    """The summary table at the end of a build (stdout)."""
    from rich.console import Console
    from rich.table import Table

    if quiet:
        return
    table = Table(title=f"facestim build: {report.project}")
    table.add_column("stage")
    table.add_column("seconds", justify="right")
    table.add_column("per subject", justify="right")
    n = max(len(report.subjects), 1)
    for stage, seconds in report.seconds.items():
        table.add_row(stage, f"{seconds:.2f}", "" if stage == "pca" else f"{seconds / n:.3f}")
    table.add_row("total", f"{sum(report.seconds.values()):.2f}", "")
    Console().print(table)
    filled = [v["filled_percent"] for v in report.subjects.values()]
    sexes = [v["sex"] for v in report.subjects.values()]
    m = report.model
    Console().print(f"{len(filled)} subjects ({sexes.count('female')} female, {sexes.count('male')} male); "
                    f"filled points {min(filled):.2f}-{max(filled):.2f} % (mean {sum(filled) / len(filled):.2f} %); "
                    f"model: {m['shape_components']} shape components ({100 * m['shape_variance']:.1f} % of the "
                    f"variance), {m['texture_components']} texture components ({100 * m['texture_variance']:.1f} %)")


def cmd_build(args) -> int:
    from pipeline.build import build_project
    from pipeline.io.scans_folder import find_scans
    from pipeline.stages import pca, resample, scan

    n = len(find_scans(args.scans))
    with progress_bar("build", 3 * n + 1, args.quiet) as advance:
        report = build_project(args.scans, args.project, scan.Config(units=getattr(args, "units", None)),
                               resample_config=resample.Config(), pca_config=pca.Config(variance=args.variance),
                               progress=lambda stage, item: advance(f"{stage} {item}"))
    print_build_summary(report, args.quiet)
    return 0


def cmd_demo(args) -> int:
    project = Path(args.project)
    args.out = project / "scans"
    start = time.perf_counter()
    cmd_cohort(args)
    args.scans, args.units, args.variance = args.out, None, 0.98
    cmd_build(args)
    from pipeline.stages.figures import write_figures

    written = write_figures(project, project / "figures")
    log.info("wrote %d figures to %s", len(written), project / "figures")
    log.info("demo finished in %.1f s: project %s", time.perf_counter() - start, project)
    return 0


def _add_cohort_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("cohort")
    g.add_argument("--women", type=int, default=30, help="number of female subjects (default 30)")
    g.add_argument("--men", type=int, default=30, help="number of male subjects (default 30)")
    g.add_argument("--ethnicity", default="asian=1", help="ethnicity mix, e.g. asian=0.5,caucasian=0.5 "
                   "(african, asian, caucasian; default asian=1)")
    g.add_argument("--age", default="20-29", help="age range in years (default 20-29)")
    g.add_argument("--detail-sd", type=float, default=0.3, help="SD of face-detail modifiers (default 0.3)")
    g.add_argument("--seed", type=int, default=0, help="cohort seed (default 0)")
    g.add_argument("--cache", help="folder of the cached CC0 data wheel (default $FACESTIM_CACHE or ~/.cache/facestim)")
    f = p.add_argument_group("virtual range finder")
    f.add_argument("--distance-mm", type=float, default=1000.0, help="sensor distance (default 1000)")
    f.add_argument("--width", type=int, default=640, help="sensor width in pixels (default 640)")
    f.add_argument("--height", type=int, default=480, help="sensor height in pixels (default 480)")
    f.add_argument("--noise-mm", type=float, default=0.2, help="range noise SD (default 0.2)")
    f.add_argument("--pose-deg", type=float, default=COHORT_POSE_DEG,
                   help=f"random yaw/pitch/roll limit (default {COHORT_POSE_DEG:g}; see README)")
    f.add_argument("--holes", type=int, default=0, help="random holes per scan (default 0)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="facestim", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"facestim {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings only")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser("demo", help="run the pipeline on the built-in CC0 default cohort",
                          description="Generate the default cohort (30 young Asian women, 30 men), scan "
                                      "it with the virtual range finder, build the morphable model "
                                      "(scan -> normalize -> resample -> pca) and write its figures.")
    demo.add_argument("--project", default=DEFAULT_PROJECT, help=f"project directory (default ./{DEFAULT_PROJECT})")
    _add_cohort_options(demo)
    demo.set_defaults(func=cmd_demo)

    cohort = sub.add_parser("cohort", help="generate the default cohort as a folder of virtual scans",
                            description="Seeded virtual subjects from MakeHuman hm08 (CC0), scanned by "
                                        "the virtual range finder into a scans folder.")
    cohort.add_argument("--out", required=True, help="scans folder to write")
    _add_cohort_options(cohort)
    cohort.set_defaults(func=cmd_cohort)

    scan = sub.add_parser("scan", help="import a folder of scans into a project",
                          description="Import each scan of a folder (PLY, OBJ + texture, XYZRGB, depth + "
                                      "colour images with <id>.intrinsics.json), each beside a landmark "
                                      "file of the same stem (.pp, .json, .csv), into "
                                      "<project>/subjects/<id>/scan.usdc.")
    scan.add_argument("scans", help="scans folder")
    scan.add_argument("--project", required=True, help="project directory")
    scan.add_argument("--units", choices=["mm", "cm", "dm", "m", "in"],
                      help="units of files that do not declare them (default: unknown, resolved by normalisation)")
    scan.set_defaults(func=cmd_scan)
    norm = sub.add_parser("normalize", help="normalise pose and scale of imported scans (paper 4.2)",
                          description="Write subjects/<id>/normalize.usda: scan.usdc plus the similarity "
                                      "transform that puts the face in the normalised frame.")
    norm.add_argument("--project", required=True, help="project directory")
    norm.add_argument("--subjects", help="comma-separated subject ids (default: all)")
    norm.add_argument("--method", choices=["paper", "rigid"], default="paper",
                      help="paper: scale the mouth width to the generic model's; rigid: keep metric size")
    norm.set_defaults(func=cmd_normalize)
    res = sub.add_parser("resample", help="resample normalised scans into the shared 30-patch layout (paper 4.3)",
                         description="Write subjects/<id>/resample.usdc: 5 x 6 patches x 60 x 50 = 90,000 points "
                                     "in the same order for every face.")
    res.add_argument("--project", required=True, help="project directory")
    res.add_argument("--subjects", help="comma-separated subject ids (default: all)")
    res.add_argument("--max-filled", type=float, default=5.0,
                     help="fail when more than this percentage of points must be filled (default 5)")
    res.set_defaults(func=cmd_resample)
    build = sub.add_parser("build", help="scan -> normalize -> resample -> pca over a folder of scans",
                           description="Build the morphable model of a folder of scans into a project.")
    build.add_argument("scans", help="scans folder")
    build.add_argument("--project", required=True, help="project directory")
    build.add_argument("--units", choices=["mm", "cm", "dm", "m", "in"],
                       help="units of scan files that do not declare them")
    build.add_argument("--variance", type=float, default=0.98, help="share of variance the model keeps (0.98)")
    build.set_defaults(func=cmd_build)
    _add_model_commands(sub)  # pca, face, figures: the block at the end of this file
    return parser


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


# ============================================================================ model commands
# facestim pca | face | figures (morphable model, synthesised faces, figures). Thin: parse, call
# pipeline.stages.pca / face / figures, report.


def cmd_pca(args) -> int:
    from pipeline.stages import pca

    config = pca.Config(variance=args.variance, components=args.components,
                        texture_variance=args.texture_variance, texture_components=args.texture_components)
    model = pca.build_model(args.project, config)
    path = pca.write_model_layer(Path(args.project) / pca.LAYER_NAME, model)
    log.info("wrote %s: %d faces, %d shape / %d texture components (%.1f%% / %.1f%% of the variance)", path,
             model.n_subjects, model.shape.n_components, model.texture.n_components,
             100 * model.shape.explained_variance_ratio.sum(), 100 * model.texture.explained_variance_ratio.sum())
    return 0


#: The option of each `facestim face` mode and the extra options it accepts.
_FACE_MODES = {"average": ("sex", "subjects"), "caricature": ("of", "relative_to"), "random": ("radius", "seed"),
               "coefficients": (), "attribute": ("source",), "project_scan": ()}
_FACE_EXTRAS = {"sex": "--sex", "subjects": "--subjects", "of": "--of", "relative_to": "--relative-to",
                "radius": "--radius", "seed": "--seed", "source": "--from"}


def cmd_face(args) -> int:
    from pipeline.stages import face

    mode = next(m for m in _FACE_MODES if getattr(args, m) not in (None, False))
    for extra, flag in _FACE_EXTRAS.items():
        if getattr(args, extra) is not None and extra not in _FACE_MODES[mode]:
            raise FaceStimError(f"{flag} does not apply to --{mode.replace('_', '-')}")
    if mode == "average":
        subjects = [s.strip() for s in args.subjects.split(",") if s.strip()] if args.subjects else None
        result = face.average(args.project, args.name, sex=args.sex, subjects=subjects)
    elif mode == "caricature":
        result = face.caricature(args.project, args.name, args.caricature, args.of, args.relative_to or "all")
    elif mode == "random":
        if args.radius is None:
            raise FaceStimError("--random needs --radius R (Mahalanobis distance in SD units)")
        result = face.random_face(args.project, args.name, args.radius, 0 if args.seed is None else args.seed)
    elif mode == "coefficients":
        result = face.from_coefficients(args.project, args.name, **face.parse_coefficients(args.coefficients))
    elif mode == "attribute":
        result = face.attribute(args.project, args.name, *face.parse_attribute(args.attribute), args.source)
    else:
        result = face.project_scan(args.project, args.name, args.project_scan)
        print(f"{args.project_scan}: reconstruction error {result.shape_rms_mm:.4f} mm RMS (shape), "
              f"{result.texture_rms:.5f} RMS linear RGB (texture)")
    log.info("wrote %s: %s", result.path, result.description)
    return 0


def cmd_figures(args) -> int:
    from pipeline.stages.figures import write_figures

    written = write_figures(args.project, args.out, size=args.size)
    log.info("wrote %d figures to %s: %s", len(written), args.out, ", ".join(p.name for p in written))
    return 0


def _add_model_commands(sub) -> None:
    p = sub.add_parser("pca", help="build the morphable model (shape and texture PCA, paper 4.4)",
                       description="Read every subjects/<id>/resample.usdc and write model.usdc: the mean face, "
                                   "shape components as UsdSkel blend shapes (weights in SD units) and texture "
                                   "components as primvars.")
    p.add_argument("--project", required=True, help="project directory")
    keep = p.add_mutually_exclusive_group()
    keep.add_argument("--variance", type=float, default=0.98, help="share of variance to keep (default 0.98)")
    keep.add_argument("--components", type=int, help="keep this many components instead")
    tex = p.add_mutually_exclusive_group()
    tex.add_argument("--texture-variance", type=float, help="texture share, when it should differ from shape's")
    tex.add_argument("--texture-components", type=int, help="texture component count, when it should differ")
    p.set_defaults(func=cmd_pca)

    f = sub.add_parser("face", help="synthesise a face from the model (average, caricature, random, ...)",
                       description="Write faces/<NAME>/face.usdc, a face in the resampled layout made from "
                                   "model.usdc. Coefficients, radii and factors are in SD units.")
    f.add_argument("--project", required=True, help="project directory")
    f.add_argument("--name", required=True, help="name of the face (folder under faces/)")
    mode = f.add_mutually_exclusive_group(required=True)
    mode.add_argument("--average", action="store_true", help="average of the training subjects (--sex, --subjects)")
    mode.add_argument("--caricature", type=float, metavar="FACTOR",
                      help="scale a face's deviation from a mean (1.5 caricature, 0.5 anti-caricature; --of)")
    mode.add_argument("--random", action="store_true", help="random face at --radius R from --seed S")
    mode.add_argument("--coefficients", metavar="SPEC", help='"shape=0.5,-1.2;texture=0.3" (SD units)')
    mode.add_argument("--attribute", metavar="A=V", help="move a face (--from) along a regression direction: "
                                                         "age=+10 (change), age=35 or sex=1 / sex=male (target)")
    mode.add_argument("--project-scan", metavar="LAYER", help="project a resample.usdc into the model and write "
                                                              "its reconstruction; prints the error")
    f.add_argument("--sex", choices=["female", "male"], help="--average: only this sex")
    f.add_argument("--subjects", help="--average: comma-separated subject ids")
    f.add_argument("--of", help="--caricature: subject id or face layer path")
    f.add_argument("--relative-to", choices=["all", "female", "male"], help="--caricature: reference mean "
                                                                             "(default all)")
    f.add_argument("--radius", type=float, help="--random: Mahalanobis radius (typical faces: about sqrt(k))")
    f.add_argument("--seed", type=int, help="--random: seed (default 0)")
    f.add_argument("--from", dest="source", help="--attribute: subject id or face layer path")
    f.set_defaults(func=cmd_face)

    g = sub.add_parser("figures", help="write PNG figures of the model (scree plot, components, averages)",
                       description="Render the model's figures with the built-in software rasteriser.")
    g.add_argument("--project", required=True, help="project directory")
    g.add_argument("--out", required=True, help="folder for the PNG files")
    g.add_argument("--size", type=int, default=256, help="face panel size in pixels (default 256)")
    g.set_defaults(func=cmd_figures)


if __name__ == "__main__":
    sys.exit(main())
