"""Where a stage's inputs come from: the one command-line convention for naming a world, Oxford
RobotCar runs or a dataset (:func:`add_input_arguments`), a run source (:mod:`mmn.sources`) from a
folder, from RobotCar runs or from a preset and seed, and the kit's thread budget. Every stage's ``main``, the demo and the notebooks resolve their world here, once;
datasets are resolved by :func:`mmn.dataset.resolve_dataset` (the same options, a layer up),
checkpoints by :func:`mmn.checkpoint.resolve_checkpoint`.

Example:
    >>> from mmn.inputs import resolve_world
    >>> world = resolve_world(preset="tiny", seed=0)   # generated if missing  # doctest: +SKIP
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import configs, world as W
from .errors import ConfigError
from .sources import RobotCarRuns, open_source

#: The kit's CPU budget: the machines it is made for have two cores.
MAX_THREADS = 2


def resolve_world(path=None, preset: str | None = None, seed: int = 0, show_progress: bool | None = None):
    """A run source (:mod:`mmn.sources`): a world or RobotCar workspace folder, or a preset and
    seed (the world generated in ``mmn.utils.data_root()`` if missing, with progress bars unless
    ``show_progress`` is False).

    Raises:
        MissingFileError: ``path`` is neither a world nor a RobotCar workspace.
        ConfigError: neither a folder nor a preset.
    """
    if path is not None:
        return open_source(path)
    if preset is None:
        raise ConfigError("give a world folder (--world), RobotCar runs (--runs), or --world-preset "
                          "(and --world-seed)")
    return W.ensure_world(preset, seed=seed, show_progress=show_progress)


def add_input_arguments(parser, *, dataset: bool = True, checkpoint: bool = True,
                        default_world_preset: str | None = None, seed_means_world: bool = True) -> None:
    """The kit's one input convention, for every stage that reads a world or a dataset.

    A stage names its inputs with flags that say what they are: ``--dataset DIR`` (a built dataset),
    ``--world DIR`` (a world folder; a dataset stage builds its dataset if missing), or
    ``--world-preset NAME --world-seed N`` (the world generated under the data root if missing), or
    ``--runs DIR [DIR ...]`` (Oxford RobotCar run folders or folders of runs, with ``--sdk DIR``,
    ``--test-run NAME`` and ``--work DIR``: :meth:`mmn.sources.RobotCarRuns.create`), and
    ``--checkpoint FILE``. ``--seed`` is always the seed of the stage's own random steps, never the
    world's. Read the parsed arguments back with :func:`dataset_from_args` / :func:`world_from_args`.

    Args:
        parser: an ``argparse.ArgumentParser``.
        dataset: add ``--dataset``.
        checkpoint: add ``--checkpoint``.
        default_world_preset: the world preset used when no folder is given (None: one is required).
        seed_means_world: the stage has no seed of its own, and its recorded commands used ``--seed``
            for the world seed: keep that spelling working (hidden).
    """
    g = parser.add_argument_group("inputs")
    if dataset:
        g.add_argument("--dataset", type=Path, default=None, help="a dataset folder (python -m mmn dataset)")
    g.add_argument("--world", type=Path, default=None,
                   help="a world folder" + (" (its dataset is built if missing)" if dataset else ""))
    g.add_argument("--world-preset", default=default_world_preset, choices=configs.names("world"),
                   help="a world preset instead of a folder, generated under the data root if missing"
                        + (f" (default {default_world_preset})" if default_world_preset else ""))
    g.add_argument("--world-seed", type=int, default=0, help="the world's seed (with --world-preset)")
    g.add_argument("--runs", type=Path, nargs="+", default=None, metavar="DIR",
                   help="Oxford RobotCar run folders, or folders of runs (no ground truth needed)")
    g.add_argument("--sdk", type=Path, default=None,
                   help="with --runs: the RobotCar SDK folder holding models/ and extrinsics/ (default "
                        "$MMN_ROBOTCAR_SDK, else beside the runs)")
    g.add_argument("--test-run", default=None,
                   help="with --runs: the held-out traversal (default the paper's, 2014-06-26)")
    g.add_argument("--work", type=Path, default=None,
                   help="with --runs: where maps and datasets go (default: the folder of runs)")
    if checkpoint:
        g.add_argument("--checkpoint", default=None, help="MatchNet checkpoint (default: the shipped one)")
    # the spellings before this convention, so that recorded commands still run
    parser.add_argument("legacy_path", nargs="?", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--preset", dest="world_preset", help=argparse.SUPPRESS)
    if seed_means_world:
        parser.add_argument("--seed", dest="world_seed", type=int, help=argparse.SUPPRESS)


def folder_of(args) -> Path | None:
    """The one input folder the options name (``--dataset``, ``--world``, ``--runs``' workspace or
    the old positional), or None. ``--runs`` makes its workspace (:meth:`RobotCarRuns.create`).

    Raises:
        ConfigError: more than one input given.
    """
    given = [p for p in (getattr(args, "dataset", None), args.world, args.legacy_path) if p is not None]
    runs = getattr(args, "runs", None)
    if len(given) + bool(runs) > 1:
        names = [str(p) for p in given] + (["--runs"] if runs else [])
        raise ConfigError(f"give one input folder (or --runs), not {len(names)} ({', '.join(names)})")
    extra = [f"--{n.replace('_', '-')}" for n in ("sdk", "test_run", "work") if getattr(args, n, None)]
    if extra and not runs:
        raise ConfigError(f"{', '.join(extra)} go with --runs")
    if runs:
        return RobotCarRuns.create(runs, sdk=args.sdk, test_run=args.test_run, work=args.work).path
    return given[0] if given else None


def world_from_args(args, show_progress: bool | None = None):
    """The run source that :func:`add_input_arguments`' options name (see :func:`resolve_world`)."""
    return resolve_world(folder_of(args), args.world_preset, args.world_seed, show_progress=show_progress)


def limit_threads(max_threads: int = MAX_THREADS) -> int:
    """At most ``max_threads`` torch threads (more only oversubscribe a small machine); returns the
    number in use."""
    import torch   # lazy: the data stages that parse inputs need no torch

    if torch.get_num_threads() > max_threads:
        torch.set_num_threads(max_threads)
    return torch.get_num_threads()
