"""Saving and loading MacFormer checkpoints (plain tensors and dicts: `weights_only` loads)."""

from __future__ import annotations

from pathlib import Path

import torch

from macformer.model.config import TRAINING_ONLY_FIELDS, MacFormerConfig
from macformer.model.macformer import RANKING_HEAD_MODULES, MacFormer
from macformer.model.mixture import ModeMixture
from macformer.thresholds import MISS_THRESHOLD_M

FORMAT = "macformer-checkpoint/1"
MIXTURE_FORMAT = "macformer-mixture/1"


def save_checkpoint(path: str | Path, model: MacFormer, **extra) -> None:
    """Write the config, the weights and any `extra` (plain data: numbers, strings, dicts, tensors)."""
    torch.save({"format": FORMAT, "config": model.config.to_dict(), "state_dict": model.state_dict(), **extra}, path)


def _read(path: str | Path, map_location: str) -> dict:
    """The checkpoint dict of a MacFormer or mixture file. Never unpickles arbitrary objects."""
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise FileNotFoundError(f"no checkpoint at {path}") from None
    except Exception as error:  # torch raises several types for a file that is not a checkpoint
        raise ValueError(f"{path}: cannot be read as a MacFormer checkpoint ({type(error).__name__})") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") not in (FORMAT, MIXTURE_FORMAT):
        raise ValueError(f"{path}: not a MacFormer checkpoint (expected format {FORMAT!r})")
    return checkpoint


def _network(config: dict, state_dict: dict) -> MacFormer:
    model = MacFormer(MacFormerConfig.from_dict(config))
    model.load_state_dict(state_dict)
    return model.eval()


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[MacFormer, dict]:
    """(one network in eval mode, the whole checkpoint dict): what training, averaging and the probes take."""
    checkpoint = _read(path, map_location)
    if checkpoint["format"] == MIXTURE_FORMAT:
        raise ValueError(
            f"{path}: a mixture of networks ({MIXTURE_FORMAT}); it predicts and exports, "
            "but only a single network's checkpoint can be trained, averaged or probed"
        )
    return _network(checkpoint["config"], checkpoint["state_dict"]), checkpoint


def load_model(path: str | Path, map_location: str = "cpu") -> tuple[MacFormer | ModeMixture, dict]:
    """(the network or mixture in eval mode, the whole checkpoint dict): what prediction and export take."""
    checkpoint = _read(path, map_location)
    if checkpoint["format"] == FORMAT:
        return _network(checkpoint["config"], checkpoint["state_dict"]), checkpoint
    components = []
    for component in checkpoint["components"]:
        network_state = component["state_dict"]
        heads = [_network(component["config"], {**network_state, **head}) for head in component["heads"]]
        components.append([_network(component["config"], network_state), *heads])
    networks = [network for component in components for network in component]
    for network in networks[1:]:
        share_equal_weights(network, networks[0])
    for network, *heads in components:
        for head in heads:
            share_equal_weights(head, network)
    mixture = ModeMixture(components, checkpoint["merge_radius_m"])
    if "pooled_ranking" in checkpoint:
        mixture.add_pooled_ranking().load_state_dict(checkpoint["pooled_ranking"])
    return mixture.eval(), checkpoint


def is_mixture(path: str | Path) -> bool:
    """Whether the checkpoint at path is a mixture (macformer mix) rather than one network."""
    return _read(path, "cpu")["format"] == MIXTURE_FORMAT


def save_pooled_mixture(path: str | Path, mixture: ModeMixture, record: dict, **extra) -> None:
    """Write a mixture read from the checkpoint dict `record` with its pooled ranking's weights, plus `extra`
    (what `macformer train` keeps to resume); the components are stored as `record` stores them."""
    if mixture.pooled_ranking is None:
        raise ValueError("this mixture has no pooled ranking to save; `macformer mix` writes a plain one")
    torch.save(
        {
            "format": MIXTURE_FORMAT,
            "components": record["components"],
            "merge_radius_m": record["merge_radius_m"],
            "pooled_ranking": mixture.pooled_ranking.state_dict(),
            **extra,
        },
        path,
    )


def share_equal_weights(network: MacFormer, source: MacFormer) -> None:
    """Point network's submodules and own parameters at source's where they hold equal weights (a mixture's networks
    often share their encoder): one copy in memory and in the exported graph; both networks still run them. The
    answers are unchanged: the weights are equal."""
    for name, module in list(network.named_children()):
        theirs = getattr(source, name, None)
        if type(theirs) is type(module) and _equal_states(module.state_dict(), theirs.state_dict()):
            setattr(network, name, theirs)
    for name, parameter in list(network.named_parameters(recurse=False)):
        theirs = getattr(source, name, None)
        if isinstance(theirs, torch.nn.Parameter) and theirs.shape == parameter.shape and torch.equal(theirs, parameter):
            setattr(network, name, theirs)


def _equal_states(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k].shape == b[k].shape and torch.equal(a[k], b[k]) for k in a)


def save_mixture(components: list[list[str | Path]], target: str | Path, merge_radius_m: float = MISS_THRESHOLD_M) -> None:
    """Write the mixture of `components` (model/mixture.py): each a network's checkpoint and, after it, checkpoints
    of more ranking heads of that network, whose other weights must be the network's (only the head is stored)."""
    modules, stored = [], []
    for paths in components:
        network, checkpoint = load_checkpoint(paths[0])
        own = network.state_dict()
        heads = [load_checkpoint(path)[0] for path in paths[1:]]
        for path, head in zip(paths[1:], heads):
            state = head.state_dict()
            differs = [
                name
                for name in own
                if not name.startswith(RANKING_HEAD_MODULES) and (name not in state or not torch.equal(own[name], state[name]))
            ]
            if _network_config(head) != _network_config(network) or differs:
                raise ValueError(
                    f"{path}: not a ranking head of {paths[0]} (its config or its weights outside the "
                    f"ranking head differ{': ' + ', '.join(differs[:3]) if differs else ''})"
                )
        modules.append([network, *heads])
        stored.append(
            {
                "config": network.config.to_dict(),
                "state_dict": own,
                "sources": [str(path) for path in paths],
                "heads": [
                    {name: value for name, value in head.state_dict().items() if name.startswith(RANKING_HEAD_MODULES)}
                    for head in heads
                ],
                "training": checkpoint.get("training"),
            }
        )
    ModeMixture(modules, merge_radius_m)  # refuses components that cannot be mixed
    torch.save({"format": MIXTURE_FORMAT, "components": stored, "merge_radius_m": merge_radius_m}, target)


def load_compatible(model: MacFormer, source: MacFormer) -> list[str]:
    """Copy into model every parameter of source with the same name, shape and meaning; returns the rest.

    The decoder's output layer and the motion-capture head mean motion in the paper's
    decoder and corrections to a kinematic rollout in an anchored one: copied across, they
    would add the anchor's motion to motion already predicted (every speed doubled), so
    they start fresh.
    """
    own, theirs = model.state_dict(), source.state_dict()
    anchored = ("decoder_out.", "capture_head.") if model.config.anchor != source.config.anchor else ()
    fresh = [
        name
        for name, value in own.items()
        if name not in theirs or theirs[name].shape != value.shape or name.startswith(anchored)
    ]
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
            raise ValueError(
                f"{path}: its config differs from {sources[0]}'s in {', '.join(changed)}; only one architecture can be averaged"
            )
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
    record = [
        {"checkpoint": str(path), "step": checkpoint.get("step"), "training": checkpoint.get("training")}
        for path, (_, checkpoint) in zip(sources, loaded)
    ]
    save_checkpoint(target, first_model, averaged_from=record, **extra)


def release_checkpoint(source: str | Path, target: str | Path, **extra) -> None:
    """Copy only the config and weights of a training checkpoint (no optimizer state), plus `extra`; of a mixture's
    pooled-ranking run, the mixture with its pooled ranking."""
    model, checkpoint = load_model(source)
    kept = dict(step=checkpoint.get("step"), best_validation_minFDE=checkpoint.get("best"), **extra)
    if isinstance(model, ModeMixture):
        save_pooled_mixture(target, model, checkpoint, **kept)
    else:
        save_checkpoint(target, model, **kept)
