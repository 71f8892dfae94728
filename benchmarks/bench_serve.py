"""Time ``facestim serve`` round trips (issue 11 item 4): a server on a loopback port in a thread
of this process, asked through :class:`pipeline.serve.client.FaceStimClient` over real HTTP.

    python benchmarks/bench_serve.py [--project DIR] [--size 256] [--spp 4 8 16] [--requests 12]

The project is ``--project`` (its rigs are only read), else a copy of the demo project at
``/tmp/demo_final2/demo`` when present (the demo's rigs with eyes: ~90k-vertex average heads,
1024² albedo), else two small rigs from the generic model (tests/stimulus_rigs.py; quoted figures
need a demo rig). Figures, preview quality at ``--size``²:

* first request of a face (cold): the face's stimulus stage composed, the Mitsuba scene built
  (textures, kernels compiled) and rendered -- once per face and size (``--warm`` at start-up);
* a warm scene, a new request each time (expression, gaze and view all change: AU weights, eye
  orientations and camera re-authored, vertices updated through mi.traverse): median and max
  round trip of ``--requests`` over each ``--spp`` value (target <= 1 s; <= 0.3 s warm);
* the same request again (deterministic: the same bytes);
* alternating between two faces, both scenes warm;
* photoreal (volpath, subsurface skin) at its default spp: the first request (its own scene)
  and warm ones;
* the server-side split (compose = session-layer authoring + scene update, render = mi.render,
  encode = PNG) of the warm requests at the default preview spp.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from _table import Row, print_table  # also makes the repository root importable

import pipeline.usd  # noqa: F401  (registers the schema plugin first)

TITLE = "bench_serve: facestim serve round trips (loopback HTTP, preview quality)"
DEMO = Path("/tmp/demo_final2/demo")
EXPRESSIONS = ("happiness", "surprise", "sadness", "disgust", "neutral", "6C+12E", "1D+2D", "12_L:0.6")
GAZES = (None, "camera", {"azimuth": 15}, {"azimuth": -10, "elevation": 8}, {"azimuth": 5, "elevation": -5})
VIEWS = (0, 10, -15, 20, -5)


def _project(args, folder: Path) -> tuple[Path, str]:
    if args.project:
        return Path(args.project), "given project"
    if DEMO.is_dir():
        target = folder / "demo"
        shutil.copytree(DEMO / "faces", target / "faces")
        return target, "demo rigs (copy)"
    from tests.stimulus_rigs import make_rigs

    return make_rigs(folder / "rigs").root, "generic-model test rigs (not the quoted figures)"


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
    args = parser.parse_args(argv)
    out: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench_serve_") as tmp:
        project, what = _project(args, Path(tmp))
        server = make_server(project, "127.0.0.1", 0)
        start_in_thread(server)
        try:
            client = FaceStimClient(server.url, timeout=600)
            faces = client.faces()
            face = faces[0]
            s = args.size
            out.append(Row("serve", "project", f"{what}: {', '.join(faces)}"))
            start = time.perf_counter()
            client.render(face, size=s, spp=PREVIEW_SPP)
            cold = time.perf_counter() - start
            out.append(Row("serve", f"first request of a face (cold: compose + scene build + render), {s}²",
                           f"{cold:.2f} s", "once per face (facestim serve --warm)"))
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
                client.render(faces[1], size=s, spp=PREVIEW_SPP)  # build the second face's scene
                alternate = []
                for i, body in enumerate(_requests(face, 6, PREVIEW_SPP, s)):
                    body["face"] = faces[i % 2]
                    client.render(**body)
                    alternate.append(client.last_round_trip_ms / 1000)
                out.append(Row("serve", f"alternating two faces, both warm, {s}², {PREVIEW_SPP} spp",
                               f"median {statistics.median(alternate):.3f} s"))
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
    return out


def main() -> None:
    print_table(rows(), title=TITLE)


if __name__ == "__main__":
    main()
