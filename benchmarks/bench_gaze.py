"""Time the gaze maths (pipeline.model.gaze) and the eye model (pipeline.model.eye); prints a table
(not a test).

    python benchmarks/bench_gaze.py [--repeat 2000] [--seconds 10] [--fps 60] [--fixations 25]

Figures: one frame, both eyes' rotations + lid weights (:func:`gaze`, median of ``--repeat`` calls
over seeded random targets 20 cm - 100 m away); one eye alone (:func:`eye_rotation`); a fixation
sequence of ``--fixations`` seeded targets over ``--seconds`` at ``--fps`` (:func:`fixation_sequence`,
vectorised over frames: the whole call, and per frame); the worst miss of the visual axis over those
targets (issue 9 validity: <= 0.1 mm); and, for the eye model, :func:`eye_meshes` (64 segments) and a
512^2 :func:`procedural_iris`. Target (issue 9): well under 1 ms per frame, so gaze can be driven in
real time.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from _table import Row, print_table  # also makes the repository root importable

from pipeline.model.eye import eye_meshes, procedural_iris
from pipeline.model.gaze import (GazeRules, eye_rotation, fixation_sequence, gaze, quat_rotate, target_from_angles,
                                 visual_axis)

TITLE = "bench_gaze: eye rotations, lids and fixation sequences per frame; eye meshes and iris texture"
TARGET_MS = 1.0
#: Rotation centres of a typical adult (IPD 63 mm), head frame, mm.
CENTRES = {"L": np.array([31.5, 32.0, -12.0]), "R": np.array([-31.5, 32.0, -12.0])}


def _targets(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [target_from_angles(a, e, d, CENTRES) for a, e, d in
            zip(rng.uniform(-30, 30, n), rng.uniform(-40, 28, n), 10 ** rng.uniform(np.log10(200), 5, n))]


def _median_call(fn, args_list, repeat: int) -> float:
    """Median seconds of ``fn(*args)`` over ``repeat`` calls cycling through ``args_list``."""
    times = []
    for i in range(repeat):
        args = args_list[i % len(args_list)]
        t = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def rows(argv: list[str] | None = None) -> list[Row]:
    """The gaze figures for the options in ``argv`` (default: the command line)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=2000, help="single-frame calls timed")
    parser.add_argument("--seconds", type=float, default=10.0, help="fixation sequence length, s")
    parser.add_argument("--fps", type=int, default=60)
    parser.add_argument("--fixations", type=int, default=25, help="fixations in the sequence (one saccade each)")
    args = parser.parse_args(argv)
    rules = GazeRules()
    targets = _targets(200)
    out = [Row("gaze", "data: seeded random targets (20 cm - 100 m, +-30 deg az, -40..+28 deg el), IPD 63 mm",
               f"{len(targets)} targets")]

    frame = _median_call(lambda t: gaze(CENTRES, t, rules), [(t,) for t in targets], args.repeat)
    out.append(Row("gaze", "one frame: both eyes' rotations + lid weights (gaze)", f"{frame * 1e3:.3f} ms",
                   f"<< {TARGET_MS:g} ms"))
    one = _median_call(lambda t: eye_rotation(CENTRES["L"], t, "L", rules), [(t,) for t in targets], args.repeat)
    out.append(Row("gaze", "one eye (eye_rotation)", f"{one * 1e3:.3f} ms"))

    worst = 0.0
    for t in targets:
        g = gaze(CENTRES, t, rules)
        for side in ("L", "R"):
            axis = quat_rotate(g.rotations[side].quaternion, visual_axis(side, rules))
            offset = t - CENTRES[side]
            worst = max(worst, float(np.linalg.norm(offset - (offset @ axis) * axis)))
    out.append(Row("gaze", "visual axis to target, worst of the targets x 2 eyes", f"{worst:.1e} mm", "<= 0.1 mm"))

    step = args.seconds / args.fixations
    fixations = [(i * step, t) for i, t in enumerate(_targets(args.fixations, seed=1))]
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        samples = fixation_sequence(fixations, args.fps, rules, CENTRES, duration=args.seconds)
        runs.append(time.perf_counter() - t0)
    seq = statistics.median(runs)
    n = len(samples.times)
    out.append(Row("gaze", f"fixation sequence: {args.seconds:g} s at {args.fps} Hz, {args.fixations} fixations "
                           f"({n} frames, {int(samples.saccade.sum())} in saccades)", f"{seq * 1e3:.2f} ms"))
    out.append(Row("gaze", "fixation sequence per frame (both eyes + lids)", f"{seq / n * 1e3:.4f} ms",
                   f"<< {TARGET_MS:g} ms"))

    t0 = time.perf_counter()
    meshes = eye_meshes(segments=64)
    out.append(Row("eye", "eye_meshes, 64 segments (" + ", ".join(f"{k} {len(m.faces)}" for k, m in meshes.items())
                   + " triangles)", f"{(time.perf_counter() - t0) * 1e3:.1f} ms"))
    t0 = time.perf_counter()
    procedural_iris(512, "brown", seed=0)
    out.append(Row("eye", "procedural_iris 512 x 512", f"{(time.perf_counter() - t0) * 1e3:.0f} ms"))
    return out


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
