"""Detectors: ONNX models of several families (one decoder each), and the ideal detector for
measuring a policy alone."""
