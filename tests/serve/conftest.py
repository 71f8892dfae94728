"""Shared by the serve tests: a project of two rigs from the generic model (face_a with test eyes)
and a server on an ephemeral loopback port, in a thread of this process."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

import pipeline.usd  # noqa: F401  (registers the schema plugin first)
from pipeline.serve.client import FaceStimClient
from pipeline.serve.server import make_server, start_in_thread
from tests.stimulus_rigs import add_eyes, make_rigs


@pytest.fixture(scope="module")
def project(anny, tmp_path_factory):
    root = make_rigs(tmp_path_factory.mktemp("serve")).root
    rig = root / "faces" / "face_a" / "rig.usdc"
    add_eyes(rig)
    _add_pupils(rig)
    return root


def _add_pupils(rig: Path) -> None:
    """A dark ball on each test eye's optical axis, 130 mm out, so a turned eye shows in the image (the test
    rigs' eyes are plain spheres)."""
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.Open(str(rig))
    for side in "LR":
        pupil = UsdGeom.Sphere.Define(stage, f"/Rig/Eyes/Eye_{side}/Pupil")
        pupil.CreateRadiusAttr(10.0)
        pupil.AddTranslateOp().Set(Gf.Vec3d(0, 0, 130))  # in front of the face (the eyes are inside it)
        pupil.CreateDisplayColorAttr([Gf.Vec3f(0.02, 0.02, 0.02)])
    stage.GetRootLayer().Save()


@pytest.fixture(scope="module")
def twins(project, tmp_path_factory):
    """A copy of the project in which face_b too has the test eyes and pupils: two faces of one
    structure (5 % wider, another albedo), so one Mitsuba scene serves both."""
    root = tmp_path_factory.mktemp("twins") / "project"
    shutil.copytree(project, root)
    rig = root / "faces" / "face_b" / "rig.usdc"
    add_eyes(rig)
    _add_pupils(rig)
    return root


@pytest.fixture(scope="module")
def server(project):
    server = make_server(project, "127.0.0.1", 0)
    start_in_thread(server)
    yield server
    server.shutdown()
    server.server_close()


@pytest.fixture(scope="module")
def client(server):
    return FaceStimClient(server.url, timeout=300)


@pytest.fixture(scope="module")
def basis(project):
    """A made-up rig basis (k = 2) on face_a's head: component 1 widens the head 5 % per SD (and the
    eyes 1.6 mm each), component 2 lengthens it 4 % per SD; sex = +0.5 SD of component 1 per unit."""
    import numpy as np

    from pipeline.model.rig_basis import from_rigs
    from pipeline.usd.serve_layer import neutral_head_points
    from tests.stimulus_rigs import EYE_CENTRES

    points = neutral_head_points(project / "faces" / "face_a" / "rig.usdc")
    eyes = {s: np.asarray(c, np.float64) for s, c in EYE_CENTRES.items()}
    wide = {s: c * np.array([1.05, 1, 1]) for s, c in eyes.items()}
    plus = [(points * np.array([1.05, 1, 1]), wide), (points * np.array([1, 1.04, 1]), eyes)]
    return from_rigs((points, eyes), plus, sex_direction=np.array([0.5, 0.0]), age_direction=None, key="test")
