"""facestim serve's start-up and scene sharing (pipeline.serve.engine): faces of one structure
share a Mitsuba scene (a face new to it is swapped in, not built), the project's faces are
prepared in a background thread while requests are answered, and none of it changes a pixel:
the same recipe gives the same bytes cold, warm, swapped in or during the warm-up."""

from __future__ import annotations

import threading

import pytest

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.serve.client import FaceStimClient
from pipeline.serve.engine import Engine
from pipeline.serve.server import make_server, start_in_thread

TINY = {"size": 32, "spp": 2}
RECIPE = {"face": "face_b", "expression": "happiness", "gaze": {"azimuth": 12, "elevation": -4},
          "view": {"azimuth": 15}, "seed": 7, **TINY}


@pytest.fixture(scope="module")
def cold(twins):
    """The recipe's bytes from an engine that renders nothing else first."""
    result = Engine(twins).render(RECIPE)
    assert result.scene == "built"
    return result.png


def test_a_face_swapped_into_another_faces_scene_renders_as_in_its_own(twins, cold):
    engine = Engine(twins)
    first = engine.render({"face": "face_a", "expression": "surprise", "seed": 7, **TINY})
    swapped = engine.render(RECIPE)
    assert (first.scene, swapped.scene) == ("built", "reused")
    assert len(engine._scenes) == 1   # one scene for both faces
    assert swapped.png == cold and swapped.png != first.png
    again = engine.render({"face": "face_a", "expression": "surprise", "seed": 7, **TINY})
    assert again.scene == "warm" and again.png == first.png


def test_cold_and_warm_renders_of_a_recipe_give_the_same_bytes(twins, cold):
    engine = Engine(twins)
    for body in ({"face": "face_b", "expression": "sadness", "view": {"azimuth": -20}, "seed": 1},
                 {"face": "face_a", "expression": "6C+12E", "gaze": "camera", "seed": 2},
                 {"face": "face_b", "expression": "disgust", "gaze": {"azimuth": -15}, "seed": 3}):
        engine.render({**body, **TINY})
    warm = engine.render(RECIPE)
    assert warm.scene == "warm" and warm.png == cold


def test_background_warm_up_answers_requests_meanwhile_and_does_nothing_twice(twins, cold, monkeypatch):
    """A request that arrives while the warm-up holds a face waits for it and then renders warm;
    the warm-up skips a face a request already prepared; one scene is built in all."""
    from pipeline.render import bridge

    built = []

    class Counting(bridge.StageRenderer):
        def __init__(self, *args, **kwargs):
            built.append(args[1].width)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(bridge, "StageRenderer", Counting)
    engine = Engine(twins)
    server = make_server(twins, "127.0.0.1", 0, engine=engine)
    start_in_thread(server)
    try:
        client = FaceStimClient(server.url, timeout=300)
        engine.lock.acquire()             # hold the warm-up at its first face ...
        warming = engine.start_warm_up(size=32)
        answers = {}
        asking = threading.Thread(target=lambda: answers.update(png=client.render(**RECIPE), scene=client.last_scene))
        asking.start()
        health = client.health()          # ... while the server answers other requests
        assert health["warm_up"]["done"] is False and health["warm_up"]["faces"] == ["face_a", "face_b"]
        engine.lock.release()
        asking.join(300)
        assert client.wait_warm(300)["done"] and warming.ready.is_set()
        assert answers["png"] == cold and answers["scene"] in ("built", "reused", "warm")
        status = client.health()["warm_up"]
        assert status["done"] is True and status["warm"] == ["face_a", "face_b"] and status["failed"] == {}
        hows = [*status["scenes"].values(), answers["scene"]]
        assert hows.count("built") == 1 and set(hows) <= {"built", "reused", "warm"}   # the others swapped in
        assert built == [32]              # one scene, for both faces and the request
        plain = client.render("face_a", **TINY)
        assert client.last_scene == "warm"
        mixed = client.render("face_a", blend={"face_b": 1.0}, **TINY)   # a synthesised shape: the warm scene
        assert client.last_scene == "warm" and mixed != plain
        assert client.render(**RECIPE) == cold and client.last_scene == "warm"
    finally:
        server.shutdown()
        server.server_close()


def test_a_face_that_fails_to_warm_is_reported_and_the_others_warm(twins, tmp_path):
    import shutil

    root = tmp_path / "project"
    shutil.copytree(twins, root)
    broken = root / "faces" / "broken" / "rig.usdc"
    broken.parent.mkdir()
    broken.write_bytes(b"not a USD file")
    engine = Engine(root)
    warming = engine.start_warm_up(size=32)
    assert warming.wait(300)
    status = warming.status()
    assert status["warm"] == ["face_a", "face_b"] and list(status["failed"]) == ["broken"]
    assert status["failed"]["broken"].startswith(f"{broken}: cannot read USD file")
    assert engine.render({"face": "face_b", **TINY}).scene == "warm"


@pytest.mark.parametrize("flags, expected", [((), "background"), (("--warm",), "wait"), (("--no-warm",), None)])
def test_cli_warms_in_the_background_by_default(twins, monkeypatch, capsys, flags, expected):
    """facestim serve starts the warm-up before it says it is ready (--warm: and finishes it;
    --no-warm: none), then serves (stopped here at once, as by Ctrl-C)."""
    from pipeline.cli import main
    from pipeline.serve import server as serve_server

    seen = {}
    gate = threading.Event()        # the background warm-up cannot finish before the server serves
    if expected == "wait":
        gate.set()
    warm = Engine.warm
    monkeypatch.setattr(Engine, "warm", lambda self, *args: (gate.wait(300), warm(self, *args))[1])

    def stop(self, *args, **kwargs):
        warming = self.engine.warming
        seen["warming"] = warming
        seen["done_at_ready"] = warming is not None and warming.ready.is_set()
        gate.set()
        if warming is not None:
            warming.wait(300)
        raise KeyboardInterrupt

    monkeypatch.setattr(serve_server.FaceStimServer, "serve_forever", stop)
    start_warm_up = Engine.start_warm_up
    monkeypatch.setattr(Engine, "start_warm_up",
                        lambda self, faces=None, size=256, on_done=None: start_warm_up(self, faces, 32, on_done))
    assert main(["serve", "--project", str(twins), "--port", "0", *flags]) == 0
    out = capsys.readouterr().out
    if expected is None:
        assert seen["warming"] is None and "background" not in out
    else:
        assert seen["warming"].faces == ["face_a", "face_b"] and not seen["warming"].errors
        assert seen["done_at_ready"] is (expected == "wait")
        assert ("preparing their preview scenes in the background" in out) is (expected == "background")
        assert "2 of 2 faces' preview scenes prepared in" in out


def test_cli_warm_and_no_warm_exclude_each_other(twins, capsys):
    from pipeline.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["serve", "--project", str(twins), "--warm", "--no-warm"])
    assert exit_info.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
