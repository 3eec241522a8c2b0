"""A ranking re-trained alone, on inputs computed once (`macformer train --trainable ranking_head --ranking-passes N`).

With every parameter but the ranking head's frozen, what the head reads (MacFormer.ranking_inputs) and what it is
trained towards (each mode's endpoint error) are the same on every pass over a sample, and computing them is nearly all
of a step's time: the encoder, the decoder and the lane snapping. So the first pass over the run's batches computes
them and keeps them, and every step trains the head on kept inputs alone, in milliseconds rather than seconds.

Step s of the first pass trains on exactly the batch an uncached run trains on at step s (the same samples and
augmentation, so the same gradient); each later pass deals all kept targets out again in a new random order drawn
from (seed, pass).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from macformer.model.losses import endpoint_errors, local_future, ranking_cross_entropy


class RankingCache:
    """The ranking inputs [S, ...] and endpoint errors [S, K] of the S targets (those with a future) of a run's batches."""

    def __init__(self):
        self._inputs: list[dict[str, Tensor]] = []
        self._errors: list[Tensor] = []
        self.inputs: dict[str, Tensor] = {}
        self.final_error: Tensor | None = None  # [S, K] metres
        self.step_starts: list[int] = [0]  # first-pass step s trains on targets step_starts[s]:step_starts[s + 1]

    def add(self, outputs: dict, agent_future: Tensor, future_valid: Tensor) -> None:
        """Keep one batch's targets: model outputs (MacFormer.forward, no gradient) and that batch's
        agent_future [G, A, f, 5], future_valid [G, A, f]."""
        truth, valid, _ = local_future(agent_future, future_valid, outputs)  # [G, Bt, f, 5], [G, Bt, f]
        errors = endpoint_errors(outputs["local_states"], truth, valid)  # [G, Bt, K]
        counts = valid.any(dim=-1).reshape(-1)  # [N]: a target without a future step trains nothing
        self._inputs.append({name: value[counts] for name, value in outputs["ranking_inputs"].items()})
        self._errors.append(errors.reshape(counts.shape[0], -1)[counts])  # [n, K]
        self.step_starts.append(self.step_starts[-1] + int(counts.sum()))

    def finish(self) -> RankingCache:
        """Join the kept batches into one tensor per input."""
        self.inputs = {name: torch.cat([batch[name] for batch in self._inputs]) for name in self._inputs[0]}
        self.final_error = torch.cat(self._errors)
        self._inputs, self._errors = [], []
        return self

    def __len__(self) -> int:
        return self.step_starts[-1]

    def targets(self, step: int, seed: int) -> Tensor:
        """Which kept targets step `step` trains on: the first pass's steps in their order, then each pass
        a new permutation of all of them, cut into as many batches as the first pass had."""
        steps_per_pass = len(self.step_starts) - 1
        repetition, position = divmod(step, steps_per_pass)
        if repetition == 0:
            return torch.arange(self.step_starts[position], self.step_starts[position + 1])
        order = np.random.default_rng([seed, 2_000_003, repetition]).permutation(len(self))
        return torch.from_numpy(np.array_split(order, steps_per_pass)[position])

    def loss(self, model, index: Tensor) -> Tensor:
        """The ranking term of the balanced losses (losses.mtos_loss) on the kept targets `index`, from the head alone:
        the same value, and the same gradient on the head, as the whole model's loss on those targets."""
        inputs = {name: value[index] for name, value in self.inputs.items()}
        probabilities = torch.softmax(model.score_modes(**inputs).float(), dim=-1)  # [n, K]
        return ranking_cross_entropy(probabilities, self.final_error[index]).mean()
