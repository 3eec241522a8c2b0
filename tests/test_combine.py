"""Several small scenes in one graph call give the answers of separate calls."""

import dataclasses

import numpy as np

from macformer.data import AV1, cut_window, read_scenario
from macformer.runtime.combine import GAP_M, combine, fits, slots_used, split
from macformer.runtime.packing import pack_batches

from conftest import NGSIM_VAL


def _small_batches(count, targets_each=3):
    batches = []
    for folder in sorted(NGSIM_VAL.iterdir())[:count]:
        window = cut_window(read_scenario(folder), AV1)
        (batch,) = pack_batches(window)[:1]
        ids = [window.tracks.ids[i] for i in batch.track_index[:targets_each]]
        (batch,) = pack_batches(window, targets=ids)
        batches.append(batch)
    return batches


def _shrink(batch, agents):
    """A copy that keeps only the first `agents` filled slots (so that scenes fit together)."""
    batch = dataclasses.replace(batch, **{f.name: getattr(batch, f.name).copy() for f in dataclasses.fields(batch)})
    batch.track_index[agents:] = -1
    batch.agent_valid[agents:] = False
    batch.agent_history[agents:] = 0.0
    batch.is_target[agents:] = False
    return batch


def test_combined_call_equals_separate_calls(tiny_predictor):
    batches = [_shrink(b, 8) for b in _small_batches(3)]
    lanes = [slots_used(b)[1] for b in batches]
    while sum(lanes) > 512:  # keep the pools within one call's lane slots
        batches.pop()
        lanes.pop()
    assert len(batches) >= 2 and fits(batches[:-1], batches[-1])
    inputs, placements = combine(batches)
    combined = split(tiny_predictor.run_inputs(inputs), placements)
    for batch, _placement, (trajectories, probabilities) in zip(batches, placements, combined):
        alone_trajectories, alone_probabilities = tiny_predictor.run_inputs(batch.graph_inputs())
        real = batch.track_index >= 0
        np.testing.assert_allclose(trajectories[real], alone_trajectories[real], atol=2e-3)
        np.testing.assert_allclose(probabilities[real], alone_probabilities[real], atol=1e-4)
    # The scenes really sit apart: farther than the context radius from each other.
    xs = [inputs["agent_history"][p.agents][..., 0][inputs["agent_valid"][p.agents]] for p in placements]
    for left, right in zip(xs, xs[1:]):
        assert right.min() - left.max() >= GAP_M


def test_fits_counts_agent_and_lane_slots():
    a, b = _small_batches(2)
    assert slots_used(a)[0] >= 20 and slots_used(b)[0] >= 13, "the NGSIM scenes have enough agents for this test"
    assert slots_used(a)[1] + slots_used(b)[1] <= 512
    assert fits([_shrink(a, 20)], _shrink(b, 12))  # 32 agents
    assert not fits([a], _shrink(b, 13))  # 33 agents
    full_pool = _shrink(b, 1)
    full_pool.lane_segment_index[:] = np.arange(512)  # a full lane pool leaves no room
    assert not fits([_shrink(a, 1)], full_pool)
