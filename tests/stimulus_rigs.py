"""Two small rigs on the generic (anny) model in a project folder, for the stimulus-stage and
batch tests: no cohort, no fit, no build -- the rig layer written directly."""

from __future__ import annotations

import io
from dataclasses import replace
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.project import Project

IDENTITIES = ("face_a", "face_b")


def skin_png(size: int = 32, seed: int = 0) -> bytes:
    """A seeded skin-tone sRGB PNG (albedo texture)."""
    rng = np.random.default_rng(seed)
    rgb = np.clip(np.array([0.8, 0.6, 0.5]) + rng.normal(0, 0.03, (size, size, 3)), 0, 1)
    buffer = io.BytesIO()
    Image.fromarray((rgb * 255).round().astype(np.uint8), "RGB").save(buffer, "PNG")
    return buffer.getvalue()


def make_rigs(root: Path) -> Project:
    """faces/face_a/rig.usdc (the generic head) and faces/face_b/rig.usdc (5 % wider) under ``root``."""
    from pipeline.assets.expression import load_expression_model
    from pipeline.model.rig import RigHead
    from pipeline.usd.rig_layer import write_rig_layer

    project = Project(root)
    head = RigHead.from_expression_model(load_expression_model(None))
    wide = replace(head, vertices=(head.vertices * np.array([1.05, 1.0, 1.0], np.float32)).astype(np.float32))
    for identity, rig, seed in zip(IDENTITIES, (head, wide), (0, 1)):
        write_rig_layer(project.rig_layer(identity), rig, skin_png(seed=seed))
    return project


#: Eye rotation centres of the test rigs (head frame, mm), the contract's /Rig/Eyes layout.
EYE_CENTRES = {"L": (32.0, 38.0, -12.0), "R": (-32.0, 38.0, -12.0)}


def add_eyes(rig_path: Path, offset: float = 0.0) -> None:
    """Give a rig the eye prims of the rig contract (issue 9): /Rig/Eyes/Eye_L, Eye_R Xforms with
    xformOp:translate (rotation centre) and a time-sampled xformOp:orient (identity), each with a
    small sphere so a render shows them. ``offset`` widens the eyes (mm per side)."""
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.Open(str(rig_path))
    UsdGeom.Xform.Define(stage, "/Rig/Eyes")
    for side, centre in EYE_CENTRES.items():
        eye = UsdGeom.Xform.Define(stage, f"/Rig/Eyes/Eye_{side}")
        x = centre[0] + (offset if centre[0] > 0 else -offset)
        eye.AddTranslateOp().Set(Gf.Vec3d(x, centre[1], centre[2]))
        eye.AddOrientOp().Set(Gf.Quatf(1, 0, 0, 0), Usd.TimeCode(0))
        ball = UsdGeom.Sphere.Define(stage, f"/Rig/Eyes/Eye_{side}/Ball")
        ball.CreateRadiusAttr(12.0)
    stage.GetRootLayer().Save()
