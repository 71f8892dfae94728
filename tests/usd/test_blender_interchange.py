"""Interchange with Blender: its USD importer (PyPI bpy 5.0.1, in its own cached venv because it
pins numpy<2) reads model.usdc's blend shapes as shape keys named after the mesh's
``skel:blendShapes`` tokens, with the offsets we wrote."""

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
