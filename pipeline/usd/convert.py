"""numpy <-> Vt array conversion.

``Vt.*Array.FromNumpy`` copies once in C++ (about 3 ms for 300k points, float64 input cast to
float32 included); ``np.asarray(vt_array)`` is a zero-copy, read-only view through the buffer
protocol (microseconds) that keeps the Vt array alive. Per-element Python loops or
``Vt.Vec3fArray(list)`` are ~100x slower: never use them for geometry.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from pxr import Vt

_INT32 = np.iinfo(np.int32)


def _rows(values, width: int, dtype, what: str) -> np.ndarray:
    """``values`` as a C-contiguous (n, width) array of ``dtype``; raises ValueError on a bad shape."""
    array = np.ascontiguousarray(values, dtype=dtype)
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{what} must have shape (n, {width}), got {array.shape}")
    return array


def _flat(values, dtype, what: str) -> np.ndarray:
    """``values`` as a C-contiguous 1-D array of ``dtype``; raises ValueError on a bad shape."""
    array = np.ascontiguousarray(values, dtype=dtype)
    if array.ndim != 1:
        raise ValueError(f"{what} must be 1-D, got shape {array.shape}")
    return array


def _int32(values, what: str) -> np.ndarray:
    """Integer array checked to fit int32 (USD int), returned as int32."""
    array = np.asarray(values)
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"{what} must be integers, got dtype {array.dtype}")
    if array.size and (array.min() < _INT32.min or array.max() > _INT32.max):
        raise ValueError(f"{what} has values outside int32 ({array.min()} .. {array.max()})")
    return array.astype(np.int32, copy=False)


def vec3f_array(values) -> Vt.Vec3fArray:
    """(n, 3) array-like (any float dtype) -> Vt.Vec3fArray (point3f[], color3f[], normal3f[])."""
    return Vt.Vec3fArray.FromNumpy(_rows(values, 3, np.float32, "vec3f array"))


def vec3d_array(values) -> Vt.Vec3dArray:
    """(n, 3) array-like -> Vt.Vec3dArray (double3[], point3d[])."""
    return Vt.Vec3dArray.FromNumpy(_rows(values, 3, np.float64, "vec3d array"))


def vec2i_array(values) -> Vt.Vec2iArray:
    """(n, 2) integer array-like within int32 -> Vt.Vec2iArray (int2[])."""
    return Vt.Vec2iArray.FromNumpy(_rows(_int32(values, "int2 array"), 2, np.int32, "int2 array"))


def int_array(values) -> Vt.IntArray:
    """1-D integer array-like within int32 -> Vt.IntArray (int[]); raises ValueError on overflow."""
    return Vt.IntArray.FromNumpy(_flat(_int32(values, "int array"), np.int32, "int array"))


def float_array(values) -> Vt.FloatArray:
    """1-D array-like -> Vt.FloatArray (float[])."""
    return Vt.FloatArray.FromNumpy(_flat(values, np.float32, "float array"))


def token_array(values: Iterable[str]) -> Vt.TokenArray:
    """Iterable of str -> Vt.TokenArray (token[]), order kept."""
    return Vt.TokenArray([str(v) for v in values])


def to_numpy(values) -> np.ndarray:
    """Vt array -> numpy array.

    Numeric arrays come back as zero-copy read-only views: Vec3fArray -> (n, 3) float32,
    Vec2iArray -> (n, 2) int32, IntArray -> (n,) int32, FloatArray -> (n,) float32, etc.
    Call ``.copy()`` or ``astype`` before modifying. Token and string arrays come back as
    (n,) ``str`` arrays. ``None`` (an attribute with no value) raises ValueError.
    """
    if values is None:
        raise ValueError("no value to convert (the attribute has no authored or fallback value)")
    if isinstance(values, (Vt.TokenArray, Vt.StringArray)):
        return np.array([str(v) for v in values], dtype=str)
    return np.asarray(values)
