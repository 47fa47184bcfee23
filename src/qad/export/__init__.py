"""Deployment: the per-step policy as ONNX graphs, an onnxruntime navigator, INT8 quantisation."""
