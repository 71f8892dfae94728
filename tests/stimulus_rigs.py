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
