"""pipeline.geometry.viewpoint.head_centre: the framing centre leaves the neck out (a known
head: a sphere on a neck cylinder, the answer worked out by hand)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry.viewpoint import CHIN_FRONT_MM, head_centre


def _head_on_a_neck():
    """A sphere (r 90 mm, centre (0, 40, -60)) and a neck cylinder (r 50 mm, axis x = 0, z = -60,
    y from -120 to -20) as (n, 3) points; eyes at (+-31, 40, 10)."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20000, 3))
    sphere = np.array([0.0, 40.0, -60.0]) + 90.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    sphere = np.vstack([sphere, [0.0, 130.0, -60.0]])  # the crown exactly
    a, y = rng.uniform(0, 2 * np.pi, 5000), rng.uniform(-120, -20, 5000)
    neck = np.c_[50 * np.sin(a), y, -60 + 50 * np.cos(a)]
    return np.vstack([sphere, neck]), {"L": (31.0, 40.0, 10.0), "R": (-31.0, 40.0, 10.0)}


def test_head_centre_is_the_chin_to_crown_box_without_the_neck():
    points, eyes = _head_on_a_neck()
    centre = head_centre(points, eyes)
    # the chin: the sphere's lowest point more than CHIN_FRONT_MM in front of the eyes (z > 18):
    # z + 60 > 78 on the sphere -> y >= 40 - sqrt(90^2 - 78^2)
    chin = 40 - np.sqrt(90**2 - (10 + CHIN_FRONT_MM + 60) ** 2)
    assert centre[1] == pytest.approx((chin + 130) / 2, abs=0.5)
    assert centre[0] == 0 and centre[2] == pytest.approx(-60, abs=0.5)
    # the whole bounding box (with the neck) would sit 58 mm lower
    assert head_centre(points)[1] == pytest.approx(5, abs=0.5)
