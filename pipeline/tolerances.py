"""Numerical limits and tolerances, in one place (habit 6). Units are stated per constant."""

#: A landmark farther than this from the scan surface is rejected (mm, metric scans).
LANDMARK_SURFACE_LIMIT_MM = 5.0
#: The same limit for scans of unknown units, as a fraction of the face width
#: (contour to contour at eye height, else 1.5 x the outer-canthal distance;
#: see pipeline.stages.scan.face_width).
LANDMARK_SURFACE_LIMIT_FACE_FRACTION = 0.05
#: A landmark file may name one point twice (e.g. ``ibug:36`` and ``eye_outer_r``) when the two
#: positions agree to within this, per coordinate, absolute, in the file's own units (raw numbers,
#: before any unit conversion); farther apart is an error.
LANDMARK_DUPLICATE_TOLERANCE = 1e-6
#: Range finder: surface points seen at more than this angle between ray and normal drop out (deg).
GRAZING_DROPOUT_DEG = 75.0
#: Range finder: points whose albedo luminance (linear, 0-1) is below this drop out.
DARK_DROPOUT_LUMINANCE = 0.02
#: Grey albedo (linear) given to scans without colour.
DEFAULT_GREY_ALBEDO = 0.5
#: Resampling: above this share of filled (no-hit) samples a face fails (resample Config default).
MAX_FILLED_FRACTION = 0.05
#: Resampling: a lattice point over a hole is off the scan when no scan point lies within this
#: distance (mm, in x-y) or OFF_SCAN_SPACINGS x the scan's point spacing, whichever is larger.
OFF_SCAN_DISTANCE_MM = 10.0
OFF_SCAN_SPACINGS = 4.0
#: Resampling: neighbouring samples whose depths differ by more than this (mm) lie on different surfaces.
STEP_MM = 10.0
#: PCA: Gram eigenvalues below this fraction of the largest are numerical zeros (rank deficiency:
#: centred data of M faces have rank <= M - 1). Singular values below ~1e-6 of the largest.
RANK_TOLERANCE = 1e-12
