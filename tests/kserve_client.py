"""Run inside a virtualenv with the KServe SDK (requirements/kserve-client.txt), by test_kserve_client.py.

    python kserve_client.py BASE_URL MODEL INPUTS.npz OUT_DIR

Checks readiness with the SDK's InferenceRESTClient (OIP v2), then infers the npz's tensors
twice, as JSON and as binary tensor data, and saves each answer's outputs to OUT_DIR/{json,binary}.npz.
A refused request prints the SDK's error and exits 1."""

import asyncio
import sys
from pathlib import Path

import numpy as np
from kserve import InferenceRESTClient, InferInput, InferRequest, RESTConfig

DATATYPES = {"float32": "FP32", "bool": "BOOL"}


async def main(base_url: str, model: str, inputs_path: str, out_dir: str) -> None:
    arrays = dict(np.load(inputs_path))
    client = InferenceRESTClient(RESTConfig(protocol="v2", timeout=120))
    assert await client.is_server_live(base_url) and await client.is_server_ready(base_url)
    assert await client.is_model_ready(base_url, model)
    for binary in (False, True):
        tensors = []
        for name, value in arrays.items():
            tensor = InferInput(name, list(value.shape), DATATYPES[str(value.dtype)])
            tensor.set_data_from_numpy(value, binary_data=binary)
            tensors.append(tensor)
        response = await client.infer(base_url, InferRequest(model, tensors, request_id=f"kserve-{binary}"), model_name=model)
        assert response.id == f"kserve-{binary}", response.id
        np.savez(Path(out_dir) / ("binary.npz" if binary else "json.npz"), **{o.name: o.as_numpy() for o in response.outputs})


if __name__ == "__main__":
    asyncio.run(main(*sys.argv[1:5]))
