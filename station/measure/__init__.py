"""Measurement: MTCNN cascade, key-point refinement, triangulation and bead metrics."""
