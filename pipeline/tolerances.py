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
#: Resampling: above this share of filled (no-hit) samples a face fails (resample Config default);
#: mirrored samples (below) do not count here.
MAX_FILLED_FRACTION = 0.05
#: Resampling: above this share of mirrored samples (no hit, filled from the hit at the mirrored
#: place of the face: the far side of a head turned away from the scanner) a face fails (resample
#: Config default). Measured on the tuning faces (20 ICT-FaceKit identities and 20 default-cohort
#: subjects, seed 1, the range finder's +-20 deg yaw, pitch and roll): at most 20 % (ICT, own
#: lattice; 18 % group warp; cohort 10 %); three ICT heads turned by a fixed yaw (pitch and roll
#: 0): 3-6 % at 10 deg, 12-14 % at 20 deg, 17-19 % at 25 deg, 21-26 % at 30 deg, 31-35 % at 40 deg,
#: 41 % at 60 deg (a profile fails clearly).
MAX_MIRRORED_FRACTION = 0.25
#: Resampling: a lattice point over a hole is off the scan when no scan point lies within this
#: distance (mm, in x-y) or OFF_SCAN_SPACINGS x the scan's point spacing, whichever is larger.
OFF_SCAN_DISTANCE_MM = 10.0
OFF_SCAN_SPACINGS = 4.0
#: Resampling: neighbouring samples whose depths differ by more than this (mm) lie on different surfaces.
STEP_MM = 10.0
#: Resampling: the region's sides and the lower edge's outer part are pulled in to where the scan
#: surface ends (on the better-seen side): rays every EDGE_WALK_STEP_MM (mm, x-y) along each row
#: (column) line; the surface goes on across gaps up to EDGE_WALK_GAP_MM (mm, x-y; a random hole,
#: dark brows) and ends at a depth step of more than STEP_MM (the neck behind the jaw).
EDGE_WALK_STEP_MM = 0.5
EDGE_WALK_GAP_MM = 10.0
#: PCA: Gram eigenvalues below this fraction of the largest are numerical zeros (rank deficiency:
#: centred data of M faces have rank <= M - 1). Singular values below ~1e-6 of the largest.
RANK_TOLERANCE = 1e-12
#: PCA, --scale procrustes: generalised Procrustes analysis stops when the unit-centroid-size mean
#: shape moves by less than this between iterations (root of its summed squared change; unitless,
#: the shapes have centroid size 1), and fails loudly after PROCRUSTES_MAX_ITERATIONS iterations.
PROCRUSTES_TOLERANCE = 1e-10
PROCRUSTES_MAX_ITERATIONS = 100
#: Unorganised clouds (pipeline.geometry.cloud): neighbours (the point itself included) whose
#: principal axes give a point's estimated normal.
CLOUD_NORMAL_NEIGHBOURS = 16
#: Clouds: the view direction is searched within this angle of the prior (+Z, normalised frame), deg.
CLOUD_VIEW_SEARCH_DEG = 45.0
#: Clouds: the view maximises this percentile of n . v over the points (robust to a few bad normals).
CLOUD_VIEW_PERCENTILE = 1.0
#: Clouds: visibility cells are this many point spacings wide (x-y, across the view).
CLOUD_CELL_SPACINGS = 2.0
#: Clouds: within a cell, a depth gap larger than this many spacings (and at least
#: CLOUD_LAYER_GAP_MIN_MM, mm) separates a hidden surface from the visible one in front of it.
#: One sloped surface never leaves a gap of more than ~tan(slope) spacings between neighbours
#: (3.7 at the range finder's 75 deg dropout).
CLOUD_LAYER_GAP_SPACINGS = 8.0
CLOUD_LAYER_GAP_MIN_MM = 3.0
#: Resampling: an unorganised cloud with fewer points than this over the face region (the
#: samples' x-y box grown by 15 mm, about 200 x 250 mm) is too sparse to triangulate: ~5 mm
#: apart or more, too coarse for the 0.7 mm sample grid (a 640 x 480 range scan has ~60,000).
MIN_CLOUD_POINTS = 2000
#: Clouds with their own normals: when more than this share of the front points' normals (front
#: along +Z) face away from +Z, the normals are unoriented (more than 1 - this: pointing inward).
#: Outward normals of a face seen within +-20 deg put ~1 % there.
CLOUD_UNORIENTED_NORMALS_FRACTION = 0.25
#: Clouds: a triangle that faces the view within CLOUD_STEEP_FACING_DEG (deg) and whose edges
#: seen along the view are short (< 4 x their median) is kept up to this many median 3D edges
#: long (a surface seen at a grazing angle: 80 deg puts pixels 5.7 pitches apart in depth); other
#: triangles, like a range grid's, up to 4.
CLOUD_STEEP_EDGE_FACTOR = 12.0
CLOUD_STEEP_FACING_DEG = 80.0
#: Expression models (pipeline.usd.expression_layer): a USD rig that declares its points already in
#: the normalised frame is accepted when the frame its reference landmarks define lies within
#: these of it (origin distance, mm; rotation angle, deg). float32 points put facestim's own
#: layers within ~1e-5 mm and ~1e-6 deg.
EXPRESSION_FRAME_TOLERANCE_MM = 0.01
EXPRESSION_FRAME_TOLERANCE_DEG = 0.01
#: Fit stage (pipeline.model.fit): the non-rigid fit of the generic model through the sample face
#: fails when the mean distance of its face-region vertices from the resampled surface exceeds
#: this (mm; a converged fit of the default model to a cohort face leaves ~0.1 mm, the paper's
#: validity criterion is 0.5 mm), or when a smaller share of the model's face region than
#: FIT_MIN_COVERAGE reaches the resampled surface (60-65 % of the CC0 model's, 40 % of
#: ICT-FaceKit's do on cohort faces: the models' face regions reach the ears and under the jaw,
#: beyond the resampled patches).
FIT_MAX_RESIDUAL_MM = 1.0
FIT_MIN_COVERAGE = 0.25
#: Gaze (pipeline.model.gaze): gaze angles this little beyond a physiological limit (deg) are put
#: on it without a warning or ``clamped`` (a target built from angles at the limit reads back a few
#: ulps beyond it).
GAZE_LIMIT_SLACK_DEG = 1e-9
