"""Interchange with Blender: its USD importer (PyPI bpy 5.0.1, in its own cached venv because it
pins numpy<2) reads model.usdc's blend shapes as shape keys named after the mesh's
``skel:blendShapes`` tokens, with the offsets we wrote; a rig (issue 8) with its AU shape keys,
albedo and animated weights; and a rig with eyes as the rig stage writes it, with a fixation
sequence authored on it (issue 9): shape keys, lids and AU weights per frame, the eyes' world
matrices through the saccades (Blender drives them from the file by a Transform Cache
constraint), and what the skin, iris and cornea materials become."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from pipeline.assets.anny import cache_dir
from pipeline.geometry.layout import GridLayout
from pipeline.model.pca import TrainingSet, fit_morphable_model
from pipeline.usd.model_layer import shape_token, write_model_layer
from tests.synthetic_faces import synthetic_training_faces
from tests.usd.test_gaze_layer import rig_with_eyes  # noqa: F401  (a fixture: the generic head with eyes)

BPY_VERSION = "5.0.1"
SMALL = GridLayout(patch_rows=2, patch_cols=2, grid_rows=6, grid_cols=5)

_SCRIPT = textwrap.dedent("""
    import bpy, json, sys
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=sys.argv[-1])
    out = {}
    for ob in bpy.data.objects:
        if ob.type == "MESH" and ob.data.shape_keys:
            blocks = ob.data.shape_keys.key_blocks
            out[ob.name] = {"keys": [k.name for k in blocks],
                            "co": [[list(v.co) for v in k.data] for k in blocks]}
    print("RESULT" + json.dumps(out))
""")


@pytest.fixture(scope="session")
def blender_python():
    """The Python of a venv with bpy (created once under the facestim cache folder)."""
    venv = cache_dir(None) / f"bpy-{BPY_VERSION}"
    python = venv / "bin" / "python"
    check = [str(python), "-c", "import bpy"]
    if not python.exists() or subprocess.run(check, capture_output=True).returncode != 0:
        steps = [[sys.executable, "-m", "venv", str(venv)],
                 [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", f"bpy=={BPY_VERSION}"]]
        for step in steps:
            result = subprocess.run(step, capture_output=True, text=True, timeout=900)
            if result.returncode != 0:
                pytest.skip(f"bpy=={BPY_VERSION} could not be installed into {venv}: "
                            f"{(result.stderr or result.stdout).strip().splitlines()[-1:]}")
    return python


def test_blender_reads_the_blend_shapes_as_shape_keys_named_by_token(blender_python, tmp_path):
    points, colors, subjects, sex, age = synthetic_training_faces(SMALL, 3, 3, seed=1)
    model = fit_morphable_model(TrainingSet(points, colors, SMALL, subjects, sex, age), variance=None)
    path = write_model_layer(tmp_path / "model.usdc", model)
    result = subprocess.run([str(blender_python), "-c", _SCRIPT, "--", str(path)], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    (line,) = [l for l in result.stdout.splitlines() if l.startswith("RESULT")]
    meshes = json.loads(line[len("RESULT"):])
    assert list(meshes) == ["Face"]
    face = meshes["Face"]
    tokens = [shape_token(k) for k in range(model.shape.n_components)]
    assert face["keys"] == ["Basis", *tokens]
    basis = np.array(face["co"][0])
    np.testing.assert_allclose(basis, model.mean_face()[0], atol=1e-4)
    for k, co in enumerate(face["co"][1:]):
        np.testing.assert_allclose(np.array(co) - basis, model.shape.scaled_components[k].reshape(-1, 3), atol=1e-4)


_RIG_SCRIPT = textwrap.dedent("""
    import bpy, json, sys
    import numpy as np
    rig, out, frames = sys.argv[-3], sys.argv[-2], json.loads(sys.argv[-1])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=rig)
    (ob,) = [o for o in bpy.data.objects if o.type == "MESH"]
    blocks = ob.data.shape_keys.key_blocks
    m = np.array(ob.matrix_world, np.float64)
    co = np.zeros(len(ob.data.vertices) * 3, np.float32)
    world = []
    for k in blocks:
        k.data.foreach_get("co", co)
        world.append(co.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3])
    np.save(out, np.stack(world))
    material = ob.data.materials[0] if ob.data.materials else None
    base = None
    if material is not None and material.use_nodes:
        (bsdf,) = [n for n in material.node_tree.nodes if n.type == "BSDF_PRINCIPLED"]
        links = bsdf.inputs["Base Color"].links
        if links and links[0].from_node.type == "TEX_IMAGE" and links[0].from_node.image:
            image = links[0].from_node.image
            base = {"file": bpy.path.abspath(image.filepath), "size": list(image.size),
                    "colorspace": image.colorspace_settings.name}
    scene = bpy.context.scene
    values = {}
    for f in frames:
        scene.frame_set(f)
        values[str(f)] = {k.name: k.value for k in blocks[1:]}
    print("RESULT" + json.dumps({"object": ob.name, "keys": [k.name for k in blocks], "base_color": base,
                                 "range": [scene.frame_start, scene.frame_end], "values": values}))
""")


def test_blender_imports_the_rig_with_au_shape_keys_and_the_albedo(blender_python, anny, tmp_path):
    """rig.usdc of the CC0 default head: Blender 5 names the shape keys after the AU tokens, puts
    each at facestim's weight-1 positions (after its unit and axis conversion: metres, Z up) within
    1e-3 mm, plays the animation's weights at the same frames, and gives the material a base-colour
    image texture (sRGB)."""
    from pipeline.assets.expression import load_expression_model
    from pipeline.model.facs import Envelope, Timeline
    from pipeline.model.rig import RigHead, evaluate_rig
    from pipeline.usd.rig_layer import texture_path, write_rig_layer
    from tests.usd.test_rig_layer import procedural_png

    head = RigHead.from_expression_model(load_expression_model(None))
    animation = Timeline.from_expression("6D+12E", Envelope(0.1, 0.4, 0.6, 0.9)).usd_time_samples(30, 1.0, head.tokens)
    png = procedural_png(128)
    path = write_rig_layer(tmp_path / "rig.usdc", head, png, animation, fps=30)
    frames = [0, 6, 15, 30]
    out = tmp_path / "keys.npy"
    result = subprocess.run([str(blender_python), "-c", _RIG_SCRIPT, "--", str(path), str(out), json.dumps(frames)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    (line,) = [l for l in result.stdout.splitlines() if l.startswith("RESULT")]
    info = json.loads(line[len("RESULT"):])
    assert info["keys"] == ["Basis", *head.tokens]
    # facestim: mm, Y up; Blender: metres, Z up -- (x, y, z) mm -> (x, -z, y) / 1000 m
    to_blender = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    keys_mm = np.load(out) * 1000.0
    np.testing.assert_allclose(keys_mm[0], head.vertices.astype(np.float64) @ to_blender.T, rtol=0, atol=1e-3)
    for j, token in enumerate(head.tokens):
        expected = evaluate_rig(head, {token: 1.0}) @ to_blender.T
        assert np.abs(keys_mm[j + 1] - expected).max() <= 1e-3, token
    assert info["base_color"] is not None, "the material has no image texture on Principled BSDF Base Color"
    assert info["base_color"]["file"] == str(texture_path(path)) and info["base_color"]["size"] == [128, 128]
    assert info["base_color"]["colorspace"] == "sRGB"
    # time code k is Blender frame k; Blender keeps its own scene frame rate (24 here): its importer
    # sets the frame range but has no option to take the stage's timeCodesPerSecond
    assert info["range"] == [0, 30]
    for f in frames:
        for token, weight in zip(head.tokens, animation[float(f)]):
            assert info["values"][str(f)][token] == pytest.approx(float(weight), abs=1e-6), (f, token)


# --------------------------------------------------------------------------- the rig with eyes and gaze

_EYES_SCRIPT = textwrap.dedent("""
    import bpy, json, sys
    import numpy as np
    rig, out, frames = sys.argv[-3], sys.argv[-2], json.loads(sys.argv[-1])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=rig)
    scene = bpy.context.scene

    def world(ob, co=None):
        m = np.array(ob.matrix_world, np.float64)
        if co is None:
            co = np.zeros(len(ob.data.vertices) * 3, np.float32)
            ob.data.vertices.foreach_get("co", co)
        return co.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]

    head = bpy.data.objects["Head"]
    blocks = head.data.shape_keys.key_blocks
    co = np.zeros(len(head.data.vertices) * 3, np.float32)
    keys = []
    for k in blocks:
        k.data.foreach_get("co", co)
        keys.append(world(head, co))
    eyes = {s: bpy.data.objects["Eye_" + s] for s in "LR"}
    irises = {s: [c for c in eyes[s].children if c.type == "MESH" and c.data.materials
                  and c.data.materials[0].name == "Iris_" + s][0] for s in "LR"}
    matrices, iris_world, values = [], [], {}
    for f in frames:
        scene.frame_set(f)
        matrices.append([np.array(eyes[s].matrix_world, np.float64) for s in "LR"])
        iris_world.append([world(irises[s]) for s in "LR"])
        values[str(f)] = [k.value for k in blocks[1:]]
    np.savez(out, keys=np.stack(keys), matrices=np.array(matrices), iris=np.array(iris_world))

    def socket(node, name):
        s = node.inputs[name]
        link = s.links[0].from_node if s.links else None
        image = link.image if link is not None and link.type == "TEX_IMAGE" else None
        value = s.default_value
        return {"value": list(value) if hasattr(value, "__len__") else value,
                "image": None if image is None else {"file": bpy.path.abspath(image.filepath),
                                                     "colorspace": image.colorspace_settings.name}}

    materials = {}
    for m in bpy.data.materials:
        (bsdf,) = [n for n in m.node_tree.nodes if n.type == "BSDF_PRINCIPLED"]
        materials[m.name] = {"render_method": m.surface_render_method, **{
            name: socket(bsdf, name) for name in ("Base Color", "Alpha", "IOR", "Roughness", "Transmission Weight")}}
    objects = {o.name: {"type": o.type, "parent": o.parent.name if o.parent else None,
                        "materials": [m.name for m in o.data.materials] if o.type == "MESH" else [],
                        "vertices": len(o.data.vertices) if o.type == "MESH" else 0,
                        "constraints": [c.type for c in o.constraints],
                        "cache": [c.object_path for c in o.constraints if c.type == "TRANSFORM_CACHE"]}
               for o in bpy.data.objects}
    print("RESULT" + json.dumps({"keys": [k.name for k in blocks], "values": values, "objects": objects,
                                 "materials": materials, "range": [scene.frame_start, scene.frame_end],
                                 "scene_fps": scene.render.fps / scene.render.fps_base}))
""")

#: Blender frames sampled: still, during both saccades (gaze changing every frame), the held
#: fixations and past the gaze's last sample (the AU clip runs to frame 30).
EYE_FRAMES = [0, 5, 9, 10, 11, 12, 15, 21, 22, 23, 24, 26, 30]
#: facestim: mm, Y up; Blender: metres, Z up -- (x, y, z) mm -> (x, -z, y) / 1000 m
TO_BLENDER = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
KEY_TOLERANCE_MM = 1e-3
ANGLE_TOLERANCE_RAD = 1e-4


@pytest.fixture(scope="module")
def gaze_rig(rig_with_eyes, tmp_path_factory):  # noqa: F811  (the fixture imported above)
    """A rig with eyes written as the rig stage writes it (write_rig_layer with the RigEyes of
    fit_rig_eyes: head without eyeball helpers, /Rig/Eyes, eye materials, iris textures, gaze
    straight ahead), an AU clip (happiness, a blink), then a fixation sequence authored on the file
    as ``facestim gaze --sequence`` does (author_gaze: saccades as orient samples, lids on the
    AU timeline). Returns (path, head)."""
    from pipeline.model.facs import Envelope, Timeline
    from pipeline.usd import gaze_layer as gl
    from pipeline.usd.rig_layer import write_rig_layer
    from tests.usd.test_rig_layer import procedural_png

    head, eyes = rig_with_eyes
    clip = (Timeline.from_expression("6D+12E", Envelope(0.1, 0.4, 0.6, 0.9))
            + Timeline.from_expression("45E", Envelope(0.3, 0.35, 0.4, 0.5))).usd_time_samples(30, 1.0, head.tokens)
    path = write_rig_layer(tmp_path_factory.mktemp("gaze_rig") / "rig.usdc", head, procedural_png(128), clip, fps=30,
                           eyes=eyes)
    poses = gl.read_gaze(path, 0)
    cyclopean = 0.5 * (poses["L"].centre + poses["R"].centre)
    fixations = [(0.0, cyclopean + [0.0, 0.0, 1000.0]), (0.3, cyclopean + [250.0, -150.0, 500.0]),
                 (0.7, cyclopean + [-300.0, 200.0, 800.0])]
    gl.author_gaze(path, fixations=fixations, fps=30, times=[0])
    return path, head


@pytest.fixture(scope="module")
def blender_gaze_rig(blender_python, gaze_rig, tmp_path_factory):
    """What Blender 5 makes of the gaze rig: (info dict, arrays npz)."""
    path, _ = gaze_rig
    out = tmp_path_factory.mktemp("blender") / "eyes.npz"
    result = subprocess.run([str(blender_python), "-c", _EYES_SCRIPT, "--", str(path), str(out),
                             json.dumps(EYE_FRAMES)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    (line,) = [l for l in result.stdout.splitlines() if l.startswith("RESULT")]
    return json.loads(line[len("RESULT"):]), np.load(out)


def _usd_world(path, prim_path, frames):
    """(len(frames), 4, 4) local-to-world of ``prim_path`` by UsdGeom.XformCache at time code f,
    column-vector convention (p_world = M @ [p, 1]), mm."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    prim = stage.GetPrimAtPath(prim_path)
    return np.array([np.array(UsdGeom.XformCache(Usd.TimeCode(f)).GetLocalToWorldTransform(prim)).T
                     for f in frames])


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (rad) of the rotation taking the 3x3 rotation ``a`` to ``b`` (atan2 of the skew
    and trace parts: accurate near zero, where acos of the trace is not)."""
    d = a.T @ b
    skew = np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]])
    return float(np.arctan2(0.5 * np.linalg.norm(skew), 0.5 * (np.trace(d) - 1.0)))


def test_blender_imports_the_eyes_as_xforms_driven_by_the_usd_file(blender_gaze_rig, gaze_rig):
    """The prim hierarchy survives: Rig > Head (no eyeball helpers) and Rig > Eyes > Eye_L|R, each
    an Empty whose transform is a Transform Cache constraint reading the USD prim (so the gaze
    animation is read from rig.usdc at every frame, not baked), with its four meshes as children.
    Blender needs unique object names: the right eye's meshes become "Iris.001", ...; the parent
    tells the eyes apart."""
    from pxr import Usd, UsdGeom

    path, head = gaze_rig
    info, _ = blender_gaze_rig
    objects = info["objects"]
    assert objects["Head"]["parent"] == "Rig" and objects["Head"]["vertices"] == head.n_vertices
    assert objects["Head"]["materials"] == ["Skin"] and objects["Eyes"]["parent"] == "Rig"
    stage = Usd.Stage.Open(str(path))
    for side in "LR":
        eye = objects[f"Eye_{side}"]
        assert eye["type"] == "EMPTY" and eye["parent"] == "Eyes"
        assert eye["cache"] == [f"/Rig/Eyes/Eye_{side}"]
        parts = {name: o for name, o in objects.items() if o["parent"] == f"Eye_{side}"}
        expected = {"Sclera": ["Sclera"], "Iris": [f"Iris_{side}"], "Pupil": ["Pupil"], "Cornea": ["Cornea"]}
        assert sorted(o["materials"][0] for o in parts.values()) == sorted(m[0] for m in expected.values())
        for name, o in parts.items():
            part = name.split(".")[0]
            assert o["type"] == "MESH" and o["materials"] == expected[part]
            points = UsdGeom.Mesh(stage.GetPrimAtPath(f"/Rig/Eyes/Eye_{side}/{part}")).GetPointsAttr().Get()
            assert o["vertices"] == len(points), (side, part)


def test_blender_shape_keys_are_the_stage_rigs_blend_shapes(blender_gaze_rig, gaze_rig):
    """(a) The head's shape keys, at weight 1, lie on facestim's posed head (after Blender's unit
    and axis conversion) within 1e-3 mm, for every AU of the rig with eyes."""
    from pipeline.model.rig import evaluate_rig

    _, head = gaze_rig
    info, arrays = blender_gaze_rig
    assert info["keys"] == ["Basis", *head.tokens]
    keys_mm = arrays["keys"] * 1000.0
    worst = np.abs(keys_mm[0] - head.vertices.astype(np.float64) @ TO_BLENDER.T).max()
    for j, token in enumerate(head.tokens):
        error = np.abs(keys_mm[j + 1] - evaluate_rig(head, {token: 1.0}) @ TO_BLENDER.T).max()
        assert error <= KEY_TOLERANCE_MM, token
        worst = max(worst, error)
    assert worst <= KEY_TOLERANCE_MM


def test_blender_plays_the_au_clip_and_the_gaze_lids_on_one_timeline(blender_gaze_rig, gaze_rig):
    """(b) The animated shape-key values at each sampled frame equal the SkelAnimation's weights at
    that time code -- the AU clip with the lids author_gaze combined into it (they do move:
    AU64 while looking down, AU05 while looking up, the blink on top). Time code k is Blender
    frame k for the shape keys as for the eyes' Transform Cache (test below), so lids and eyes stay
    in step; Blender keeps its scene rate (24 fps), it does not take timeCodesPerSecond (30)."""
    from pipeline.usd.rig_layer import read_rig_layer

    path, head = gaze_rig
    info, _ = blender_gaze_rig
    animation = read_rig_layer(path).animation
    assert info["range"] == [0, 30] and info["scene_fps"] == 24.0
    for f in EYE_FRAMES:
        np.testing.assert_allclose(info["values"][str(f)], animation[float(f)], rtol=0, atol=1e-6, err_msg=str(f))
    column = {t: j for j, t in enumerate(head.tokens)}
    assert animation[15.0][column["AU64_L"]] > 0.2 and animation[26.0][column["AU05_L"]] > 0.1
    assert animation[0.0][column["AU64_L"]] == 0.0 and max(animation[t][column["AU45"]] for t in animation) == 1.0


def test_blender_eye_transforms_follow_the_gaze_animation(blender_gaze_rig, gaze_rig):
    """(c) Each eye Empty's world matrix at each sampled frame -- still, mid-saccade, held, after
    the last gaze sample -- equals UsdGeom.XformCache's at that time code after the conversion
    (translation within 1e-3 mm, rotation within 1e-4 rad, no scale but the 1/1000 of metres), and
    the iris vertices in world space follow it; the gaze really moves (> 10 deg between frames)."""
    from pxr import Usd, UsdGeom

    path, _ = gaze_rig
    _, arrays = blender_gaze_rig
    stage = Usd.Stage.Open(str(path))
    for k, side in enumerate("LR"):
        usd = _usd_world(path, f"/Rig/Eyes/Eye_{side}", EYE_FRAMES)
        iris_usd = _usd_world(path, f"/Rig/Eyes/Eye_{side}/Iris", EYE_FRAMES)
        local = np.array(UsdGeom.Mesh(stage.GetPrimAtPath(f"/Rig/Eyes/Eye_{side}/Iris")).GetPointsAttr().Get(),
                         np.float64)
        rotations = []
        for i, f in enumerate(EYE_FRAMES):
            blender = arrays["matrices"][i, k] * np.r_[np.full(3, 1000.0), 1.0][:, None]   # rows in mm
            rotation = TO_BLENDER @ usd[i, :3, :3]
            assert np.abs(blender[:3, 3] - TO_BLENDER @ usd[i, :3, 3]).max() <= KEY_TOLERANCE_MM, (side, f)
            assert _angle(rotation, blender[:3, :3]) <= ANGLE_TOLERANCE_RAD, (side, f)
            np.testing.assert_allclose(np.linalg.norm(blender[:3, :3], axis=0), 1.0, atol=1e-6)
            iris = (local @ iris_usd[i, :3, :3].T + iris_usd[i, :3, 3]) @ TO_BLENDER.T
            assert np.abs(arrays["iris"][i, k] * 1000.0 - iris).max() <= KEY_TOLERANCE_MM, (side, f)
            rotations.append(rotation)
        assert max(_angle(rotations[0], r) for r in rotations) > np.radians(10.0)


def test_blender_materials_of_skin_and_eyes(blender_gaze_rig, gaze_rig):
    """(d) Skin's Base Color is the albedo PNG and each iris's its iris PNG (sRGB); sclera and pupil
    keep their colours. The cornea (UsdPreviewSurface opacity 0, ior 1.376) becomes a Principled
    BSDF with Alpha 0, IOR 1.376, Transmission 0 and the Blended render method: Blender reads
    opacity as alpha coverage, so its cornea is invisible, not a refracting dielectric (our
    renderer makes it one); set Alpha 1 and Transmission Weight 1 in Blender to refract."""
    from pipeline.usd import gaze_layer as gl
    from pipeline.usd.rig_layer import texture_path

    path, _ = gaze_rig
    info, _ = blender_gaze_rig
    m = info["materials"]
    assert m["Skin"]["Base Color"]["image"] == {"file": str(texture_path(path)), "colorspace": "sRGB"}
    for side in "LR":
        assert m[f"Iris_{side}"]["Base Color"]["image"] == {"file": str(gl.iris_texture_path(path, side)),
                                                           "colorspace": "sRGB"}
    np.testing.assert_allclose(m["Sclera"]["Base Color"]["value"][:3], gl.SCLERA_COLOUR, atol=1e-6)
    np.testing.assert_allclose(m["Pupil"]["Base Color"]["value"][:3], gl.PUPIL_COLOUR, atol=1e-6)
    cornea = m["Cornea"]
    assert cornea["Alpha"]["value"] == 0.0 and cornea["IOR"]["value"] == pytest.approx(1.376, abs=1e-6)
    assert cornea["Roughness"]["value"] == 0.0 and cornea["Transmission Weight"]["value"] == 0.0
    assert cornea["render_method"] == "BLENDED"
