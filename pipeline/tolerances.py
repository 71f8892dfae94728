"""Numerical limits and tolerances, in one place (habit 6). Units are stated per constant."""

#: A landmark farther than this from the scan surface is rejected (mm, metric scans).
LANDMARK_SURFACE_LIMIT_MM = 5.0
#: The same limit for scans of unknown units, as a fraction of the face width
#: (contour to contour at eye height, else 1.5 x the outer-canthal distance;
#: see pipeline.stages.scan.face_width).
LANDMARK_SURFACE_LIMIT_FACE_FRACTION = 0.05
#: Range finder: surface points seen at more than this angle between ray and normal drop out (deg).
GRAZING_DROPOUT_DEG = 75.0
#: Range finder: points whose albedo luminance (linear, 0-1) is below this drop out.
DARK_DROPOUT_LUMINANCE = 0.02
#: Grey albedo (linear) given to scans without colour.
DEFAULT_GREY_ALBEDO = 0.5
