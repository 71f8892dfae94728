"""One served request's overrides on a stimulus stage (``facestim serve``, :mod:`pipeline.serve`):
defaults authored in the stage's *session* layer, which is cleared first, so nothing of an
earlier request is left and the stimulus layer itself is never changed.

What is authored (prim paths of :mod:`pipeline.usd.stimulus_layer`): the SkelAnimation's
``blendShapeWeights``; each eye's ``xformOp:orient`` (and, for an identity mix, its
``xformOp:translate`` rotation centre); the head's ``points`` (identity mix only); the camera's
``xformOp:transform`` and ``horizontalAperture`` (the image aspect). Defaults in the session layer
are the strongest opinions, so they win over the rig's time samples at every time code.
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Usd, UsdGeom, Vt

from pipeline.usd import stimulus_layer as sl

#: The time code served stages are read and rendered at (the rigs' neutral frame).
TIME = Usd.TimeCode(0)


def neutral_head_points(rig_path) -> np.ndarray:
    """(n, 3) float64 mm: a rig's /Rig/Head points at the earliest time (its neutral head), read
    from the rig file (not from a served stage, whose session layer may hold a mix)."""
    from pipeline.usd.layers import open_stage

    stage = open_stage(rig_path)
    head = UsdGeom.Mesh(stage.GetPrimAtPath(sl.RIG_HEAD))
    return np.asarray(head.GetPointsAttr().Get(Usd.TimeCode.EarliestTime()), np.float64)


def author_request(stage: Usd.Stage, weights: np.ndarray, eyes: dict, camera: np.ndarray, horizontal_aperture: float,
                   points: np.ndarray | None = None, eye_centres: dict | None = None) -> None:
    """Clear the session layer of ``stage`` and author one request (module docstring).

    weights : (n_tokens,) float32 AU weights in the rig's token order; eyes : {'L', 'R'} -> (4,)
    quaternion (w, x, y, z) of each eye (empty: the rig's eyes); camera : (4, 4) row-vector
    camera transform (mm); horizontal_aperture : mm (the vertical one times the image aspect);
    points : (n, 3) mm head points of an identity mix, eye_centres {'L', 'R'} -> (3,) mm with it."""
    session = stage.GetSessionLayer()
    session.Clear()
    with Usd.EditContext(stage, session):
        if points is not None:
            stage.GetPrimAtPath(sl.HEAD).GetAttribute("points").Set(
                Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, np.float32)))
        for side, centre in (eye_centres or {}).items():
            stage.GetPrimAtPath(sl.EYES.AppendChild(f"Eye_{side}")).GetAttribute("xformOp:translate").Set(
                Gf.Vec3d(*(float(v) for v in centre)))
        stage.GetPrimAtPath(sl.ANIMATION).GetAttribute("blendShapeWeights").Set(
            Vt.FloatArray([float(w) for w in np.asarray(weights, np.float32)]))
        for side, quaternion in eyes.items():
            w, x, y, z = (float(v) for v in quaternion)
            stage.GetPrimAtPath(sl.EYES.AppendChild(f"Eye_{side}")).GetAttribute("xformOp:orient").Set(
                Gf.Quatf(w, x, y, z))
        cam = stage.GetPrimAtPath(sl.CAMERA)
        cam.GetAttribute("xformOp:transform").Set(Gf.Matrix4d(*(float(v) for v in np.asarray(camera).ravel())))
        cam.GetAttribute("horizontalAperture").Set(float(horizontal_aperture))
