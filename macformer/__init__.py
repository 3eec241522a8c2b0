"""MacFormer: map-agent coupled transformer for real-time trajectory prediction.

Subpackages: `macformer.data` (scenarios, AV2 and JSON formats, protocols),
`macformer.runtime` (numpy feature pipeline and the onnxruntime predictor, no torch),
`macformer.model` (PyTorch model and training), `macformer.export` (ONNX export),
`macformer.server` (FastAPI service), `macformer.benchmarks`.
"""

from pathlib import Path

__version__ = "0.1.0"


def shared_data_dir() -> Path:
    """The real scenarios beside a source checkout (../shared/data): benchmarks and validation read them."""
    return Path(__file__).resolve().parents[1].parent / "shared" / "data"
