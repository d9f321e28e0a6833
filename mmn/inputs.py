"""Where a stage's inputs come from: a world or a dataset from a folder or from a preset and seed,
and the kit's thread budget. Every stage's ``main``, the demo and the notebooks resolve their inputs
here, once; checkpoints are resolved by :func:`mmn.checkpoint.resolve_checkpoint`.

Example:
    >>> from mmn.inputs import resolve_dataset
    >>> info = resolve_dataset(preset="tiny", seed=0)   # generated and mined if missing  # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path

import torch

from . import dataset as D, world as W
from .errors import ConfigError, MissingFileError

#: The kit's CPU budget: the machines it is made for have two cores.
MAX_THREADS = 2


def resolve_world(path=None, preset: str | None = None, seed: int = 0) -> W.World:
    """A :class:`mmn.world.World` from a world folder, or from a preset and seed (generated in
    ``mmn.utils.data_root()`` if missing).

    Raises:
        MissingFileError: ``path`` is not a world folder.
        ConfigError: neither a folder nor a preset.
    """
    if path is not None:
        p = Path(path)
        if not (p / "world.json").exists():
            raise MissingFileError("not a world folder (no world.json)", p)
        return W.World(p)
    if preset is None:
        raise ConfigError("give a world folder, or --preset (and --seed)")
    return W.ensure_world(preset, seed=seed)


def resolve_dataset(path=None, preset: str | None = None, seed: int = 0, *,
                    held_out_only: bool = False) -> D.DatasetInfo:
    """A :class:`mmn.dataset.DatasetInfo` from a dataset folder, a world folder (its dataset is
    built if missing) or a preset and seed (the world is generated if missing).

    Raises:
        MissingFileError: ``path`` is neither a dataset nor a world folder.
        ConfigError: neither a folder nor a preset.
    """
    if path is not None:
        p = Path(path)
        if (p / "dataset.json").exists():
            return D.DatasetInfo(p)
        if (p / "world.json").exists():
            return D.ensure_dataset(W.World(p), held_out_only=held_out_only)
        raise MissingFileError("neither a dataset (dataset.json) nor a world (world.json) folder", p)
    if preset is None:
        raise ConfigError("give a dataset or world folder, or --preset (and --seed)")
    return D.ensure_dataset(W.ensure_world(preset, seed=seed), held_out_only=held_out_only)


def add_input_arguments(parser) -> None:
    """The input options of every stage that reads a dataset and a checkpoint: a positional
    dataset or world folder, ``--preset`` and ``--seed`` instead of it, ``--checkpoint``
    (resolve them with :func:`resolve_dataset` and :func:`mmn.checkpoint.resolve_checkpoint`)."""
    parser.add_argument("path", nargs="?", default=None, help="a dataset folder or a world folder")
    parser.add_argument("--preset", default=None, help="world preset instead of a folder (tiny, small, full)")
    parser.add_argument("--seed", type=int, default=0, help="world seed (with --preset)")
    parser.add_argument("--checkpoint", default=None, help="MatchNet checkpoint (default: the shipped one)")


def limit_threads(max_threads: int = MAX_THREADS) -> int:
    """At most ``max_threads`` torch threads (more only oversubscribe a small machine); returns the
    number in use."""
    if torch.get_num_threads() > max_threads:
        torch.set_num_threads(max_threads)
    return torch.get_num_threads()
