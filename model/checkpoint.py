"""Saving and loading MacFormer checkpoints (plain tensors and dicts: `weights_only` loads)."""

from __future__ import annotations

from pathlib import Path

import torch

from macformer.model.config import TRAINING_ONLY_FIELDS, MacFormerConfig
from macformer.model.macformer import MacFormer

FORMAT = "macformer-checkpoint/1"


def save_checkpoint(path: str | Path, model: MacFormer, **extra) -> None:
    """Write the config, the weights and any `extra` (plain data: numbers, strings, dicts, tensors)."""
    torch.save({"format": FORMAT, "config": model.config.to_dict(), "state_dict": model.state_dict(), **extra}, path)


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[MacFormer, dict]:
    """(model in eval mode, the whole checkpoint dict). Never unpickles arbitrary objects."""
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise FileNotFoundError(f"no checkpoint at {path}") from None
    except Exception as error:  # torch raises several types for a file that is not a checkpoint
        raise ValueError(f"{path}: cannot be read as a MacFormer checkpoint ({type(error).__name__})") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != FORMAT:
        raise ValueError(f"{path}: not a MacFormer checkpoint (expected format {FORMAT!r})")
    model = MacFormer(MacFormerConfig.from_dict(checkpoint["config"]))
    model.load_state_dict(checkpoint["state_dict"])
    return model.eval(), checkpoint


def load_compatible(model: MacFormer, source: MacFormer) -> list[str]:
    """Copy into model every parameter of source with the same name, shape and meaning; returns the rest.

    The decoder's output layer and the motion-capture head mean motion in the paper's
    decoder and corrections to a kinematic rollout in an anchored one: copied across, they
    would add the anchor's motion to motion already predicted (every speed doubled), so
    they start fresh.
    """
    own, theirs = model.state_dict(), source.state_dict()
    anchored = ("decoder_out.", "capture_head.") if model.config.anchor != source.config.anchor else ()
    fresh = [name for name, value in own.items()
             if name not in theirs or theirs[name].shape != value.shape or name.startswith(anchored)]
    model.load_state_dict({**own, **{name: theirs[name] for name in own if name not in fresh}})
    return fresh


def _network_config(model: MacFormer) -> dict:
    """The config fields that define the network (with defaults filled: a checkpoint older than a field has its default)."""
    return {k: v for k, v in model.config.to_dict().items() if k not in TRAINING_ONLY_FIELDS}


def average_checkpoints(sources: list[str | Path], target: str | Path, **extra) -> None:
    """Write the uniform average of the weights of `sources` (a "model soup", Wortsman et al. 2022).

    Meant for runs fine-tuned from one another (one loss basin): the average of a model and its
    continuation keeps what both learned and is less tied to either run's last batches. Every
    source must have the same network (config fields that only change the training loss may
    differ; the average keeps the first's); integer buffers must be equal. The record lists
    each source's own training record."""
    if len(sources) < 2:
        raise ValueError(f"averaging needs at least two checkpoints, got {len(sources)}")
    loaded = [load_checkpoint(path) for path in sources]
    first_model = loaded[0][0]
    first = _network_config(first_model)
    for path, (model, _) in zip(sources[1:], loaded[1:]):
        config = _network_config(model)
        if config != first:
            changed = sorted(k for k in first if first[k] != config[k])
            raise ValueError(f"{path}: its config differs from {sources[0]}'s in {', '.join(changed)}; "
                             "only one architecture can be averaged")
    states = [model.state_dict() for model, _ in loaded]
    averaged = {}
    for name, value in states[0].items():
        if value.is_floating_point():
            averaged[name] = (sum(state[name].double() for state in states) / len(states)).to(value.dtype)
        elif all(torch.equal(state[name], value) for state in states[1:]):
            averaged[name] = value
        else:
            raise ValueError(f"{name}: an integer buffer that differs between the checkpoints cannot be averaged")
    first_model.load_state_dict(averaged)
    record = [{"checkpoint": str(path), "step": checkpoint.get("step"), "training": checkpoint.get("training")}
              for path, (_, checkpoint) in zip(sources, loaded)]
    save_checkpoint(target, first_model, averaged_from=record, **extra)


def release_checkpoint(source: str | Path, target: str | Path, **extra) -> None:
    """Copy only the config and weights of a training checkpoint (no optimizer state), plus `extra`."""
    model, checkpoint = load_checkpoint(source)
    save_checkpoint(target, model, step=checkpoint.get("step"), best_validation_minFDE=checkpoint.get("best"), **extra)
