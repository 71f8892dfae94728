"""Run every benchmark and print one table (stage, figure, value, target).

    .venv/bin/python benchmarks/run.py            # the figures quoted in the issue notes (~5 min here)
    .venv/bin/python benchmarks/run.py --quick    # small sizes, to check that everything runs
    .venv/bin/python benchmarks/run.py --only build,pca

Each benchmark module (``bench_*.py``) measures its figures in ``rows(argv)``; their own options
are documented in each module (run it alone with ``--help``).
"""

from __future__ import annotations

import argparse
import importlib
import time

from _table import Row, print_table

#: Benchmark name -> (module, arguments for the full run, arguments for --quick).
BENCHMARKS: dict[str, tuple[str, list[str], list[str]]] = {
    "cohort": ("bench_cohort", [], ["--count", "2"]),
    "rangefinder": ("bench_rangefinder", [], ["--repeat", "1"]),
    "resample": ("bench_resample", [], ["--n", "2"]),
    "clouds": ("bench_clouds", [], ["--n", "2", "--poses", "15"]),
    "outline": ("bench_outline", [], ["--n", "2", "--seeds", "0", "--methods", "group"]),
    "landmarks": ("bench_landmarks", ["--n", "10", "--seeds", "0", "1"],
                  ["--n", "3", "--seeds", "0", "--p", "0.5", "--noise-rms", "2", "--noise-seeds", "2", "--no-own"]),
    "pca": ("bench_pca", [], ["--repeat", "1", "--components", "5"]),
    "scale": ("bench_scale", [], ["--count", "4"]),
    "real_head": ("bench_real_head", [], ["--count", "4"]),
    "build": ("bench_build", [], ["--count", "4"]),
    "rig": ("bench_rig", [], ["--vertices", "2000", "--frames", "10", "--repeat", "1"]),
    "bake": ("bench_bake", [], ["--sizes", "256", "--repeat", "1"]),
    "fit": ("bench_fit", [], ["--count", "4", "--samples", "1", "--no-known"]),
    "ict_expressions": ("bench_ict_expressions", [], ["--n", "3", "--rigs", "1"]),
    "gaze": ("bench_gaze", [], ["--repeat", "200", "--seconds", "2", "--fixations", "5"]),
    "render": ("bench_render", [], ["--size", "64", "--spp", "4", "--batch", "3", "--repeat", "1"]),
    "serve": ("bench_serve", [], ["--size", "64", "--spp", "2", "--requests", "3", "--no-photoreal"]),
    "demo": ("bench_demo", [], ["--women", "3", "--men", "3", "--no-rerun"]),
    "revcorr": ("bench_revcorr", [], ["--dims", "16", "--noise", "1", "--seeds", "2", "--renders", "2", "--size", "64"]),
    "regions": ("bench_regions", [], []),
    "morph": ("bench_morph", [], ["--frames", "6", "--size", "32", "--spp", "2"]),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (checks that every benchmark runs)")
    parser.add_argument("--only", help=f"comma-separated benchmarks (default all: {', '.join(BENCHMARKS)})")
    args = parser.parse_args()
    names = [n.strip() for n in args.only.split(",")] if args.only else list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        parser.error(f"unknown benchmark {unknown[0]!r} (benchmarks: {', '.join(BENCHMARKS)})")
    rows: list[Row] = []
    for name in names:
        module, full, quick = BENCHMARKS[name]
        start = time.perf_counter()
        rows += importlib.import_module(module).rows(quick if args.quick else full)
        rows.append(Row(name, "benchmark wall time", f"{time.perf_counter() - start:.0f} s"))
    print_table(rows, title="facestim benchmarks" + (" (--quick: small sizes, not the quoted figures)"
                                                      if args.quick else ""))


if __name__ == "__main__":
    main()
