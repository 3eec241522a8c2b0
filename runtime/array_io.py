"""Graph arrays as raw little-endian files plus a manifest, for services in other languages.

<dir>/manifest.json   {"arrays": [{"name", "file", "dtype", "shape"}, ...]}
<dir>/<name>.bin      C-order bytes: float32 as IEEE 754 little-endian, bool as one byte (0/1)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def write_arrays(directory: str | Path, arrays: dict[str, np.ndarray]) -> None:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    entries = []
    for name, array in arrays.items():
        data = np.ascontiguousarray(array.astype(array.dtype.newbyteorder("<")) if array.dtype.kind == "f" else array)
        (directory / f"{name}.bin").write_bytes(data.tobytes())
        entries.append({"name": name, "file": f"{name}.bin", "dtype": str(array.dtype), "shape": list(array.shape)})
    (directory / "manifest.json").write_text(json.dumps({"arrays": entries}, indent=2) + "\n")


def read_arrays(directory: str | Path) -> dict[str, np.ndarray]:
    directory = Path(directory)
    manifest = json.loads((directory / "manifest.json").read_text())
    out = {}
    for entry in manifest["arrays"]:
        dtype = np.dtype("<f4") if entry["dtype"] == "float32" else np.dtype(entry["dtype"])
        out[entry["name"]] = np.frombuffer((directory / entry["file"]).read_bytes(), dtype=dtype).reshape(entry["shape"])
    return out
