"""MacFormer: map-agent coupled transformer for real-time trajectory prediction.

Subpackages: `macformer.data` (scenarios, AV2 and JSON formats, protocols),
`macformer.runtime` (numpy feature pipeline and the onnxruntime predictor, no torch),
`macformer.model` (PyTorch model and training), `macformer.export` (ONNX export),
`macformer.server` (FastAPI service), `macformer.benchmarks`.
"""

__version__ = "0.1.0"
