"""ONNX export of trained MacFormer checkpoints (needs the `train` extra)."""
