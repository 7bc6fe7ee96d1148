"""`scope train` and `scope export-onnx`: the only part of scope that imports torch and gymnasium."""
