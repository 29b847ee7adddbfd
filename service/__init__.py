"""diffreg inference service (NumPy + onnxruntime; never imports torch)."""
