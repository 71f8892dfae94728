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
from pxr import Usd, UsdGeom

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
    stage.GetSessionLayer().Clear()
    sl.author_overrides(stage, weights=weights, points=points, eye_centres=eye_centres, eye_orients=eyes,
                        camera=camera, horizontal_aperture=horizontal_aperture)
