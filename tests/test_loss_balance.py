"""The loss-balance probe: each term's gradient reaches exactly the parameters it should."""

import json

import pytest

pytest.importorskip("torch")
from macformer.benchmarks.loss_balance import GROUPS, main  # noqa: E402


def _probe(tmp_path, recipe):
    out = tmp_path / f"{recipe}.json"
    main(["--recipe", recipe, "--samples", "4", "--json", str(out)])
    return json.loads(out.read_text())


def test_balanced_terms_reach_their_heads_and_the_shared_encoder(tmp_path):
    report = _probe(tmp_path, "deploy")
    norms = report["gradient_norm"]
    assert set(norms) == {"regression", "top1", "attributes", "ranking", "couple", "capture"}
    assert all(set(n) == set(GROUPS) for n in norms.values())
    assert all(n["shared"] > 0 for n in norms.values())  # every task shapes the shared features
    assert norms["ranking"]["ranking"] > 0 and norms["ranking"]["decoder"] == 0  # ranking reads the paths, never bends them
    assert norms["regression"]["ranking"] == 0 and norms["couple"]["decoder"] == 0
    assert norms["top1"]["decoder"] > 0 and norms["top1"]["ranking"] == 0  # it picks a mode by P, but pulls only its path
    ranking = report["ranking"]
    assert 0 <= ranking["top1_hit_rate"] <= 1 and ranking["entropy"] <= ranking["uniform_entropy"] + 1e-9
    assert sum(ranking["top1_mode_share"]) == pytest.approx(1.0)
    by_speed = report["regression_by_speed"]
    assert set(by_speed) == {"smooth_l1", "distance"}
    for rows in by_speed.values():
        assert sum(row["targets"] for row in rows) == report["samples"]
        assert sum(row["share_of_pull"] for row in rows) == pytest.approx(1.0)
    # The Euclidean error's gradient is a unit vector at each step, averaged over the steps: a pull of exactly 1.
    assert all(row["pull_per_target"] == pytest.approx(1.0) for row in by_speed["distance"] if row["targets"])
    # Smooth-L1 (beta 1 m) pulls with min(|error|, 1 m) per coordinate: never more than the best mode's ADE (in metres).
    assert all(row["pull_per_target"] <= row["best_mode_ade_m"] + 1e-6 for row in by_speed["smooth_l1"] if row["targets"])


def test_paper_terms(tmp_path):
    norms = _probe(tmp_path, "paper")["gradient_norm"]
    assert set(norms) == {"gmm", "margin", "couple", "capture"}
    assert norms["margin"]["decoder"] == 0 and norms["margin"]["ranking"] > 0  # the margin acts only through P
    assert norms["gmm"]["decoder"] > 0 and norms["gmm"]["ranking"] > 0
