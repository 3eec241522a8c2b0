"""Packaging promises: torch-free imports, and docs that match the code and CI."""

import re
import subprocess
import sys

from macformer.data import AV1, AV2
from macformer.runtime.contract import POINT_ATTRIBUTES, input_specs, output_specs

from conftest import REPO

BLOCK_TORCH = (
    "import sys\n"
    "class Block:\n"
    "    def find_spec(self, name, path=None, target=None):\n"
    "        if name == 'torch' or name.startswith('torch.'):\n"
    "            raise ImportError('torch is blocked in this test')\n"
    "sys.meta_path.insert(0, Block())\n"
)


def test_runtime_and_server_import_without_torch():
    code = BLOCK_TORCH + (
        "import macformer.data, macformer.runtime, macformer.server\n"
        "import macformer.runtime.packing, macformer.runtime.reference_geometry, macformer.runtime.lanes, macformer.cli\n"
        "try:\n    import torch\nexcept ImportError:\n    pass\nelse:\n    raise SystemExit('torch was not blocked')\n"
        "assert 'torch' not in sys.modules\n"
        "print('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr


def test_ci_runs_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    commands = re.findall(r"```bash\n(.*?)\n```", readme, re.S)
    test_command = next(c for c in commands if "pytest" in c)
    ci = (REPO / ".ci" / "run").read_text()
    assert test_command in ci.splitlines()


def test_contract_doc_matches_the_spec():
    doc = (REPO / "docs" / "contract.md").read_text()
    attribute_rows = re.findall(r"^\| (\d+) \| `(\w+)` \|", doc, re.M)
    assert [(int(i), name) for i, name in attribute_rows] == list(enumerate(POINT_ATTRIBUTES))
    for protocol in (AV1, AV2):
        for spec in (*input_specs(protocol), *output_specs(protocol, 6)):
            assert f"| `{spec.name}` |" in doc, spec.name
            row = re.search(rf"^\| `{spec.name}` \| `\[([^\]]*)\]` \| (\w+) \|", doc, re.M)
            assert row and row.group(2) == spec.dtype, spec.name
            symbolic = [d.strip() for d in row.group(1).split(",")]
            values = {"h": protocol.history, "f": protocol.future, "K": 6}
            assert tuple(int(values.get(d, d)) for d in symbolic) == spec.shape, spec.name
