"""facestim serve (pipeline.serve): a server on an ephemeral loopback port in a thread of this
process, rendering 32 x 32 images of rigs written straight from the generic model
(tests/stimulus_rigs.py). PNG answers, determinism, the latency header, JSON errors for bad
requests (the server answers afterwards), a port in use, the client and the saved recipes."""

from __future__ import annotations

import io
import json
import py_compile
import shutil
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.serve.client import FaceStimClient, ServeRequestError
from pipeline.serve.engine import Engine, RequestError, parse_request
from pipeline.serve.server import ServeError, make_server, query_request

REPO = Path(__file__).resolve().parents[2]
TINY = {"size": 32, "spp": 2}




def _post(url: str, body) -> tuple[int, dict, bytes]:
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, method="POST", headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, timeout=300) as answer:
            return answer.status, dict(answer.headers), answer.read()
    except urllib.error.HTTPError as exc:
        return exc.code, dict(exc.headers), exc.read()


def _decode(png: bytes) -> np.ndarray:
    image = Image.open(io.BytesIO(png))
    assert image.format == "PNG" and image.mode == "RGB"
    return np.asarray(image)


def test_render_answers_a_png_with_its_latency(server):
    status, headers, body = _post(server.url + "/api/render", {"face": "face_a", "expression": "happiness", **TINY})
    assert status == 200 and headers["Content-Type"] == "image/png"
    pixels = _decode(body)
    assert pixels.shape == (32, 32, 3) and pixels.std() > 0
    assert float(headers["X-FaceStim-Latency-Ms"]) > 0
    assert float(headers["X-FaceStim-Render-Ms"]) > 0
    assert headers["X-FaceStim-Scene"] in ("built", "warm")


def test_same_request_same_bytes_and_the_scene_stays_warm(client):
    first = client.render("face_a", expression="6D+12E", gaze={"azimuth": 10}, view={"azimuth": 15}, seed=3, **TINY)
    other = client.render("face_a", expression="surprise", seed=3, **TINY)
    assert client.last_scene == "warm"
    again = client.render("face_a", expression="6D+12E", gaze={"azimuth": 10}, view={"azimuth": 15}, seed=3, **TINY)
    assert client.last_scene == "warm" and client.last_latency_ms > 0
    assert again == first and other != first
    reseeded = client.render("face_a", expression="6D+12E", gaze={"azimuth": 10}, view={"azimuth": 15}, seed=4,
                             **TINY)
    assert reseeded != first


def test_gaze_and_view_change_the_image(client):
    straight = client.render("face_a", output="array", **TINY)
    aside = client.render("face_a", gaze={"azimuth": 30}, output="array", **TINY)
    camera = client.render("face_a", gaze="camera", view={"azimuth": 20}, output="array", **TINY)
    orbit = client.render("face_a", view={"azimuth": 20}, output="array", **TINY)
    assert straight.shape == (32, 32, 3) and straight.dtype == np.uint8
    assert np.abs(straight.astype(int) - aside).max() > 0
    assert np.abs(orbit.astype(int) - camera).max() > 0  # the eyes turned toward the camera
    image = client.render("face_b", size=(40, 24), spp=1, output="image")
    assert image.size == (40, 24)


@pytest.mark.parametrize("body, status, message", [
    ({"face": "nobody", **TINY}, 404, r"unknown face 'nobody': no faces/nobody/rig.usdc .*\(faces: face_a, face_b\)"),
    ({"face": "face_a", "expression": "glee", **TINY}, 400,
     r"'glee' is neither an action unit nor a preset \(presets: anger, contempt"),
    ({"face": "face_a", "expression": "AU47", **TINY}, 400, r"expression 'AU47': .*47"),
    ({"face": "face_a", "expression": {"AU12": 1.5}, **TINY}, 400, r"expression.AU12 must be in \[0, 1\], got 1.5"),
    ({"face": "face_a", "size": -3}, 400, r"width must be in \[1, 4096\], got -3"),
    ({"face": "face_a", "spp": "many"}, 400, r"spp 'many' is not an integer"),
    ({"face": "face_a", "view": {"azimuth": "nan"}}, 400, r"view.azimuth 'nan' is not a finite number"),
    ({"face": "face_a", "colour": "red"}, 400, r"unknown request key 'colour'"),
    ({"face": "face_b", "gaze": "camera", **TINY}, 400, r"face 'face_b' has no eyes"),
    ({"face": "face_a", "gaze": {"azimuth": 10, "target": [0, 0, 500]}}, 400, r"either target or azimuth"),
    ({"face": "face_a", "gaze": {"target": [0, 0, -500]}, **TINY}, 400, r"^gaze target .* is behind the eyes"),
    ({"expression": "happiness"}, 400, r"the request names no face"),
    (b"{not json", 400, r"the request body is not JSON"),
])
def test_bad_requests_get_one_line_json_errors_and_the_server_stays_up(server, client, body, status, message):
    import re

    code, headers, raw = _post(server.url + "/api/render", body)
    assert code == status and headers["Content-Type"] == "application/json"
    answer = json.loads(raw)
    assert answer["status"] == status and "\n" not in answer["error"]
    assert re.search(message, answer["error"]), answer["error"]
    assert client.health()["ok"] and client.faces() == ["face_a", "face_b"]
    assert _decode(client.render("face_a", **TINY)).shape == (32, 32, 3)


def test_identity_mix_moves_the_head_toward_the_other_face(project, tmp_path):
    from pxr import Usd, UsdGeom

    engine = Engine(project)
    plain = engine.render({"face": "face_a", **TINY})
    mixed = engine.render({"face": "face_a", "blend": {"face_b": 1.0}, **TINY})
    stage = engine._faces["face_a"].stage
    head = UsdGeom.Mesh(stage.GetPrimAtPath("/Stimulus/Face/Head"))
    points = np.asarray(head.GetPointsAttr().Get(Usd.TimeCode(0)))
    rig_b = Usd.Stage.Open(str(project / "faces/face_b/rig.usdc"))
    other = np.asarray(UsdGeom.Mesh(rig_b.GetPrimAtPath("/Rig/Head")).GetPointsAttr().Get(Usd.TimeCode.EarliestTime()))
    assert np.abs(points - other).max() < 1e-3 and not np.array_equal(plain.image, mixed.image)
    back = engine.render({"face": "face_a", **TINY})
    assert np.array_equal(back.image, plain.image)  # nothing of the mix is left behind
    with pytest.raises(RequestError, match=r"unknown face 'nobody'"):
        engine.render({"face": "face_a", "blend": {"nobody": 0.5}, **TINY})
    with pytest.raises(RequestError, match=r"blend.face_b must be in \[-1, 2\], got 3"):
        parse_request({"face": "face_a", "blend": {"face_b": 3}})
    assert query_request("face=a&blend=b:0.5")["blend"] == {"b": "0.5"}


def test_concurrent_requests_are_serialised_and_each_gets_its_own_image(server, client):
    from concurrent.futures import ThreadPoolExecutor

    expressions = ["happiness", "sadness", "surprise", "disgust"]
    serial = [client.render("face_a", expression=e, seed=7, **TINY) for e in expressions]
    with ThreadPoolExecutor(4) as pool:
        parallel = list(pool.map(lambda e: FaceStimClient(server.url, timeout=300).render(
            "face_a", expression=e, seed=7, **TINY), expressions))
    assert parallel == serial


def test_photoreal_is_available(client):
    pixels = client.render("face_a", quality="photoreal", size=24, spp=2, output="array")
    assert pixels.shape == (24, 24, 3) and pixels.std() > 0


def test_client_raises_the_servers_message(client):
    with pytest.raises(ServeRequestError, match="unknown face 'nobody'") as caught:
        client.render("nobody", **TINY)
    assert caught.value.status == 404
    with pytest.raises(ServeRequestError, match="cannot reach facestim serve"):
        FaceStimClient("http://127.0.0.1:9", timeout=5).faces()


def test_get_query_form_and_path_answers(server, project):
    url = server.url + "/api/render?face=face_a&expression=happiness&gaze_azimuth=10&view_azimuth=5&size=32&spp=2"
    with urllib.request.urlopen(url, timeout=300) as answer:
        png = answer.read()
        assert answer.headers["X-FaceStim-Latency-Ms"]
    assert _decode(png).shape == (32, 32, 3)
    client = FaceStimClient(server.url, timeout=300)
    path = Path(client.render("face_a", expression="happiness", gaze={"azimuth": 10}, view={"azimuth": 5},
                              output="path", **TINY))
    assert path.parent == project / "renders" / "serve" and path.read_bytes() == png
    assert query_request("face=a&gaze_target=1,2,3") == {"face": "a", "gaze": {"target": ["1", "2", "3"]}}
    with pytest.raises(RequestError, match="unknown query parameter 'zoom'"):
        query_request("face=a&zoom=2")
    with urllib.request.urlopen(server.url + "/api/faces/face_a", timeout=30) as answer:
        info = json.loads(answer.read())
    assert info["eyes"] and "AU12" in info["tokens"]


def test_port_in_use_is_one_clear_line(server, project):
    port = server.server_address[1]
    with pytest.raises(ServeError, match=rf"^port {port} on 127.0.0.1 is in use \(another facestim serve\?\); "
                                         "choose another with --port$"):
        make_server(project, "127.0.0.1", port)


def test_cli_port_in_use_exits_2(server, project, capsys):
    from pipeline.cli import main

    assert main(["serve", "--project", str(project), "--port", str(server.server_address[1])]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is in use" in err[0]


def test_cli_non_loopback_host_exits_2(project, capsys):
    from pipeline.cli import main

    assert main(["serve", "--project", str(project), "--host", "0.0.0.0", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a loopback address" in err[0] and "--allow-remote" in err[0]


def test_non_loopback_host_needs_allow_remote(project):
    host = "0.0.0.0"  # every interface
    with pytest.raises(ServeError, match="is not a loopback address.*--allow-remote"):
        make_server(project, host, 0)
    with pytest.warns(RuntimeWarning, match="non-loopback"):
        server = make_server(project, host, 0, allow_remote=True)
    server.server_close()


def test_parse_request_defaults():
    request = parse_request({"face": "f"})
    assert (request.width, request.height, request.spp, request.quality, request.seed) == (256, 256, 4, "preview", 0)
    assert parse_request({"face": "f", "quality": "photoreal"}).spp == 64
    assert parse_request({"face": "f", "expression": {"AU12_L": 0.5}}).expression == (("AU12_L", 0.5),)


def test_saved_recipes_round_trip(client, project):
    from pipeline.model.facs import load_presets, parse_expression
    from pipeline.render.design import load_design

    recipe = client.request("face_a", expression={"AU12_L": 0.4, "AU06": 0.7}, gaze={"azimuth": 12},
                            view={"azimuth": 10}, size=32, spp=2, seed=5)
    saved = client.save("preset", "crooked", recipe)
    assert Path(saved["path"]) == project / "presets.toml"
    assert parse_expression("crooked", load_presets(project / "presets.toml")) == {"AU06": 0.7, "AU12_L": 0.4}
    assert client.presets()["crooked"]["spec"] == saved["spec"]
    by_name = client.render("face_a", expression="crooked", gaze={"azimuth": 12}, view={"azimuth": 10}, size=32,
                            spp=2, seed=5)
    assert by_name == client.render(**recipe)

    saved = client.save("design", "explored", recipe)
    design = load_design(saved["path"])
    row = design.rows()[0]
    assert len(design.rows()) == 1 and row.identity == "face_a"
    assert dict(design.expressions[row.expression].weights) == {"AU06": 0.7, "AU12_L": 0.4}
    assert design.gaze[row.gaze].azimuth == 12 and design.views[row.view].azimuth == 10
    assert (design.render.width, design.render.spp, design.render.seed) == (32, 2, 5)
    with pytest.raises(ServeRequestError, match="save kind 'sketch'"):
        client.save("sketch", "x", recipe)


def test_engine_without_http_is_deterministic(project, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(project, root)
    engine = Engine(root)
    a = engine.render({"face": "face_a", "expression": "sadness", **TINY})
    b = engine.render({"face": "face_a", "expression": "sadness", **TINY})
    assert a.scene == "built" and b.scene == "warm" and np.array_equal(a.image, b.image) and a.png == b.png
    assert set(a.seconds) == {"compose", "render", "encode", "total"}


def test_warm_up_builds_the_scene_before_the_first_request(project):
    from pipeline.serve.server import warm_up

    engine = Engine(project)
    assert set(warm_up(engine, ["face_a"], size=32)) == {"face_a"}
    assert engine.render({"face": "face_a", **TINY}).scene == "warm"


def test_psychopy_example_compiles(tmp_path):
    source = REPO / "examples" / "psychopy_online.py"
    py_compile.compile(str(source), cfile=str(tmp_path / "example.pyc"), doraise=True)
    assert "FaceStimClient" in source.read_text()


def test_a_view_inside_the_fill_light_answers_with_a_warning(server, project):
    """A camera orbit that ends inside the studio's fill SphereLight renders black: the answer
    still comes (the explorer lets a user drag there) but carries the one-line warning, in the
    result's info and in the X-FaceStim-Warning header; the same direction 300 mm nearer carries none."""
    from pipeline.geometry.viewpoint import direction
    from pipeline.render.design import DEFAULT_LIGHTS

    fill = next(light for light in DEFAULT_LIGHTS if light.name == "fill")
    position = np.asarray(fill.position, np.float64)
    distance = float(np.linalg.norm(position))
    elevation = float(np.degrees(np.arcsin(position[1] / distance)))
    azimuth = max((sign * float(np.degrees(np.arctan2(abs(position[0]), position[2]))) for sign in (1, -1)),
                  key=lambda a: float(direction(a, elevation) @ position))   # the side the light is on
    engine = Engine(project)
    warnings = {}
    for d in (distance, distance - 3 * fill.radius):
        view = {"azimuth": azimuth, "elevation": elevation, "distance": d}
        warnings[d] = engine.render({"face": "face_a", "view": view, **TINY}).info.get("warning")
    assert warnings[distance] == ("the camera is inside the 'fill' sphere light: the image is black; "
                                  "change the view azimuth or distance")
    assert warnings[distance - 3 * fill.radius] is None
    view = {"azimuth": azimuth, "elevation": elevation, "distance": distance}
    status, headers, _ = _post(server.url + "/api/render", {"face": "face_a", "view": view, **TINY})
    assert status == 200 and headers["X-FaceStim-Warning"] == warnings[distance]
