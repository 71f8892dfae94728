"""``facestim serve``: a local HTTP server that renders requested stimuli (issue 11 items 4-5).

Standard library only (``http.server.ThreadingHTTPServer``); loopback (127.0.0.1) by default, a
non-loopback host only with ``allow_remote`` (``--allow-remote``), with a warning: anyone who
reaches the port can make the machine render and can read the project's face list.
Requests are rendered by one :class:`pipeline.serve.engine.Engine` (warm scenes, one render at
a time); other requests (the page, the face list) are answered meanwhile.

Endpoints (JSON bodies and answers are UTF-8; every error is ``{"error": "<one line>",
"status": <code>}`` with that HTTP status, and the server keeps serving)::

    GET  /                      the explorer page (pipeline/serve/static/index.html)
    GET  /static/<file>         its script and style sheet
    GET  /api/health            {"ok": true, "faces": [...], "version": ..., "warm_up": null or
                                {"faces", "size", "warm", "scenes", "failed", "done", "seconds"}}
    GET  /api/faces             {"faces": [...]}
    GET  /api/faces/<name>      {"face", "tokens", "eyes", "centre", "eye_centres"}
    GET  /api/resolve?face=&expression=   {"weights": on the rig's tokens, "sides": L/R split}
    GET  /api/presets           {"presets": {name: {"spec", "description", "source"}}}
    POST /api/render            a render request as JSON (pipeline.serve.engine module docstring)
    GET  /api/render?...        the same as query parameters: face, expression, quality, size,
                                width, height, spp, seed, format; gaze=camera|none or
                                gaze_azimuth, gaze_elevation, gaze_distance, or gaze_target=x,y,z;
                                view_azimuth, view_elevation, view_distance;
                                blend=face:weight,face:weight;
                                identity_shape=c1,c2,..., identity_sex, identity_age
    GET  /api/basis             the rig basis the server has: {"k", "sex", "age", ranges} ({"k": 0}: none)
    POST /api/save              save a recipe: {"kind": "preset" | "design", "name", "recipe"}

``/api/render`` answers ``image/png`` (8-bit sRGB) by default, or with ``format = "path"`` JSON
``{"path", "latency_ms", ...}`` after writing the PNG to ``<project>/renders/serve/`` (atomic).
Every render answer carries the headers ``X-FaceStim-Latency-Ms`` (request received to answer
ready, on the server), ``X-FaceStim-Render-Ms`` (mi.render alone), ``X-FaceStim-Scene``
(``warm``, ``reused`` or ``built``: :class:`pipeline.serve.engine.Result`) and
``X-FaceStim-Request`` (a digest of the request).

Start-up: ``facestim serve`` answers as soon as it listens and prepares every face's 256²
preview scene in a background thread meanwhile (:meth:`Engine.start_warm_up`; ``--no-warm``
skips it, ``--warm`` waits for it before listening); a request for a face still being prepared
waits for it (``/api/health`` shows the progress).
"""

from __future__ import annotations

import errno
import ipaddress
import json
import logging
import socket
import threading
import time
import warnings
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlsplit

from pipeline import __version__
from pipeline.errors import FaceStimError, InputError
from pipeline.serve.engine import Engine, RequestError, parse_request

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
STATIC = Path(__file__).with_name("static")
#: Largest request body accepted (a render request is a few hundred bytes).
MAX_BODY = 1 << 20
_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                  ".css": "text/css; charset=utf-8", ".png": "image/png"}


class ServeError(InputError):
    """The server cannot start (port in use, a non-loopback host without --allow-remote)."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) resolves to a loopback address only."""
    try:
        infos = socket.getaddrinfo(host, None)
    except socket.gaierror:
        return False
    return bool(infos) and all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)


def query_request(query: str) -> dict:
    """A render request (JSON form) from ``/api/render`` query parameters (module docstring)."""
    params = {k: v[-1] for k, v in parse_qs(query, keep_blank_values=True).items()}
    out: dict = {}
    for key in ("face", "expression", "quality", "size", "width", "height", "spp", "seed", "format"):
        if key in params:
            out[key] = params.pop(key)
    gaze = {k[5:]: params.pop(k) for k in list(params) if k in ("gaze_azimuth", "gaze_elevation", "gaze_distance")}
    if "gaze_target" in params:
        gaze["target"] = params.pop("gaze_target").split(",")
    if "gaze" in params:
        value = params.pop("gaze")
        if gaze:
            raise RequestError("give gaze=camera|none or gaze_* parameters, not both")
        out["gaze"] = value
    elif gaze:
        out["gaze"] = gaze
    if "blend" in params:
        out["blend"] = {}
        for part in filter(None, params.pop("blend").split(",")):
            name, colon, weight = part.partition(":")
            if not colon:
                raise RequestError(f"blend {part!r} must be face:weight")
            out["blend"][name] = weight
    identity = {k[9:]: params.pop(k) for k in list(params) if k in ("identity_shape", "identity_sex", "identity_age")}
    if identity:
        if "shape" in identity:
            identity["shape"] = [v for v in identity["shape"].split(",") if v.strip()]
        out["identity"] = identity
    view = {k[5:]: params.pop(k) for k in list(params) if k in ("view_azimuth", "view_elevation", "view_distance")}
    if view:
        out["view"] = view
    if params:
        raise RequestError(f"unknown query parameter {sorted(params)[0]!r}")
    return out


class Handler(BaseHTTPRequestHandler):
    """One HTTP request (module docstring); ``server.engine`` renders."""

    server_version = f"facestim/{__version__}"
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args):  # noqa: A002  (BaseHTTPRequestHandler's signature)
        log.debug("%s %s", self.address_string(), format % args)

    # -------------------------------------------------------------- answers

    def _send(self, status: int, body: bytes, content_type: str, headers: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for key, value in (headers or {}).items():
            self.send_header(key, value)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, data, headers: dict | None = None) -> None:
        self._send(status, json.dumps(data).encode(), "application/json", headers)

    def _error(self, status: int, message: str) -> None:
        self._json(status, {"error": " ".join(str(message).split()), "status": int(status)})

    def _body(self):
        length = int(self.headers.get("Content-Length") or 0)
        if length > MAX_BODY:
            raise RequestError(f"request body of {length} bytes is too large (limit {MAX_BODY})")
        raw = self.rfile.read(length) if length else b""
        try:
            return json.loads(raw.decode("utf-8") or "null")
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise RequestError(f"the request body is not JSON: {exc}") from None

    # -------------------------------------------------------------- routing

    def do_GET(self):  # noqa: N802
        self._dispatch("GET")

    def do_POST(self):  # noqa: N802
        self._dispatch("POST")

    def _dispatch(self, method: str) -> None:
        start = time.perf_counter()
        url = urlsplit(self.path)
        path = unquote(url.path)
        try:
            if method == "GET" and path in ("/", "/index.html"):
                return self._static("index.html")
            if method == "GET" and path.startswith("/static/"):
                return self._static(path[len("/static/"):])
            if path == "/api/render":
                data = self._body() if method == "POST" else query_request(url.query)
                return self._render(data, start)
            if method == "GET" and path == "/api/health":
                warming = self.server.engine.warming
                return self._json(200, {"ok": True, "faces": self.server.engine.faces(), "version": __version__,
                                        "warm_up": None if warming is None else warming.status()})
            if method == "GET" and path == "/api/basis":
                return self._json(200, self.server.engine.basis_info())
            if method == "GET" and path == "/api/faces":
                return self._json(200, {"faces": self.server.engine.faces()})
            if method == "GET" and path.startswith("/api/faces/"):
                return self._json(200, self.server.engine.face_info(path[len("/api/faces/"):]))
            if method == "GET" and path == "/api/resolve":
                params = {k: v[-1] for k, v in parse_qs(url.query).items()}
                if set(params) != {"face", "expression"}:
                    raise RequestError("/api/resolve takes face and expression")
                return self._json(200, self.server.engine.resolve(params["face"], params["expression"]))
            if method == "GET" and path == "/api/presets":
                presets = self.server.engine.presets()
                return self._json(200, {"presets": {n: {"spec": p.spec, "description": p.description,
                                                        "source": p.source} for n, p in presets.items()}})
            if method == "POST" and path == "/api/save":
                from pipeline.serve.recipes import save_recipe

                return self._json(200, save_recipe(self.server.engine, self._body()))
            self._error(404, f"no such endpoint: {method} {path}")
        except RequestError as exc:
            self._error(exc.status, str(exc))
        except FaceStimError as exc:
            self._error(400, str(exc))
        except BrokenPipeError:
            log.debug("the client went away")
        except Exception as exc:  # noqa: BLE001  the server stays up; the traceback goes to the log
            log.exception("internal error answering %s %s", method, self.path)
            self._error(500, f"internal error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")

    def _static(self, name: str) -> None:
        target = (STATIC / name).resolve()
        if STATIC.resolve() not in target.parents or not target.is_file():
            return self._error(404, f"no such file: {name}")
        self._send(200, target.read_bytes(), _CONTENT_TYPES.get(target.suffix, "application/octet-stream"))

    def _render(self, data, start: float) -> None:
        engine: Engine = self.server.engine
        request = parse_request(data)
        result = engine.render(request)
        latency_ms = (time.perf_counter() - start) * 1000.0
        headers = {"X-FaceStim-Latency-Ms": f"{latency_ms:.1f}",
                   "X-FaceStim-Render-Ms": f"{result.seconds['render'] * 1000.0:.1f}",
                   "X-FaceStim-Scene": result.scene, "X-FaceStim-Request": request.digest()}
        if "warning" in result.info:
            headers["X-FaceStim-Warning"] = result.info["warning"]
        if request.format == "png":
            return self._send(200, result.png, "image/png", headers)
        from pipeline.atomic import atomic_write_bytes

        path = engine.project.render_dir("serve") / f"{request.digest()}.png"
        atomic_write_bytes(path, result.png)
        latency_ms = (time.perf_counter() - start) * 1000.0
        headers["X-FaceStim-Latency-Ms"] = f"{latency_ms:.1f}"
        self._json(200, {"path": str(path), "latency_ms": round(latency_ms, 1),
                         "seconds": {k: round(v, 4) for k, v in result.seconds.items()}, "scene": result.scene,
                         "request": request.recipe(), "info": result.info}, headers)


class FaceStimServer(ThreadingHTTPServer):
    """ThreadingHTTPServer with the render :class:`Engine` (``engine``) its handlers use."""

    daemon_threads = True
    allow_reuse_address = False  # a second server on a port in use must fail, not share it

    def __init__(self, address, engine: Engine):
        self.engine = engine
        super().__init__(address, Handler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}"


def make_server(project, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, allow_remote: bool = False,
                variant: str | None = None, engine: Engine | None = None) -> FaceStimServer:
    """A bound (not yet serving) server for ``project``; ``port`` 0 picks a free port.
    ServeError (one line) for a port in use or a non-loopback ``host`` without ``allow_remote``."""
    if not is_loopback(host):
        if not allow_remote:
            raise ServeError(f"host {host!r} is not a loopback address: anyone who reaches it could render on "
                             "this machine; pass --allow-remote to serve it anyway")
        message = (f"serving on non-loopback host {host!r}: anyone who reaches port {port} can render and list "
                   "this project's faces")
        log.warning(message)
        warnings.warn(message, RuntimeWarning, stacklevel=2)
    engine = engine or Engine(project, variant=variant)
    try:
        return FaceStimServer((host, int(port)), engine)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise ServeError(f"port {port} on {host} is in use (another facestim serve?); choose another with "
                             "--port") from None
        if exc.errno == errno.EADDRNOTAVAIL or isinstance(exc, socket.gaierror):
            raise ServeError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        raise


def start_in_thread(server: FaceStimServer) -> threading.Thread:
    """Serve ``server`` from a daemon thread (tests, notebooks); stop with ``server.shutdown()``."""
    thread = threading.Thread(target=server.serve_forever, name="facestim-serve", daemon=True)
    thread.start()
    return thread


def warm_up(engine: Engine, faces, size: int = 256) -> dict[str, float]:
    """Prepare each face's preview scene at ``size``² (so its first request is warm) and wait
    for it (:meth:`Engine.start_warm_up`); face -> seconds. RuntimeError naming the faces that
    failed."""
    warming = engine.start_warm_up(faces, size)
    warming.wait()
    if warming.errors:
        raise RuntimeError("warm-up failed: " + "; ".join(f"{k}: {v}" for k, v in warming.errors.items()))
    return dict(warming.seconds)
