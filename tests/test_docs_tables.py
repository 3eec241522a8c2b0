"""The accuracy tables in README.md and MODEL_CARD.md are the ones benchmarks/results/accuracy.json gives."""

import json

import pytest

from macformer.benchmarks import tables


@pytest.fixture(scope="module")
def report():
    return json.loads(tables.RESULTS.read_text())


def test_docs_tables_match_the_results(report):
    assert tables.stale(report) == [], "run python -m macformer.benchmarks.tables"
    for path in tables.DOCUMENTS:
        assert tables.BLOCK.search(path.read_text()), f"{path.name} has no accuracy table"


def test_a_changed_result_makes_the_docs_stale(report):
    changed = json.loads(json.dumps(report))
    title = tables.SETS["lankershim-focal"]
    first = next(iter(changed["sets"][title]["results"].values()))
    first["minFDE6"] += 1.0
    assert tables.stale(changed), "a table that ignores its numbers"
    text = "<!-- accuracy: lankershim-focal -->\nold\n<!-- /accuracy -->"
    assert f"{first['minFDE6']:.3f}" in tables.render(text, changed)
    with pytest.raises(ValueError, match="unknown accuracy table 'nope'"):
        tables.render("<!-- accuracy: nope -->\n<!-- /accuracy -->", changed)
