"""Calibration: files, boards, stereo (Zhang) and hand-eye."""
