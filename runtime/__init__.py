"""The torch-free runtime: feature pipeline (numpy) and, on top of it, ONNX inference.

Only numpy, onnxruntime and the `macformer.data` layer are imported here, so services
that embed the runtime never need torch.
"""
