"""A Python client of ``facestim serve`` for experiment code (standard library only; PIL and
numpy only when asked for an image or an array).

>>> client = FaceStimClient("http://127.0.0.1:8765")                    # doctest: +SKIP
>>> png = client.render(face="average_female", expression="happiness",  # doctest: +SKIP
...                     gaze="camera", view={"azimuth": 15})
>>> client.last_latency_ms                                              # doctest: +SKIP
182.4
>>> image = client.render(face="average_female", output="image")        # PIL.Image, RGB  # doctest: +SKIP
>>> pixels = client.render(face="average_female", output="array")       # (h, w, 3) uint8  # doctest: +SKIP

Arguments of :meth:`FaceStimClient.render` are those of a render request
(:mod:`pipeline.serve.engine`): ``expression`` a spec (``"happiness"``, ``"6C+12E"``) or a dict AU
-> weight; ``gaze`` None, ``"camera"``, ``{"azimuth": 10, "elevation": 0}`` or ``{"target":
[x, y, z]}``; ``view`` ``{"azimuth", "elevation", "distance"}``; ``size`` an int or (w, h).
A bad request raises :class:`ServeRequestError` with the server's one-line message.
"""

from __future__ import annotations

import io
import json
import urllib.error
import urllib.request

from pipeline.errors import InputError

OUTPUTS = ("bytes", "image", "array", "path")


class ServeRequestError(InputError):
    """The server refused a request (its one-line message; ``status`` the HTTP status) or could
    not be reached."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


class FaceStimClient:
    """Talk to a running ``facestim serve`` at ``url``; ``timeout`` seconds per request.

    After each render: ``last_latency_ms`` (the server's X-FaceStim-Latency-Ms),
    ``last_round_trip_ms`` (measured here, request sent to answer read), ``last_scene``
    (``warm`` / ``built``)."""

    def __init__(self, url: str = "http://127.0.0.1:8765", timeout: float = 120.0):
        self.url = url.rstrip("/")
        self.timeout = timeout
        self.last_latency_ms: float | None = None
        self.last_round_trip_ms: float | None = None
        self.last_scene: str | None = None
        self.last_headers: dict = {}

    def _call(self, path: str, body: dict | None = None) -> tuple[bytes, dict]:
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(self.url + path, data=data, method="GET" if body is None else "POST",
                                         headers={"Content-Type": "application/json"} if body is not None else {})
        try:
            with urllib.request.urlopen(request, timeout=self.timeout) as answer:
                return answer.read(), dict(answer.headers)
        except urllib.error.HTTPError as exc:
            raw = exc.read()
            try:
                message = json.loads(raw)["error"]
            except (ValueError, KeyError, TypeError):
                message = raw.decode("utf-8", "replace")[:200] or exc.reason
            raise ServeRequestError(f"facestim serve: {message}", exc.code) from None
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise ServeRequestError(f"cannot reach facestim serve at {self.url}: {reason}") from None

    def _json(self, path: str, body: dict | None = None):
        raw, _ = self._call(path, body)
        return json.loads(raw)

    def health(self) -> dict:
        return self._json("/api/health")

    def wait_warm(self, timeout: float = 300.0, poll: float = 0.1) -> dict:
        """Wait until the server's start-up warm-up has prepared its faces (``/api/health``
        ``warm_up.done``; at once when it runs none, ``--no-warm``) and return that status (or
        None); ServeRequestError after ``timeout`` seconds. An experiment calls it once before
        its first trial, so no trial waits for a scene to be prepared."""
        import time

        end = time.monotonic() + timeout
        while True:
            status = self.health().get("warm_up")
            if status is None or status["done"]:
                return status
            if time.monotonic() > end:
                raise ServeRequestError(f"facestim serve at {self.url} is still preparing its faces after "
                                        f"{timeout:g} s ({len(status['warm'])} of {len(status['faces'])} ready)")
            time.sleep(poll)

    def faces(self) -> list[str]:
        return self._json("/api/faces")["faces"]

    def face(self, name: str) -> dict:
        return self._json(f"/api/faces/{name}")

    def presets(self) -> dict:
        return self._json("/api/presets")["presets"]

    def save(self, kind: str, name: str, recipe: dict) -> dict:
        """Save a recipe as a preset or a design row (:mod:`pipeline.serve.recipes`)."""
        return self._json("/api/save", {"kind": kind, "name": name, "recipe": recipe})

    @staticmethod
    def request(face: str, expression=None, gaze=None, view=None, quality: str | None = None, size=None,
                spp: int | None = None, seed: int | None = None, *, blend: dict | None = None,
                identity: dict | None = None) -> dict:
        """The JSON render request of these arguments (None: the server's default; ``blend``
        and ``identity`` as in :mod:`pipeline.serve.engine`)."""
        out = {"face": face, "expression": expression, "gaze": gaze, "view": view, "quality": quality,
               "size": list(size) if isinstance(size, (tuple, list)) else size, "spp": spp, "seed": seed,
               "blend": blend, "identity": identity}
        return {k: v for k, v in out.items() if v is not None}

    def render(self, face: str, expression=None, gaze=None, view=None, quality: str | None = None, size=None,
               spp: int | None = None, seed: int | None = None, output: str = "bytes", *, blend: dict | None = None,
               identity: dict | None = None):
        """Render one stimulus: PNG bytes (``output="bytes"``), a PIL image (``"image"``), an
        (h, w, 3) uint8 sRGB array (``"array"``) or the saved PNG's path on the server's machine
        (``"path"``)."""
        import time

        if output not in OUTPUTS:
            raise ValueError(f"output must be one of {', '.join(OUTPUTS)}, got {output!r}")
        body = self.request(face, expression, gaze, view, quality, size, spp, seed, blend=blend, identity=identity)
        if output == "path":
            body["format"] = "path"
        start = time.perf_counter()
        raw, headers = self._call("/api/render", body)
        self.last_round_trip_ms = (time.perf_counter() - start) * 1000.0
        self.last_headers = headers
        self.last_latency_ms = float(headers.get("X-FaceStim-Latency-Ms", "nan"))
        self.last_scene = headers.get("X-FaceStim-Scene")
        if output == "bytes":
            return raw
        if output == "path":
            return json.loads(raw)["path"]
        from PIL import Image

        image = Image.open(io.BytesIO(raw))
        image.load()
        if output == "image":
            return image
        import numpy as np

        return np.asarray(image.convert("RGB"))
