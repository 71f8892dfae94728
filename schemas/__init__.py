"""Codeless USD schema plugin for facestim (data package; see README.md here)."""
