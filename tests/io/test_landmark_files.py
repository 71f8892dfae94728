"""Landmark files: MeshLab .pp, JSON, CSV readers; the JSON writer; required-landmark checks."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from pipeline.errors import LandmarkError
from pipeline.geometry.landmarks import REQUIRED_LANDMARKS
from pipeline.io.landmark_files import check_required, read_landmark_file, read_landmarks, write_landmarks_json

PP = """<!DOCTYPE PickingPointsFile>
<PickedPoints>
 <DocumentData>
  <DataFileName name="s01.ply"/>
 </DocumentData>
 <point x="-45.0" y="30.0" z="10.0" name="ibug:36" active="1"/>
 <point x="45.0" y="30.0" z="10" name="eye_outer_l"/>
 <point x="-25" y="-30" z="15" name="mouth_corner_r" active="1"/>
 <point x="25" y="-30" z="15" name="ibug:54" active="1"/>
 <point x="0" y="0" z="40" name="nose_top" active="0"/>
 <point x="1" y="2" z="3" name="ibug:60" active="1"/>
</PickedPoints>
"""

FOUR = {"eye_outer_r": [-45.0, 30.0, 10.0], "eye_outer_l": [45.0, 30.0, 10.0],
        "mouth_corner_r": [-25.0, -30.0, 15.0], "mouth_corner_l": [25.0, -30.0, 15.0]}


def test_pp_maps_ibug_names_and_skips_inactive(tmp_path):
    path = tmp_path / "s01.pp"
    path.write_text(PP)
    landmarks, source = read_landmarks(path)
    assert source == "manual"
    assert sorted(landmarks) == ["eye_outer_l", "eye_outer_r", "ibug:60", "mouth_corner_l", "mouth_corner_r"]
    np.testing.assert_array_equal(landmarks["eye_outer_r"], [-45.0, 30.0, 10.0])
    assert landmarks["eye_outer_r"].dtype == np.float64 and landmarks["eye_outer_r"].shape == (3,)
    check_required(landmarks, path)
    result = read_landmark_file(path)
    assert result.units == "unknown"  # .pp files declare no units
    assert read_landmark_file(path, units="cm").landmarks["ibug:60"].tolist() == [10.0, 20.0, 30.0]


def test_json_object_form_with_units_and_source(tmp_path):
    path = tmp_path / "s01.json"
    path.write_text(json.dumps({"landmarks": FOUR, "source": "virtual", "units": "cm"}))
    result = read_landmark_file(path)
    assert result.source == "virtual" and result.units == "mm" and result.declared_units == "cm"
    np.testing.assert_allclose(result.landmarks["mouth_corner_l"], [250.0, -300.0, 150.0])


def test_json_list_forms(tmp_path):
    items = [{"name": n, "x": p[0], "y": p[1], "z": p[2]} for n, p in FOUR.items()]
    path = tmp_path / "a.json"
    path.write_text(json.dumps(items))
    landmarks, source = read_landmarks(path, units="mm")
    assert source == "manual" and set(landmarks) == set(FOUR)
    path.write_text(json.dumps({"landmarks": items, "source": "automatic"}))
    assert read_landmarks(path)[1] == "automatic"


def test_csv(tmp_path):
    path = tmp_path / "s01.csv"
    path.write_text("# units m\nname, x, y, z\n" + "".join(f"{n},{p[0]},{p[1]},{p[2]}\n" for n, p in FOUR.items())
                    + "ibug:33,0,0,0.05\n")
    landmarks, _ = read_landmarks(path)
    np.testing.assert_allclose(landmarks["subnasale"], [0, 0, 50.0])  # ibug:33 -> subnasale, m -> mm
    np.testing.assert_allclose(landmarks["eye_outer_l"], [45000.0, 30000.0, 10000.0])


def test_write_landmarks_json_round_trip_sorted_deterministic(tmp_path):
    marks = {k: np.array(v) for k, v in reversed(list(FOUR.items()))}
    marks["ibug:40"] = np.array([0.1, -0.0, 1e-7])
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    write_landmarks_json(a, marks, "virtual")
    write_landmarks_json(b, dict(sorted(marks.items())), "virtual")
    assert a.read_bytes() == b.read_bytes()
    doc = json.loads(a.read_text())
    assert list(doc["landmarks"]) == sorted(marks) and doc["units"] == "mm" and doc["source"] == "virtual"
    landmarks, source = read_landmarks(a)
    assert source == "virtual"
    for name, value in marks.items():
        np.testing.assert_array_equal(landmarks[name], value)


def test_write_landmarks_json_rejects_bad_input(tmp_path):
    with pytest.raises(LandmarkError, match="unknown landmark 'nose_top'"):
        write_landmarks_json(tmp_path / "x.json", {"nose_top": [0, 0, 0]}, "manual")
    with pytest.raises(LandmarkError, match="unknown landmark source 'guess'"):
        write_landmarks_json(tmp_path / "x.json", FOUR, "guess")
    with pytest.raises(LandmarkError, match="non-finite"):
        write_landmarks_json(tmp_path / "x.json", {"chin": [0, np.nan, 0]}, "manual")
    assert not (tmp_path / "x.json").exists()


def test_missing_required_landmark(tmp_path):
    path = tmp_path / "s01.json"
    three = {k: v for k, v in FOUR.items() if k != "mouth_corner_l"}
    path.write_text(json.dumps({"landmarks": three}))
    landmarks, _ = read_landmarks(path)
    with pytest.raises(LandmarkError, match=r"s01\.json: missing landmark 'mouth_corner_l'"):
        check_required(landmarks, path)
    with pytest.raises(LandmarkError, match="missing landmarks 'eye_outer_r', 'eye_outer_l', 'mouth_corner_r', "
                                            "'mouth_corner_l'"):
        check_required({}, path)
    assert REQUIRED_LANDMARKS[-1] == "mouth_corner_l"


def test_unknown_landmark_name_mentions_vocabulary(tmp_path):
    path = tmp_path / "s01.csv"
    path.write_text("name,x,y,z\nnose_top,0,0,1\n")
    with pytest.raises(LandmarkError, match=r"s01\.csv: unknown landmark 'nose_top' \(did you mean 'nose_tip'\? "
                                            r"names come from the canonical vocabulary .*CANONICAL_LANDMARKS"):
        read_landmarks(path)
    path.write_text("name,x,y,z\nibug:68,0,0,1\n")
    with pytest.raises(LandmarkError, match="unknown landmark 'ibug:68'"):
        read_landmarks(path)


def _pp(points):
    return "<PickedPoints>" + "".join(f'<point x="{x}" y="{y}" z="{z}" name="{n}"/>' for n, (x, y, z) in points) \
        + "</PickedPoints>"


def _json(points):
    return json.dumps([{"name": n, "x": x, "y": y, "z": z} for n, (x, y, z) in points])


def _csv(points):
    return "name,x,y,z\n" + "".join(f"{n},{x},{y},{z}\n" for n, (x, y, z) in points)


@pytest.mark.parametrize("suffix, write", [(".pp", _pp), (".json", _json), (".csv", _csv)])
def test_same_point_named_twice_with_identical_positions_is_kept_once(tmp_path, suffix, write):
    path = tmp_path / f"s001{suffix}"
    # ibug:36 is eye_outer_r; the second copy differs by less than LANDMARK_DUPLICATE_TOLERANCE (1e-6)
    path.write_text(write([("ibug:36", (1, 2, 3)), ("eye_outer_r", (1, 2, 3.0000005)), ("chin", (0, -5, 1)),
                           ("chin", (0, -5, 1))]))
    result = read_landmark_file(path, units="cm")
    assert sorted(result.landmarks) == ["chin", "eye_outer_r"]
    np.testing.assert_array_equal(result.landmarks["eye_outer_r"], [10.0, 20.0, 30.0])  # first kept, cm -> mm


def test_duplicate_tolerance_compares_raw_file_numbers(tmp_path):
    # 1e-6 of the file's unit (here m), not of mm: 4e-7 m apart is the same point although it is 4e-4 mm
    path = tmp_path / "s001.csv"
    path.write_text("# units m\n" + _csv([("ibug:36", (1, 2, 3)), ("eye_outer_r", (1, 2, 3.0000004))]))
    assert read_landmark_file(path).landmarks["eye_outer_r"].tolist() == [1000.0, 2000.0, 3000.0]
    path.write_text("# units m\n" + _csv([("ibug:36", (1, 2, 3)), ("eye_outer_r", (1, 2, 3.000002))]))
    with pytest.raises(LandmarkError, match=r"ibug:36 \(1, 2, 3\) and eye_outer_r \(1, 2, 3\.000002\)"):
        read_landmark_file(path)


@pytest.mark.parametrize("suffix, write", [(".pp", _pp), (".json", _json), (".csv", _csv)])
def test_same_point_named_twice_with_different_positions_names_both(tmp_path, suffix, write):
    path = tmp_path / f"s001{suffix}"
    path.write_text(write([("ibug:36", (1, 2, 3)), ("eye_outer_r", (1, 2, 3.5))]))
    with pytest.raises(LandmarkError, match=rf"s001\{suffix}: landmark 'eye_outer_r' given twice with different "
                                            r"positions: ibug:36 \(1, 2, 3\) and eye_outer_r \(1, 2, 3\.5\)$"):
        read_landmarks(path)
    path.write_text(write([("chin", (0, 0, 0)), ("chin", (1, 1, 1))]))
    with pytest.raises(LandmarkError, match=r"landmark 'chin' given twice with different positions: "
                                            r"chin \(0, 0, 0\) and chin \(1, 1, 1\)$"):
        read_landmarks(path)


def test_write_landmarks_json_same_point_twice(tmp_path):
    path = tmp_path / "x.json"
    write_landmarks_json(path, {**FOUR, "ibug:36": FOUR["eye_outer_r"]}, "manual")
    assert sorted(json.loads(path.read_text())["landmarks"]) == sorted(FOUR)
    with pytest.raises(LandmarkError, match=r"landmark 'eye_outer_r' given twice with different positions: "
                                            r"eye_outer_r \(-45, 30, 10\) and ibug:36 \(-45, 30, 11\)"):
        write_landmarks_json(path, {**FOUR, "ibug:36": [-45, 30, 11]}, "manual")


def test_malformed_files(tmp_path):
    pp = tmp_path / "a.pp"
    pp.write_text("<PickedPoints><point x='1' y='2' z='3' name='chin'></PickedPoints>")
    with pytest.raises(LandmarkError, match=r"a\.pp: malformed XML: mismatched tag: line 1"):
        read_landmarks(pp)
    pp.write_text("<PickedPoints><point x='1' z='3' name='chin'/></PickedPoints>")
    with pytest.raises(LandmarkError, match="landmark 'chin' lacks attribute 'y'"):
        read_landmarks(pp)
    pp.write_text("<Other/>")
    with pytest.raises(LandmarkError, match="not a MeshLab PickedPoints file"):
        read_landmarks(pp)
    js = tmp_path / "a.json"
    js.write_text('{"landmarks": {"chin": [1, 2, 3],}}')
    with pytest.raises(LandmarkError, match=r"a\.json: malformed JSON: Expecting property name"):
        read_landmarks(js)
    js.write_text('{"landmarks": {"chin": [1, 2]}}')
    with pytest.raises(LandmarkError, match="landmark 'chin' .* must have 3 coordinates"):
        read_landmarks(js)
    js.write_text('{"points": {}}')
    with pytest.raises(LandmarkError, match="JSON object has no 'landmarks' key"):
        read_landmarks(js)
    csv_path = tmp_path / "a.csv"
    csv_path.write_text("label,x,y,z\nchin,1,2,3\n")
    with pytest.raises(LandmarkError, match=r"malformed CSV: header 'label,x,y,z' lacks column 'name'"):
        read_landmarks(csv_path)
    csv_path.write_text("name,x,y,z\nchin,1,2\n")
    with pytest.raises(LandmarkError, match="malformed CSV: line 2 has 3 fields, the header 4"):
        read_landmarks(csv_path)
    csv_path.write_text("name,x,y,z\nchin,1,two,3\n")
    with pytest.raises(LandmarkError, match=r"landmark 'chin' \(line 2\) has a non-numeric coordinate"):
        read_landmarks(csv_path)


def test_empty_and_unsupported_files(tmp_path):
    path = tmp_path / "e.pp"
    path.write_text("")
    with pytest.raises(LandmarkError, match=r"e\.pp: empty file"):
        read_landmarks(path)
    path = tmp_path / "e.txt"
    path.write_text("chin 1 2 3")
    with pytest.raises(LandmarkError, match=r"unsupported landmark file type '\.txt'"):
        read_landmarks(path)
    path = tmp_path / "none.json"
    path.write_text('{"landmarks": {}}')
    with pytest.raises(LandmarkError, match="file holds no landmarks"):
        read_landmarks(path)


def test_non_finite_landmark(tmp_path):
    path = tmp_path / "s01.pp"
    path.write_text("<PickedPoints><point x='1' y='nan' z='3' name='chin'/></PickedPoints>")
    with pytest.raises(LandmarkError, match=r"s01\.pp: landmark 'chin' has non-finite coordinates \(1, nan, 3\)"):
        read_landmarks(path)
    path = tmp_path / "s01.json"
    path.write_text('{"landmarks": {"chin": [Infinity, 0, 0]}}')
    with pytest.raises(LandmarkError, match="landmark 'chin' has non-finite coordinates"):
        read_landmarks(path)


def test_units_argument_vs_file_declaration(tmp_path, caplog):
    path = tmp_path / "s01.json"
    path.write_text(json.dumps({"landmarks": {"chin": [1, 2, 3]}, "units": "cm"}))
    with caplog.at_level(logging.WARNING):
        result = read_landmark_file(path, units="mm")
    np.testing.assert_allclose(result.landmarks["chin"], [10, 20, 30])  # the file's declaration wins
    assert "declares units 'cm'" in caplog.text and result.notes
    path.write_text(json.dumps({"landmarks": {"chin": [1, 2, 3]}, "units": "parsec"}))
    with pytest.raises(LandmarkError, match="unknown units in landmark file 'parsec'"):
        read_landmarks(path)
