"""A linearisation of the rig in identity (issue 11 item 5): live identity sliders without a rig run.

A rig (:mod:`pipeline.stages.rig`) is a non-linear function of the face's shape coefficients (the
fit's deformation, the eye sizing and the lid push). Around the model mean it is close to linear,
so a :class:`RigBasis` keeps

* ``mean_points`` (n, 3) mm: the neutral head of the rig of the model mean (made through the real
  face -> rig path, :func:`pipeline.stages.basis.build_basis`), and ``mean_eyes`` {'L', 'R'} -> (3,)
  its eye rotation centres (None for a rig without eyes);
* ``deltas`` (k, n, 3) mm and ``eye_deltas`` (k, 2, 3) mm (L, R): per shape component i the change of
  those per SD, ``rig(mean + 1 SD e_i) - rig(mean)`` (forward difference), or with ``central``
  ``(rig(+1 SD) - rig(-1 SD)) / 2``;
* ``sex_direction`` / ``age_direction`` (k,) SD units per unit (sex female 0 -> male 1, age per
  year): the attribute regression's directions (:func:`pipeline.model.synthesis.fit_attributes`)
  restricted to the first k components (None where the regression cannot learn one).

An identity ``c`` (k,) then has the head ``mean_points + sum_i c_i deltas_i`` and eye centres
likewise (:meth:`RigBasis.evaluate`). Only the neutral head and the eye centres are linearised:
the AU offsets and the albedo texture stay those of the rig the identity is shown on (see
:mod:`pipeline.serve.engine`). Measured errors are in :mod:`pipeline.stages.basis`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SIDES = ("L", "R")


@dataclass(frozen=True)
class RigBasis:
    """See the module docstring. ``key`` names the model.usdc / fit.usdc it was built from."""

    mean_points: np.ndarray
    mean_eyes: dict | None
    deltas: np.ndarray
    eye_deltas: np.ndarray
    sex_direction: np.ndarray | None
    age_direction: np.ndarray | None
    key: str = ""
    central: bool = False

    @property
    def k(self) -> int:
        return int(self.deltas.shape[0])

    def coefficients(self, shape=(), sex: float = 0.0, age: float = 0.0) -> np.ndarray:
        """(k,) SD units: ``shape`` (at most k values, the rest 0) plus ``sex`` x the sex direction and
        ``age`` x the age direction (changes from the given shape; ValueError for more than k values
        or an attribute without a direction)."""
        c = np.zeros(self.k)
        shape = np.asarray(shape, np.float64).reshape(-1)
        if len(shape) > self.k:
            raise ValueError(f"{len(shape)} shape coefficients given but the rig basis has {self.k} components")
        c[:len(shape)] = shape
        for name, amount, direction in (("sex", sex, self.sex_direction), ("age", age, self.age_direction)):
            if amount:
                if direction is None:
                    raise ValueError(f"the model has no {name} direction (unknown or constant among its subjects)")
                c += float(amount) * direction
        return c

    def evaluate(self, c) -> tuple[np.ndarray, dict | None]:
        """(head points (n, 3) float64 mm, eye centres {'L', 'R'} -> (3,) or None) of coefficients c (k,)."""
        c = np.asarray(c, np.float64).reshape(-1)
        if c.shape != (self.k,):
            raise ValueError(f"a rig basis of {self.k} components needs {self.k} coefficients, got {c.shape[0]}")
        points = self.mean_points + np.tensordot(c, self.deltas, axes=1)
        eyes = None
        if self.mean_eyes is not None:
            moved = np.asarray([self.mean_eyes[s] for s in SIDES], np.float64) + np.tensordot(c, self.eye_deltas, axes=1)
            eyes = dict(zip(SIDES, moved))
        return points, eyes

    # -------------------------------------------------------------- storage (npz)

    def arrays(self) -> dict:
        out = {"mean_points": self.mean_points, "deltas": self.deltas, "eye_deltas": self.eye_deltas,
               "key": np.array(self.key), "central": np.array(self.central)}
        if self.mean_eyes is not None:
            out["mean_eyes"] = np.asarray([self.mean_eyes[s] for s in SIDES], np.float64)
        for name in ("sex_direction", "age_direction"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out

    @classmethod
    def from_arrays(cls, data) -> RigBasis:
        eyes = dict(zip(SIDES, np.asarray(data["mean_eyes"], np.float64))) if "mean_eyes" in data else None
        get = lambda name: np.asarray(data[name], np.float64) if name in data else None
        return cls(np.asarray(data["mean_points"], np.float64), eyes, np.asarray(data["deltas"], np.float64),
                   np.asarray(data["eye_deltas"], np.float64), get("sex_direction"), get("age_direction"),
                   str(data["key"]), bool(data["central"]))


def from_rigs(mean: tuple, plus: list, minus: list | None = None, sex_direction=None, age_direction=None,
              key: str = "") -> RigBasis:
    """A RigBasis from rig neutral heads: ``mean`` (points, eyes) of the model mean, ``plus[i]`` of
    mean + 1 SD along component i, ``minus[i]`` (optional: central differences) of mean - 1 SD."""
    points, eyes = mean

    def eye_array(e):
        return np.zeros((2, 3)) if e is None or eyes is None else np.asarray([e[s] for s in SIDES], np.float64)

    base_eyes = eye_array(eyes)
    if minus is None:
        deltas = np.stack([np.asarray(p, np.float64) - points for p, _ in plus])
        eye_deltas = np.stack([eye_array(e) - base_eyes for _, e in plus])
    else:
        deltas = np.stack([(np.asarray(p, np.float64) - np.asarray(m, np.float64)) / 2
                           for (p, _), (m, _) in zip(plus, minus)])
        eye_deltas = np.stack([(eye_array(e) - eye_array(f)) / 2 for (_, e), (_, f) in zip(plus, minus)])
    k = len(plus)
    cut = lambda d: None if d is None else np.asarray(d, np.float64)[:k]
    return RigBasis(np.asarray(points, np.float64), None if eyes is None else {s: np.asarray(eyes[s], np.float64)
                                                                                for s in SIDES},
                    deltas, eye_deltas, cut(sex_direction), cut(age_direction), key, minus is not None)
