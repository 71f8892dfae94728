"""The rig basis of a project (``facestim serve --basis K``; :mod:`pipeline.model.rig_basis`):
the rig of the model mean and of mean + 1 SD along each of the first K shape components, made
through the real face -> rig path, kept as head-vertex and eye-centre differences.

**Build**: a scratch project ``<project>/faces/_basis/work-<key>/`` (model.usdc and fit.usdc linked
in) gets the faces (:func:`pipeline.stages.face.write_face`: the mean, and each ``+1 SD e_i``; with
``central`` also ``-1 SD e_i``) and their rigs (:func:`pipeline.stages.rig.run`, eyes on, a
:data:`TEXTURE_SIZE` albedo -- the texture is not part of the basis); each rig's neutral head and eye
centres are read and the scratch rig removed, except the mean's (``work-<key>/faces/mean/rig.usdc``).
K + 1 rig runs (2K + 1 central); the basis is saved as ``<project>/faces/_basis/basis-<key>.npz``
(atomic) with ``key`` = the first 12 hex digits of the SHA-256 of model.usdc and of fit.usdc, K and
the difference scheme, and read back from there while those files are unchanged. ``_basis`` is not
a face name (:meth:`pipeline.project.Project.face_names` and the server skip it).

**Texture**: not linearised -- an identity from the basis is shown with the albedo (and the AU
offsets) of the rig it is applied to.

**Linearisation error** (:func:`linearisation_error`, against a real rig of the same coefficients;
the demo project (a copy of /tmp/eyefit_after2), K = 10 forward differences, 3 random identities at
Mahalanobis radius 2 in the first 10 components): head RMS 0.004-0.017 mm, max 0.09-0.28 mm, eye
centres <= 0.006 mm, for identities 1.3-3.4 mm RMS from the mean. Keeping the base rig's AU
offsets costs more: up to 2.85 mm at weight 1 for the jaw AUs (AU26/27), 0.64 mm for AU12. Build:
160 s for the 11 rigs on 2 shared cores. Central differences (21 rigs, 258 s): head RMS
0.004-0.046 mm, max 0.05-0.48 mm -- not uniformly better, so not the default. README, "Rig basis".
"""

from __future__ import annotations

import io
import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_write_bytes
from pipeline.errors import InputError
from pipeline.model.rig_basis import RigBasis, from_rigs
from pipeline.project import Project

log = logging.getLogger(__name__)

#: Default number of shape components in a basis.
DEFAULT_K = 10
#: Albedo edge of the scratch rigs (the basis holds geometry only).
TEXTURE_SIZE = 64
FOLDER = "_basis"


def basis_folder(project: Project) -> Path:
    return project.faces_dir / FOLDER


def basis_key(project: Project, k: int, central: bool = False) -> str:
    from pipeline.provenance import file_sha256

    for path in (project.model_layer, project.fit_layer):
        if not path.is_file():
            raise InputError(f"a rig basis needs {path.name} (run `facestim pca` and `facestim fit` first)", path)
    digest = file_sha256(project.model_layer)[:12] + file_sha256(project.fit_layer)[:12]
    return f"{digest}-k{k}{'c' if central else 'f'}"


def basis_path(project: Project, k: int, central: bool = False) -> Path:
    return basis_folder(project) / f"basis-{basis_key(project, k, central)}.npz"


def load_basis(path: str | os.PathLike) -> RigBasis:
    with np.load(path, allow_pickle=False) as data:
        return RigBasis.from_arrays(dict(data))


class _Scratch:
    """The scratch project the basis's faces and rigs are made in (module docstring)."""

    def __init__(self, project: Project, key: str):
        from pipeline.stages.face import load_model

        self.root = basis_folder(project) / f"work-{key}"
        self.project = Project(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        for path in (project.model_layer, project.fit_layer):
            link = self.root / path.name
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(path.resolve())
        self.model = load_model(self.project)

    def rig(self, name: str, shape: np.ndarray, keep: bool = False) -> tuple[np.ndarray, dict | None]:
        """(neutral head points, eye centres) of the real rig of shape coefficients ``shape``."""
        from pipeline.model.synthesis import Coefficients, check
        from pipeline.stages import rig
        from pipeline.stages.face import write_face
        from pipeline.usd.serve_layer import neutral_head_points
        from pipeline.usd.stimulus_layer import inspect_rigs

        c = check(self.model, Coefficients(shape, ()))
        write_face(self.project, name, self.model, c, f"rig basis face {name}")
        rig.run(self.project, name, rig.Config(texture_size=TEXTURE_SIZE))
        path = self.project.rig_layer(name)
        points = neutral_head_points(path)
        eyes = inspect_rigs({name: path}).eye_centres.get(name)
        if not keep:
            shutil.rmtree(self.project.face_dir(name))
        return points, None if eyes is None else {s: np.asarray(v, np.float64) for s, v in eyes.items()}


def build_basis(project: Project | str, k: int = DEFAULT_K, *, central: bool = False, force: bool = False,
                progress=None) -> RigBasis:
    """The project's rig basis of the first ``k`` shape components (module docstring), read from its
    cache file when present and current (unless ``force``). progress : called as ``progress(done,
    total, seconds)`` after each rig. InputError without model.usdc / fit.usdc or for a k beyond
    the model's components."""
    from pipeline.model.synthesis import fit_attributes

    project = project if isinstance(project, Project) else Project(project)
    if not isinstance(k, int) or k < 1:
        raise InputError(f"a rig basis needs k >= 1 components, got {k!r}")
    key = basis_key(project, k, central)
    path = basis_folder(project) / f"basis-{key}.npz"
    if path.is_file() and not force:
        return load_basis(path)
    scratch = _Scratch(project, key)
    model = scratch.model
    n = model.shape.n_components
    if k > n:
        raise InputError(f"a rig basis of {k} components: the model has {n} shape components", project.model_layer)
    start = time.perf_counter()
    total = 1 + k * (2 if central else 1)
    done = 0

    def step(name, shape, keep=False):
        nonlocal done
        out = scratch.rig(name, shape, keep)
        done += 1
        if progress is not None:
            progress(done, total, time.perf_counter() - start)
        return out

    mean = step("mean", np.zeros(n), keep=True)
    plus, minus = [], [] if central else None
    for i in range(k):
        e = np.zeros(n)
        e[i] = 1.0
        plus.append(step(f"plus{i}", e))
        if central:
            minus.append(step(f"minus{i}", -e))
    directions = {}
    try:
        regression = fit_attributes(model)
        for name in ("sex", "age"):
            if name in regression.attributes:
                directions[name] = regression.direction(name).shape
    except ValueError as exc:
        log.info("rig basis: no attribute directions (%s)", exc)
    basis = from_rigs(mean, plus, minus, directions.get("sex"), directions.get("age"), key)
    buffer = io.BytesIO()
    np.savez(buffer, **basis.arrays())
    atomic_write_bytes(path, buffer.getvalue())
    log.info("rig basis %s: %d rigs in %.1f s", path, total, time.perf_counter() - start)
    return basis


def linearisation_error(project: Project | str, basis: RigBasis, shape) -> dict:
    """The basis's head and eye centres for ``shape`` (k,) against the real rig of the same
    coefficients: {head_rms_mm, head_max_mm, eye_max_mm, seconds (of the real rig)}."""
    project = project if isinstance(project, Project) else Project(project)
    scratch = _Scratch(project, basis.key)
    shape = np.asarray(shape, np.float64)
    start = time.perf_counter()
    full = np.zeros(scratch.model.shape.n_components)
    full[:len(shape)] = shape
    points, eyes = scratch.rig("check", full)
    seconds = time.perf_counter() - start
    approx, approx_eyes = basis.evaluate(shape)
    err = np.linalg.norm(points - approx, axis=1)
    out = {"head_rms_mm": float(np.sqrt(np.mean(err**2))), "head_max_mm": float(err.max()), "seconds": seconds}
    if eyes is not None and approx_eyes is not None:
        out["eye_max_mm"] = float(max(np.linalg.norm(eyes[s] - approx_eyes[s]) for s in "LR"))
    return out
