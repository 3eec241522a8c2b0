"""MTOS losses on tiny cases computed by hand."""

import math

import pytest
import torch

from macformer.model.config import MacFormerConfig
from macformer.model.losses import gmm_and_margin, mtos_loss


def test_gmm_and_margin_by_hand():
    target = torch.zeros(1, 5)  # f = 1 step, 5 attributes
    states = torch.zeros(2, 1, 5)
    states[1, 0, 0] = 1.0  # mode 1 is 1 m off in x: squared error 1
    valid = torch.ones(1, dtype=torch.bool)
    gmm, margin, best = gmm_and_margin(states, torch.tensor([0.75, 0.25]), target, valid)
    assert best.item() == 0
    assert gmm.item() == pytest.approx(-math.log(0.75 + 0.25 * math.exp(-0.5)))
    assert margin.item() == pytest.approx(0.0)  # 0.25 + 1/2 - 0.75 = 0
    _, margin, _ = gmm_and_margin(states, torch.tensor([0.4, 0.6]), target, valid)
    assert margin.item() == pytest.approx(0.6 + 0.5 - 0.4)  # K = 2: one other mode, divided by K-1 = 1


def test_margin_averages_over_the_other_modes():
    target = torch.zeros(1, 5)
    states = torch.arange(3.0)[:, None, None].expand(3, 1, 5).clone()  # mode 0 is exact
    p = torch.tensor([0.2, 0.5, 0.3])
    _, margin, best = gmm_and_margin(states, p, target, torch.ones(1, dtype=torch.bool))
    expected = (max(0, 0.5 + 1 / 3 - 0.2) + max(0, 0.3 + 1 / 3 - 0.2)) / 2
    assert best.item() == 0 and margin.item() == pytest.approx(expected)


def test_unobserved_future_steps_are_ignored():
    target = torch.zeros(2, 5)
    states = torch.zeros(1, 2, 5)
    states[0, 1] = 100.0  # wrong only at step 1
    valid = torch.tensor([True, False])
    gmm, _, _ = gmm_and_margin(states, torch.tensor([1.0]), target, valid)
    assert gmm.item() == pytest.approx(0.0, abs=1e-6)


def _outputs(capture_error, couple_value):
    """Fake model outputs for one scene, one target at the origin facing +x, f = 2, one segment."""
    f = 2
    geometry = {
        "origin": torch.zeros(1, 1, 2),
        "heading": torch.zeros(1, 1),
        "segment_xy": torch.stack([torch.arange(31.0), torch.zeros(31)], -1)[None, None, None],  # [1, 1, 1, 31, 2] along +x
        "map_valid": torch.ones(1, 1, 1, 31, dtype=torch.bool),
    }
    truth_xy = torch.tensor([[1.0, 2.0], [2.0, 2.0]])  # 2 m left of the segment
    local_states = torch.zeros(1, 1, 1, f, 5)
    local_states[..., :2] = truth_xy
    local_states[..., 2] = 1.0  # cos 0
    local_states[..., 4] = 0.0
    return {
        "target_slots": torch.zeros(1, 1, dtype=torch.long),
        "geometry": geometry,
        "local_states": local_states,
        "probabilities": torch.ones(1, 1, 1),
        "motion_capture": (truth_xy + torch.tensor([capture_error, 0.0]))[None, None],
        "coupled_motion": torch.full((1, 1, 1, f, 3), couple_value),
    }, truth_xy


def _truth(truth_xy):
    """The ground truth of _outputs' target (heading 0, speed 0), every step valid, the target counted."""
    future = torch.zeros(1, 1, 2, 5)
    future[..., :2] = truth_xy
    return future, torch.ones(1, 1, 2, dtype=torch.bool), torch.ones(1, 1, dtype=torch.bool)


def test_capture_and_couple_terms_by_hand():
    config = MacFormerConfig(num_modes=1)
    outputs, truth_xy = _outputs(capture_error=0.5, couple_value=0.0)
    future, valid, mask = _truth(truth_xy)
    terms = mtos_loss(outputs, future, valid, mask, config)
    assert terms["gmm"].item() == pytest.approx(0.0, abs=1e-6)  # the single mode is exact
    assert terms["capture"].item() == pytest.approx(0.5 * 0.5**2)  # smooth L1 below 1: 0.5 e^2
    # R_gt = [2, cos 90deg, sin 90deg] = [2, 0, 1] at both steps; R = 0 -> 4 + 0 + 1.
    assert terms["couple"].item() == pytest.approx(5.0, abs=1e-5)
    assert terms["total"].item() == pytest.approx(terms["primary"].item() + 0.125 + 5.0, abs=1e-5)
    outputs, _ = _outputs(capture_error=3.0, couple_value=0.0)
    terms = mtos_loss(outputs, future, valid, mask, config)
    assert terms["capture"].item() == pytest.approx(3.0 - 0.5)  # |e| - 0.5 above 1


def test_task_switches_remove_their_terms_from_the_total():
    outputs, truth_xy = _outputs(capture_error=3.0, couple_value=1.0)
    future, valid, mask = _truth(truth_xy)
    base = MacFormerConfig(num_modes=1)
    full = mtos_loss(outputs, future, valid, mask, base)
    only_primary = mtos_loss(outputs, future, valid, mask, base.with_(couple_loss=False, capture_loss=False))
    assert only_primary["total"].item() == pytest.approx(full["primary"].item())
    no_couple = mtos_loss(outputs, future, valid, mask, base.with_(couple_loss=False))
    assert no_couple["total"].item() == pytest.approx(full["primary"].item() + full["capture"].item())
    none_counted = mtos_loss(outputs, future, valid, torch.zeros(1, 1, dtype=torch.bool), base)
    assert none_counted["total"].item() == 0.0


def test_balanced_primary_terms_by_hand():
    from macformer.model.losses import winner_takes_all

    target = torch.zeros(3, 5)  # f = 3 steps at the origin
    target[:, 2] = 1.0  # cos a = 1
    states = torch.zeros(2, 3, 5)
    states[..., 2] = 1.0
    states[0, :, 0] = torch.tensor([0.5, 0.5, 0.5])  # mode 0: 0.5 m off at every step (ADE 0.5, FDE 0.5)
    states[1, :, 0] = torch.tensor([0.0, 0.0, 0.9])  # mode 1: exact until the end (ADE 0.3, FDE 0.9)
    valid = torch.ones(3, dtype=torch.bool)
    terms = winner_takes_all(states, torch.tensor([0.8, 0.2]), target, valid)
    assert terms["best"].item() == 1  # regression follows the whole path
    assert terms["closest"].item() == 0  # ranking follows what minFDE scores
    assert terms["regression"].item() == pytest.approx(0.5 * 0.9**2 / 3)  # smooth-L1 (beta 1), per step
    assert terms["attributes"].item() == pytest.approx(0.0)
    assert terms["ranking"].item() == pytest.approx(-math.log(0.8))
    # Euclidean distance per step: the best mode's ADE, 0.3 m, where smooth-L1 charges its 0.9 m end 0.135.
    distance = winner_takes_all(states, torch.tensor([0.8, 0.2]), target, valid, regression="distance")
    assert distance["regression"].item() == pytest.approx(0.9 / 3)
    assert distance["best"].item() == 1 and distance["ranking"].item() == terms["ranking"].item()
    with pytest.raises(ValueError, match="balanced losses"):
        MacFormerConfig(regression_loss="distance")
    with pytest.raises(ValueError, match="regression_loss must be one of"):
        MacFormerConfig(losses="balanced", regression_loss="l2")
    # The end point of a partly observed future is its last observed step.
    terms = winner_takes_all(states, torch.tensor([0.8, 0.2]), target, torch.tensor([True, True, False]))
    assert terms["closest"].item() == 1 and terms["regression"].item() == pytest.approx(0.0)


def test_balanced_couple_distances_are_in_tens_of_metres():
    outputs, truth_xy = _outputs(capture_error=0.0, couple_value=0.0)
    future, valid, mask = _truth(truth_xy)
    paper = mtos_loss(outputs, future, valid, mask, MacFormerConfig(num_modes=1))
    balanced = mtos_loss(outputs, future, valid, mask, MacFormerConfig(num_modes=1, losses="balanced"))
    # R = 0 against R_gt = [2 m, cos, sin] of the vector from the segment (2 m to the left: [2, 0, 1]).
    assert paper["couple"].item() == pytest.approx(2.0**2 + 1.0)
    assert balanced["couple"].item() == pytest.approx(0.2**2 + 1.0)
    assert set(balanced) >= {"regression", "attributes", "ranking"} and "gmm" not in balanced
    assert balanced["total"].item() == pytest.approx(
        balanced["primary"].item() + balanced["capture"].item() + balanced["couple"].item()
    )
