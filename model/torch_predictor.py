"""A PyTorch checkpoint as a predictor for evaluation (same interface as the baselines)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from macformer.data.prediction import Prediction
from macformer.data.scenario import Scenario
from macformer.model.checkpoint import load_model
from macformer.runtime.packing import pack_batches


class TorchPredictor:
    def __init__(self, checkpoint: str | Path, device: str = "cpu"):
        self.model, _ = load_model(checkpoint, map_location=device)
        self.model.to(device)
        self.device = device
        self.name = Path(checkpoint).stem
        self.num_modes = self.model.config.num_modes
        self.protocol = self.model.config.proto

    @torch.no_grad()
    def predict(self, window: Scenario, targets: list[str]) -> dict[str, Prediction]:
        out = {}
        for batch in pack_batches(window, targets):
            slots = np.flatnonzero(batch.is_target)
            inputs = [torch.from_numpy(x)[None].to(self.device) for x in batch.scene_inputs().values()]
            result = self.model(*inputs, target_slots=torch.from_numpy(slots)[None].to(self.device))
            trajectories = result["trajectories"][0].double().cpu().numpy() + batch.origin  # [Bt, K, f, 2] world
            probabilities = result["probabilities"][0].double().cpu().numpy()
            for j, slot in enumerate(slots):
                out[window.tracks.ids[batch.track_index[slot]]] = Prediction(trajectories[j], probabilities[j])
        return out
