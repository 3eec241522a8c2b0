"""The prediction picture: one panel per target that fits it, the modes ranked, the truth drawn."""

import numpy as np
import pytest

from macformer.data import AV1, cut_window, read_scenario
from macformer.data.prediction import Prediction
from macformer.plot import MODE_COLOURS, _view, plot_scenario

from conftest import AV2_FIXTURE

pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def window():
    return cut_window(read_scenario(AV2_FIXTURE), AV1)


def _fanned_modes(window, track_id, k=6):
    """K straight modes fanning out from a track's current position, probabilities falling with the index."""
    row = window.tracks.index(track_id)
    start = window.tracks.position[row, window.num_observed - 1]
    angles = np.linspace(-0.5, 0.5, k)
    steps = np.arange(1, 31)[:, None] * 0.5
    paths = start + steps[None] * np.stack([np.cos(angles), np.sin(angles)], -1)[:, None]
    probabilities = np.linspace(2, 1, k) / np.linspace(2, 1, k).sum()
    return Prediction(paths, probabilities)


def test_each_target_gets_a_panel_that_fits_it(window, tmp_path):
    far_apart = ["138951", "139344"]  # 91 m apart in the fixture
    predictions = {t: _fanned_modes(window, t) for t in far_apart}
    for track_id, prediction in predictions.items():
        low, high = _view(window, {track_id: prediction}, 60.0)
        points = prediction.trajectories.reshape(-1, 2)
        assert (points >= low).all() and (points <= high).all()
        assert (high - low).max() < 91  # its own panel, not one view of both
    out = tmp_path / "p.png"
    plot_scenario(window, out, predictions)
    import matplotlib.image

    image = matplotlib.image.imread(out)
    assert 2.0 * image.shape[0] < image.shape[1] < 2.6 * image.shape[0]  # two square panels side by side, the legend beside
    # Every rank's colour is drawn (the modes are told apart), and the truth's red.
    rgb = (image[..., :3] * 255).round().astype(int).reshape(-1, 3)
    colours = {tuple(int(MODE_COLOURS[r][i : i + 2], 16) for i in (1, 3, 5)) for r in range(6)}
    present = {tuple(c) for c in np.unique(rgb, axis=0)}
    assert colours <= present
    assert (255, 0, 0) in present
