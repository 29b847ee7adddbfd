"""diffreg inference service (NumPy + onnxruntime; never imports torch)."""

__version__ = "0.2.0"
