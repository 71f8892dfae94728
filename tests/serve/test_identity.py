"""Identity requests through a rig basis (pipeline.model.rig_basis, pipeline.serve.engine): the
basis is exact on its own rigs and linear between them, an identity request moves the head and
eye centres in the session layer only, the request is refused clearly without a basis, with a
blend, beyond the basis's components, and as a design row."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.model.rig_basis import RigBasis, from_rigs
from pipeline.serve.engine import Engine, RequestError, parse_request
from pipeline.serve.recipes import save_recipe
from pipeline.serve.server import query_request
from pipeline.usd import stimulus_layer as sl

SMALL = {"size": 32, "spp": 1}


def test_the_basis_reproduces_its_rigs_and_round_trips(basis, tmp_path):
    points, eyes = basis.evaluate([1.0, 0.0])
    assert np.allclose(points, basis.mean_points * [1.05, 1, 1])
    assert np.allclose(eyes["L"], basis.mean_eyes["L"] * [1.05, 1, 1])
    assert np.allclose(basis.evaluate([0.5, -1.0])[0],
                       basis.mean_points + 0.5 * basis.deltas[0] - basis.deltas[1])
    assert np.allclose(basis.coefficients([0.2], sex=1.0), [0.7, 0.0])
    with pytest.raises(ValueError, match="age direction"):
        basis.coefficients(age=10)
    with pytest.raises(ValueError, match="3 shape coefficients"):
        basis.coefficients([1, 2, 3])
    np.savez(tmp_path / "b.npz", **basis.arrays())
    back = RigBasis.from_arrays(dict(np.load(tmp_path / "b.npz")))
    assert np.array_equal(back.deltas, basis.deltas) and back.key == "test" and back.age_direction is None


def test_central_differences_halve_the_span():
    mean = (np.zeros((3, 3)), None)
    basis = from_rigs(mean, [(np.ones((3, 3)), None)], [(-3 * np.ones((3, 3)), None)])
    assert basis.central and np.allclose(basis.deltas[0], 2.0) and basis.mean_eyes is None


def test_an_identity_request_moves_head_and_eyes_in_the_session_layer(project, basis):
    engine = Engine(project, basis=basis)
    plain = engine.render({"face": "face_a", **SMALL})
    wide = engine.render({"face": "face_a", "identity": {"shape": [2.0]}, **SMALL})
    stage = engine._faces["face_a"].stage
    shown = np.asarray(stage.GetPrimAtPath(sl.HEAD).GetAttribute("points").Get(), np.float64)
    assert np.allclose(shown, basis.evaluate([2.0, 0.0])[0], atol=1e-3)
    translate = stage.GetPrimAtPath(sl.EYES.AppendChild("Eye_L")).GetAttribute("xformOp:translate").Get()
    assert np.isclose(translate[0], basis.mean_eyes["L"][0] * 1.10, atol=1e-4)
    assert not np.array_equal(plain.image, wide.image)
    assert wide.request.recipe()["identity"] == {"shape": [2.0], "sex": 0.0, "age": 0.0}
    same = engine.render({"face": "face_a", "identity": {"sex": 2.0, "shape": [1.0, 0]}, **SMALL})
    assert np.array_equal(same.image, wide.image)  # sex 2 adds 1 SD of component 1 (sex direction 0.5)
    engine.render({"face": "face_a", **SMALL})  # the next request clears it
    assert not np.allclose(np.asarray(stage.GetPrimAtPath(sl.HEAD).GetAttribute("points").Get()), shown)


def test_identity_requests_are_refused_clearly(project, basis):
    with pytest.raises(RequestError, match="--basis K"):
        Engine(project).render({"face": "face_a", "identity": {"shape": [1]}, **SMALL})
    engine = Engine(project, basis=basis)
    with pytest.raises(RequestError, match="not both"):
        parse_request({"face": "face_a", "identity": {"shape": [1]}, "blend": {"face_b": 0.5}})
    with pytest.raises(RequestError, match=r"identity.shape\[0\] must be in"):
        parse_request({"face": "face_a", "identity": {"shape": [9]}})
    with pytest.raises(RequestError, match="3 shape coefficients"):
        engine.render({"face": "face_a", "identity": {"shape": [1, 1, 1]}, **SMALL})
    with pytest.raises(RequestError, match="no age direction"):
        engine.render({"face": "face_a", "identity": {"age": 5}, **SMALL})
    with pytest.raises(RequestError, match=r'facestim face --name NAME --coefficients "shape=1.5,0.5"'):
        save_recipe(engine, {"kind": "design", "name": "x",
                             "recipe": {"face": "face_a", "identity": {"shape": [1.0, 0.5], "sex": 1.0}}})
    assert not (project / "designs" / "x.toml").exists()
    assert engine.basis_info()["k"] == 2 and Engine(project).basis_info() == {"k": 0}


def test_identity_query_parameters():
    q = query_request("face=face_a&identity_shape=0.5,-1&identity_sex=0.2")
    assert parse_request(q).identity == ((0.5, -1.0), 0.2, 0.0)


def test_serve_basis_without_a_fit_is_one_line(project, capsys):
    from pipeline.cli import main

    assert main(["serve", "--project", str(project), "--port", "0", "--basis", "2"]) == 2
    assert "rig basis needs model.usdc" in capsys.readouterr().err
