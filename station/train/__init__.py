"""Offline MTCNN tooling: networks, training data from the renderer, training, ONNX export, evaluation.

Needs the optional ``train`` extra (torch, onnx). The measurement runtime (``station.measure.mtcnn``)
never imports anything from here.
"""
