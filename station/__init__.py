"""Glue-bead inspection station: the process that decides (recipes, runs, measurement, calibration)."""

__version__ = "0.1.0"
