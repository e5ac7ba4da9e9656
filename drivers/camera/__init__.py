"""Stereo camera backends: ``opencv`` (real devices), ``net`` (camera wire protocol), ``replay`` (recordings).

Import the backend module you need (``drivers.camera.net`` ...); this package imports none of them, so
building one backend never loads the others' dependencies.
"""
