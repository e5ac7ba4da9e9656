"""Accuracy and speed benchmarks of the measurement (the paper's Tables 1-3), on rendered data."""
