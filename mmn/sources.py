"""Where the pipeline's traversals come from: a generated world, or Oxford RobotCar run folders.

Both are a *run source*: the traversals in time order, the held-out one (the paper's test
traversal) and the mapping ones, each traversal readable as a :class:`mmn.robotcar.RobotCarRun`
with the SDK's ``models/`` and ``extrinsics/``, the two cameras of the paper, and a workspace
folder that holds what the kit derives (``maps/<run>``, ``dataset*/``). Only a synthetic world
knows the truth: ``truth(run)`` is its :class:`mmn.world.GroundTruth`, and None for RobotCar runs.
Every stage reads its traversals through :func:`open_source`; the pipeline never asks which kind
it has beyond ``truth``.

A set of RobotCar runs becomes a workspace with :meth:`RobotCarRuns.create` (``python -m mmn map
--runs ...`` and every stage with ``--runs``): a ``runs.json`` that records where each run and the
SDK folders are and which traversal is held out. The runs themselves are only read.

Example:
    >>> from mmn.sources import RobotCarRuns, open_source
    >>> ws = RobotCarRuns.create(["/data/robotcar"], sdk="/src/robotcar-dataset-sdk")  # doctest: +SKIP
    >>> open_source(ws.path).test_run                                                 # doctest: +SKIP
    '2014-06-26-09-53-12'
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

from .errors import ConfigError, DataFormatError, MissingFileError
from .robotcar import RobotCarRun, RunSet
from .utils import read_json, write_json_atomic
from .world import World

FORMAT = "mmn-robotcar-runs/1"
RUNS_FILE = "runs.json"
#: The paper's held-out traversal: Table I's ``full_test`` (2014-06-26).
PAPER_TEST_RUN_DATE = "2014-06-26"
#: The paper's cameras: the two side-looking mono cameras.
PAPER_CAMERAS = ("mono_left", "mono_right")


def is_run_dir(path) -> bool:
    """A RobotCar traversal folder: it holds ``gps/ins.csv``."""
    return (Path(path) / "gps" / "ins.csv").is_file()


def find_run_dirs(paths: Sequence) -> list[Path]:
    """The RobotCar run folders that ``paths`` name: each is a run folder or a folder of runs.

    Returns the runs sorted by name (their start time).

    Raises:
        MissingFileError: a path does not exist or holds no run.
        ConfigError: two runs share a name.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    found: dict[str, Path] = {}
    for p in map(Path, paths):
        if not p.is_dir():
            raise MissingFileError("not a folder", p)
        runs = [p] if is_run_dir(p) else sorted(c for c in p.iterdir() if c.is_dir() and is_run_dir(c))
        if not runs:
            raise MissingFileError("neither a RobotCar run (gps/ins.csv) nor a folder of runs", p)
        for r in runs:
            r = r.absolute()                 # not resolved: a linked run keeps its link's name
            if r.name in found and found[r.name].resolve() != r.resolve():
                raise ConfigError(f"two runs named {r.name!r}: {found[r.name]} and {r}")
            found[r.name] = r
    return [found[n] for n in sorted(found)]


def find_sdk(sdk, run_dirs: Sequence[Path]) -> tuple[Path, Path]:
    """``(models_dir, extrinsics_dir)``: from ``sdk`` (a folder holding both), else
    ``$MMN_ROBOTCAR_SDK``, else beside the first run, its parent or grand-parent (as
    :class:`mmn.robotcar.RobotCarRun` looks).

    Raises:
        MissingFileError: no such folders, naming where it looked.
    """
    if sdk is not None:
        sdk = Path(sdk)
        dirs = sdk / "models", sdk / "extrinsics"
        for d in dirs:
            if not d.is_dir():
                raise MissingFileError(f"the RobotCar SDK folder has no {d.name}/", sdk)
        return dirs[0].resolve(), dirs[1].resolve()
    run = RobotCarRun(run_dirs[0])
    if run.models_dir is None or run.extrinsics_dir is None:
        missing = " and ".join(n for n, d in (("models/", run.models_dir), ("extrinsics/", run.extrinsics_dir))
                               if d is None)
        raise MissingFileError(f"no {missing} found in $MMN_ROBOTCAR_SDK, the run folder, its parent or "
                               f"grand-parent: pass --sdk (the RobotCar SDK checkout)", run.path)
    return run.models_dir.resolve(), run.extrinsics_dir.resolve()


def paper_test_run(runs: Sequence[str]) -> str:
    """The paper's held-out traversal among ``runs``: the first of 2014-06-26.

    Raises:
        ConfigError: there is none (then name one: ``--test-run``).
    """
    for r in runs:
        if r.startswith(PAPER_TEST_RUN_DATE):
            return r
    raise ConfigError(f"none of the runs is the paper's held-out traversal ({PAPER_TEST_RUN_DATE}-*): name "
                      f"the held-out one with --test-run (runs: {', '.join(runs)})")


class RobotCarRuns(RunSet):
    """A workspace over Oxford RobotCar run folders (``runs.json``); no ground truth.

    The same interface as :class:`mmn.world.World` where the pipeline reads it: ``path`` (the
    workspace), ``runs``, ``test_run``, ``train_runs``, ``cameras``, ``run(name)``,
    ``run_dir(name)``, ``truth(name)`` (None), ``meta``, ``models_dir``, ``extrinsics_dir``.
    """

    has_truth = False
    preset = None
    seed = None

    def __init__(self, path):
        self.path = Path(path)
        meta_path = self.path / RUNS_FILE
        if not meta_path.exists():
            raise MissingFileError(f"{RUNS_FILE} not found: not a RobotCar workspace (python -m mmn map "
                                   "--runs ... makes one)", meta_path)
        self.meta = read_json(meta_path)
        if self.meta.get("format") != FORMAT:
            raise DataFormatError(f"not an mmn RobotCar workspace (format {self.meta.get('format')!r}, "
                                  f"expected {FORMAT!r})", meta_path)
        for key in ("runs", "test_run", "models", "extrinsics", "cameras"):
            if key not in self.meta:
                raise DataFormatError(f"{RUNS_FILE} lacks {key!r}", meta_path)
        if self.meta["test_run"] not in self.meta["runs"]:
            raise DataFormatError(f"test_run {self.meta['test_run']!r} is not one of the runs", meta_path)

    @classmethod
    def create(cls, runs: Sequence, sdk=None, test_run: str | None = None, work=None,
               cameras: Sequence[str] | None = None) -> "RobotCarRuns":
        """The workspace of the RobotCar runs that ``runs`` name (see :func:`find_run_dirs`).

        Args:
            runs: run folders and/or folders of runs.
            sdk: the SDK folder with ``models/`` and ``extrinsics/`` (see :func:`find_sdk`).
            test_run: the held-out traversal (default: the paper's, :func:`paper_test_run`).
            work: the workspace folder (default: the folder of runs, or the runs' common parent).
            cameras: the cameras used (default: the paper's two, those every run has).

        Returns:
            The workspace, its ``runs.json`` written (atomically) or found identical.

        Raises:
            ConfigError: the workspace already records other runs, SDK or held-out traversal.
        """
        dirs = find_run_dirs(runs)
        names = [d.name for d in dirs]
        test = test_run or paper_test_run(names)
        if test not in names:
            raise ConfigError(f"--test-run {test!r} is not one of the runs ({', '.join(names)})")
        if len(names) < 2:
            raise ConfigError("at least two runs: the held-out traversal and one to map and train on")
        models, extrinsics = find_sdk(sdk, dirs)
        if cameras is None:
            cameras = [c for c in PAPER_CAMERAS if all((d / f"{c}.timestamps").exists() for d in dirs)]
            if not cameras:
                raise MissingFileError(f"no run has both {' and '.join(PAPER_CAMERAS)} timestamps", dirs[0])
        if work is None:
            given = [Path(p) for p in ([runs] if isinstance(runs, (str, os.PathLike)) else runs)]
            work = given[0] if len(given) == 1 and not is_run_dir(given[0]) else \
                Path(os.path.commonpath([str(d.parent) for d in dirs]))
        work = Path(work)
        meta = {"format": FORMAT, "runs": names, "test_run": test,
                "run_paths": {d.name: str(d) for d in dirs}, "models": str(models),
                "extrinsics": str(extrinsics), "cameras": list(cameras)}
        path = work / RUNS_FILE
        if path.exists():
            old = read_json(path)
            differs = [k for k in ("runs", "test_run", "run_paths", "models", "extrinsics", "cameras")
                       if old.get(k) != meta[k]]
            if differs:
                raise ConfigError(f"this workspace records other {', '.join(differs)}; its maps and "
                                  f"datasets belong to those: use another --work folder", path)
        else:
            work.mkdir(parents=True, exist_ok=True)
            write_json_atomic(path, meta)
        return cls(work)

    def __repr__(self) -> str:
        return f"RobotCarRuns({str(self.path)!r}, runs={len(self.runs)}, test_run={self.test_run!r})"

    @property
    def cameras(self) -> list[str]:
        return list(self.meta["cameras"])

    @property
    def models_dir(self) -> Path:
        return Path(self.meta["models"])

    @property
    def extrinsics_dir(self) -> Path:
        return Path(self.meta["extrinsics"])

    def _check(self, name: str) -> None:
        if name not in self.meta["runs"]:
            raise MissingFileError(f"no run {name!r} in this workspace (runs: {', '.join(self.runs)})",
                                   self.path / RUNS_FILE)

    def run_dir(self, name: str) -> Path:
        self._check(name)
        return Path(self.meta["run_paths"][name])

    def run(self, name: str) -> RobotCarRun:
        return RobotCarRun(self.run_dir(name), models_dir=self.models_dir, extrinsics_dir=self.extrinsics_dir)

    def truth(self, name: str) -> None:
        """RobotCar runs have no ground truth: what needs it says "not available"."""
        self._check(name)
        return None


def open_source(path) -> "World | RobotCarRuns":
    """The run source in ``path``: a generated world (``world.json``) or a RobotCar workspace
    (``runs.json``).

    Raises:
        MissingFileError: neither.
    """
    p = Path(path)
    if (p / "world.json").exists() or (p / "generation.json").exists():
        return World(p)
    if (p / RUNS_FILE).exists():
        return RobotCarRuns(p)
    raise MissingFileError(f"neither a generated world (world.json) nor a RobotCar workspace ({RUNS_FILE})", p)

