"""facestim: controlled, photoreal 3D face stimuli from face scans.

Import package ``pipeline``; distribution and console script ``facestim``.
Stages (scan -> normalize -> resample -> pca -> fit -> rig) each author one USD layer;
see README.md for the on-disk project layout.
"""

__version__ = "0.1.0"
