"""Evaluation: Argoverse metrics, the baselines a model must beat, and the `eval` runner.

Torch-free: baselines and ONNX models are evaluated with numpy only; a PyTorch checkpoint
is loaded through `macformer.model` when one is given.
"""
