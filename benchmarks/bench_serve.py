"""Time ``facestim serve`` round trips (issue 11 item 4), asked through
:class:`pipeline.serve.client.FaceStimClient` over real loopback HTTP.

    python benchmarks/bench_serve.py [--project DIR] [--size 256] [--spp 4 8 16] [--requests 12]

The project's ``faces/`` are copied into a temporary project (a face is added to the copy
during the run; the given project is only read): ``--project``, else the first demo project
present of :data:`DEMOS` (rigs with eyes: ~90k-vertex average heads, 1024² albedo), else two
small rigs from the generic model (tests/stimulus_rigs.py; quoted figures need a demo rig).
Figures, preview quality at ``--size``², in this order:

* **start-up, as ``facestim serve`` starts** (a fresh process, the CLI; default start-up: the
  faces are prepared in a background thread): process start to the server's ready line; the
  first request of a face sent as soon as it is ready (it waits for that face's preparation);
  the warm-up's end (process start to ``/api/health`` saying done; the warm-up's own time); the
  first request of the second face after the warm-up; the first request of a face **not
  preloaded** (a rig folder copied into ``faces/`` after the warm-up: its stage composed and
  swapped into the existing scene; its head made 2 % taller, so it is a face no kernel has been
  compiled for) and its second request;
* the same with ``--no-warm`` (the cold path: the first request builds the scene), and with
  ``--before DIR`` the default start-up of another checkout (before / after in one run);
* a warm scene in this process, a new request each time (expression, gaze and view all change:
  AU weights, eye orientations and camera re-authored, vertices updated through mi.traverse):
  median and max round trip of ``--requests`` over each ``--spp`` value (target <= 1 s;
  <= 0.3 s warm);
* the same request again (deterministic: the same bytes); alternating two faces (one shared
  scene); an identity mix (a synthesised shape on a warm face);
* photoreal (volpath, subsurface skin) at its default spp: the first request (its own scene)
  and warm ones;
* the server-side split (compose = session-layer authoring + scene update, render = mi.render,
  encode = PNG) of the warm requests at the default preview spp.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _table import ROOT, Row, print_table  # also makes the repository root importable

import pipeline.usd  # noqa: F401  (registers the schema plugin first)

TITLE = "bench_serve: facestim serve round trips (loopback HTTP, preview quality)"
#: Demo projects tried when no --project is given (the first present).
DEMOS = (Path("/work/ci-clone/facestim-demo"), Path("/tmp/demo_final2/demo"))
EXPRESSIONS = ("happiness", "surprise", "sadness", "disgust", "neutral", "6C+12E", "1D+2D", "12_L:0.6")
GAZES = (None, "camera", {"azimuth": 15}, {"azimuth": -10, "elevation": 8}, {"azimuth": 5, "elevation": -5})
VIEWS = (0, 10, -15, 20, -5)
READY = re.compile(r"facestim serve: (http://\S+?)/ \(explorer\)")


def _project(args, folder: Path) -> tuple[Path, str]:
    """A temporary project holding a copy of the faces/ of --project or a demo (or test rigs)."""
    target = folder / "project"
    sources = [Path(args.project)] if args.project else [d for d in DEMOS if (d / "faces").is_dir()][:1]
    if sources:
        shutil.copytree(sources[0] / "faces", target / "faces")
        return target, f"{'given project' if args.project else 'demo'} {sources[0]} (faces copied)"
    from tests.stimulus_rigs import make_rigs

    return make_rigs(target).root, "generic-model test rigs (not the quoted figures)"


def _timed(client, body: dict) -> tuple[float, str]:
    start = time.perf_counter()
    client.render(**body)
    return time.perf_counter() - start, client.last_scene


def _startup(project: Path, faces: list[str], size: int, spp: int, flags: tuple[str, ...] = (), code: Path = ROOT) -> dict:
    """Start ``facestim serve --project PROJECT --port 0 FLAGS`` of the checkout ``code`` in a
    fresh process and time its start-up and first requests (module docstring); adds (and
    removes) a copied face."""
    from pipeline.serve.client import FaceStimClient

    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(code), os.environ.get("PYTHONPATH")])))
    command = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())", "serve",
               "--project", str(project), "--port", "0", *flags]
    out: dict = {}
    added = project / "faces" / f"{faces[0]}_added"
    start = time.perf_counter()
    server = subprocess.Popen(command, env=env, cwd=code, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        for line in server.stdout:
            match = READY.search(line)
            if match:
                break
        else:
            raise RuntimeError(f"facestim serve exited ({server.wait()}) before it was ready")
        out["ready"] = time.perf_counter() - start
        client = FaceStimClient(match.group(1), timeout=600)
        body = {"face": faces[0], "size": size, "spp": spp, "expression": "happiness"}
        out["first"] = _timed(client, body)
        out["second"] = _timed(client, {**body, "expression": "surprise"})
        while True:
            warming = client.health().get("warm_up")   # None: no warm-up (--no-warm, or a version without)
            if warming is None or warming["done"]:
                break
            time.sleep(0.02)
        if warming is not None:
            out["warm_up"] = (time.perf_counter() - start, warming["seconds"], warming["failed"],
                              warming.get("scenes", {}))
        if len(faces) > 1:
            out["other"] = _timed(client, {**body, "face": faces[1]})
        _add_face(project / "faces" / faces[0], added)
        out["added"] = _timed(client, {**body, "face": added.name})
        out["added_again"] = _timed(client, {**body, "face": added.name, "expression": "surprise"})
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            server.kill()
        shutil.rmtree(added, ignore_errors=True)
    return out


def _add_face(source: Path, target: Path) -> None:
    """A new face for the server: ``source``'s rig folder copied to ``target`` with the neutral
    head 2 % taller (another head centre, so the studio lights aim elsewhere: a face no scene or
    kernel of the server -- nor the kernel cache on disk -- has seen)."""
    from pxr import Usd, UsdGeom, Vt

    from pipeline.usd.stimulus_layer import RIG_HEAD

    shutil.copytree(source, target)
    stage = Usd.Stage.Open(str(target / "rig.usdc"))
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(RIG_HEAD)).GetPointsAttr()
    for time_code in [Usd.TimeCode.Default()] + [Usd.TimeCode(t) for t in attr.GetTimeSamples()]:
        points = attr.Get(time_code)
        if points is not None:
            attr.Set(Vt.Vec3fArray.FromNumpy((np.asarray(points) * np.array([1.0, 1.02, 1.0])).astype(np.float32)),
                     time_code)
    stage.GetRootLayer().Save()


def _startup_rows(label: str, got: dict, faces: list[str]) -> list[Row]:
    def rt(key):
        seconds, scene = got[key]
        return f"{seconds:.2f} s ({scene})"

    rows = [Row("serve", f"{label}: process start -> ready line", f"{got['ready']:.2f} s"),
            Row("serve", f"{label}: first request of {faces[0]}, sent at ready", rt("first"), "<= 1 s"),
            Row("serve", f"{label}: its second request", rt("second"), "<= 0.3 s warm")]
    if "warm_up" in got:
        since_start, own, failed, scenes = got["warm_up"]
        hows = ", ".join(f"{face} {how}" for face, how in scenes.items())
        rows.append(Row("serve", f"{label}: warm-up done (process start -> health says done; its own time)",
                        f"{since_start:.2f} s; {own:.2f} s ({hows})" + (f", failed: {failed}" if failed else "")))
    if "other" in got:
        rows.append(Row("serve", f"{label}: first request of {faces[1]}" +
                        (" (after the warm-up)" if "warm_up" in got else ""), rt("other"), "<= 1 s"))
    rows.append(Row("serve", f"{label}: first request of a face not preloaded (added after start-up)", rt("added"),
                    "<= 1 s"))
    rows.append(Row("serve", f"{label}: its second request", rt("added_again"), "<= 0.3 s warm"))
    return rows


def _requests(face: str, n: int, spp: int, size: int, seed: int = 0) -> list[dict]:
    out = []
    for i in range(n):
        out.append({"face": face, "expression": EXPRESSIONS[i % len(EXPRESSIONS)], "gaze": GAZES[i % len(GAZES)],
                    "view": {"azimuth": VIEWS[i % len(VIEWS)]}, "size": size, "spp": spp, "seed": seed + i})
    return out


def rows(argv=None) -> list[Row]:
    from pipeline.serve.client import FaceStimClient
    from pipeline.serve.engine import PREVIEW_SPP
    from pipeline.serve.server import make_server, start_in_thread

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--project", help="project folder (default: a copy of the demo rigs)")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--spp", type=int, nargs="+", default=sorted({4, 8, 16, PREVIEW_SPP}))
    parser.add_argument("--requests", type=int, default=12)
    parser.add_argument("--no-photoreal", action="store_true", help="skip the photoreal figures")
    parser.add_argument("--no-startup", action="store_true", help="skip the start-up figures (fresh processes)")
    parser.add_argument("--before", metavar="DIR",
                        help="also time the default start-up of the facestim checkout DIR (e.g. an older commit "
                             "extracted with git archive), in the same run: before / after on one machine")
    args = parser.parse_args(argv)
    out: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench_serve_") as tmp:
        project, what = _project(args, Path(tmp))
        from pipeline.serve.engine import Engine

        faces = Engine(project).faces()
        s = args.size
        out.append(Row("serve", "project", f"{what}: {', '.join(faces)}"))
        out.append(Row("serve", "load average (1, 5, 15 min) at the start", _load()))
        if not args.no_startup:
            if args.before:
                out += _startup_rows(f"before ({args.before}), default start-up",
                                     _startup(project, faces, s, PREVIEW_SPP, code=Path(args.before).resolve()), faces)
            out += _startup_rows("default start-up", _startup(project, faces, s, PREVIEW_SPP), faces)
            out += _startup_rows("--no-warm", _startup(project, faces, s, PREVIEW_SPP, ("--no-warm",)), faces)
        server = make_server(project, "127.0.0.1", 0)
        start_in_thread(server)
        try:
            client = FaceStimClient(server.url, timeout=600)
            face = faces[0]
            server.engine.start_warm_up(size=s).wait()
            for spp in args.spp:
                times, server_ms = [], []
                for body in _requests(face, args.requests, spp, s):
                    client.render(**body)
                    times.append(client.last_round_trip_ms / 1000)
                    server_ms.append(client.last_latency_ms / 1000)
                mark = " (default)" if spp == PREVIEW_SPP else ""
                out.append(Row("serve", f"warm scene, new expression+gaze+view each request, {s}², {spp} spp{mark}",
                               f"median {statistics.median(times):.3f} s, max {max(times):.3f} s "
                               f"(server {statistics.median(server_ms):.3f} s)", "<= 1 s; <= 0.3 s warm"))
            body = _requests(face, 1, PREVIEW_SPP, s)[0]
            first = client.render(**body)
            again = []
            for _ in range(5):
                same = client.render(**body)
                again.append(client.last_round_trip_ms / 1000)
            out.append(Row("serve", f"the same request again, {s}², {PREVIEW_SPP} spp",
                           f"median {statistics.median(again):.3f} s, bytes identical: {same == first}"))
            if len(faces) > 1:
                alternate = []
                for i, body in enumerate(_requests(face, 6, PREVIEW_SPP, s)):
                    body["face"] = faces[i % 2]
                    client.render(**body)
                    alternate.append(client.last_round_trip_ms / 1000)
                out.append(Row("serve", f"alternating two faces (one shared scene), {s}², {PREVIEW_SPP} spp",
                               f"median {statistics.median(alternate):.3f} s", "<= 0.3 s warm"))
                mixes = []
                for i, body in enumerate(_requests(face, 4, PREVIEW_SPP, s)):
                    client.render(**body, blend={faces[1]: 0.25 + 0.25 * i})
                    mixes.append(client.last_round_trip_ms / 1000)
                out.append(Row("serve", f"identity mix (a synthesised shape on a warm face), {s}², {PREVIEW_SPP} spp",
                               f"first {mixes[0]:.3f} s, median {statistics.median(mixes):.3f} s", "<= 1 s"))
            engine = server.engine
            split = {"compose": [], "render": [], "encode": []}
            for body in _requests(face, 6, PREVIEW_SPP, s, seed=100):
                result = engine.render(body)
                for key in split:
                    split[key].append(result.seconds[key])
            out.append(Row("serve", "  server split, warm: compose (author + scene update) / mi.render / PNG",
                           " / ".join(f"{statistics.median(v):.3f}" for v in split.values()) + " s"))
            if not args.no_photoreal:
                from pipeline.serve.engine import PHOTOREAL_SPP

                photo = []
                for body in _requests(face, 3, PHOTOREAL_SPP, s):
                    client.render(**body, quality="photoreal")
                    photo.append(client.last_round_trip_ms / 1000)
                out.append(Row("serve", f"photoreal, {s}², {PHOTOREAL_SPP} spp: first (scene build) / warm",
                               f"{photo[0]:.2f} s / {statistics.median(photo[1:]):.2f} s"))
        finally:
            server.shutdown()
            server.server_close()
    out.append(Row("serve", "load average (1, 5, 15 min) at the end", _load()))
    return out


def _load() -> str:
    return ", ".join(f"{v:.2f}" for v in os.getloadavg()) + f" ({os.cpu_count()} cores)"


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
