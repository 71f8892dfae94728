"""The rig basis through the real face -> rig path (pipeline.stages.basis) on the smallest built
project (default cohort of 2 women and 2 men, metric model, fit.usdc): k = 2 costs 3 rig runs with
progress, is cached by the hashes of model.usdc and fit.usdc, reproduces a real rig of a new
identity within a fraction of a millimetre, and refuses a project without a fit in one line."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.build import build
from pipeline.errors import InputError
from pipeline.project import Project
from pipeline.stages import fit
from pipeline.stages.basis import basis_path, build_basis, linearisation_error

#: The head may differ from a real rig by this much (RMS, mm) at 1 SD -- the demo's 10-component
#: basis gives 0.004-0.02 mm RMS at radius 2 (README, "Rig basis").
RMS_MM = 0.2


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    from pipeline.cohort.config import CohortConfig
    from pipeline.cohort.writer import write_cohort

    root = tmp_path_factory.mktemp("basis")
    write_cohort(root / "scans", CohortConfig(groups=(("female", 2), ("male", 2)), texture_size=128))
    project = Project(root / "p", root / "scans")
    build(project)
    fit.run(project)
    return project


def test_a_k2_basis_is_built_cached_and_close_to_a_real_rig(project):
    calls = []
    basis = build_basis(project, 2, progress=lambda done, total, seconds: calls.append((done, total)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    assert basis.k == 2 and basis.deltas.shape == (2, len(basis.mean_points), 3)
    assert basis.mean_eyes is not None and np.abs(basis.deltas).max() > 0.1  # the components move the head
    assert basis_path(project, 2).is_file() and not project.face_names()  # not a face of the project
    again = build_basis(project, 2, progress=lambda *a: calls.append(a))
    assert len(calls) == 3 and np.array_equal(again.deltas, basis.deltas)  # read from the cache
    error = linearisation_error(project, basis, [0.7, -0.7])
    assert error["head_rms_mm"] < RMS_MM and error["eye_max_mm"] < RMS_MM


def test_a_basis_needs_a_fit(tmp_path):
    with pytest.raises(InputError, match="rig basis needs model.usdc"):
        build_basis(Project(tmp_path), 2)
