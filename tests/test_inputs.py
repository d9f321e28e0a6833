"""Input resolution shared by every stage (mmn.inputs, mmn.dataset.resolve_dataset) and the stage runner
(mmn.utils.run_stage)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mmn import dataset as D, inputs
from mmn.errors import ConfigError, MissingFileError
from mmn.utils import json_default, round_floats, run_stage

from test_retrieval import demo_dataset


def test_resolve_world_and_dataset_from_folders(tmp_path_factory, tmp_path):
    info = demo_dataset(tmp_path_factory)
    assert D.resolve_dataset(info.root).root == info.root              # a dataset folder
    assert inputs.resolve_world(info.world_path).path == info.world_path
    with pytest.raises(MissingFileError, match="neither a dataset"):
        D.resolve_dataset(tmp_path)
    with pytest.raises(MissingFileError, match="neither a generated world .* nor a RobotCar workspace"):
        inputs.resolve_world(tmp_path)
    with pytest.raises(ConfigError):
        D.resolve_dataset()
    with pytest.raises(ConfigError):
        inputs.resolve_world()



def test_dataset_no_progress_reaches_the_world_it_generates(monkeypatch):
    """``python -m mmn dataset --world-preset P --no-progress`` generates a missing world without bars."""
    from mmn.dataset import cli

    asked = {}

    class Stop(Exception):
        pass

    def ensure_world(preset, seed=0, **kwargs):
        asked.update(kwargs, preset=preset, seed=seed)
        raise Stop

    monkeypatch.setattr(inputs.W, "ensure_world", ensure_world)
    with pytest.raises(Stop):
        cli.main(["--world-preset", "tiny", "--world-seed", "3", "--no-progress"])
    assert asked == {"preset": "tiny", "seed": 3, "show_progress": False}
    with pytest.raises(Stop):
        cli.main(["--world-preset", "tiny"])
    assert asked["show_progress"] is None                      # the default: bars unless MMN_PROGRESS=0

def test_limit_threads():
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert inputs.limit_threads() == 1                     # fewer than the budget: kept
        assert inputs.limit_threads(1) == 1
    finally:
        torch.set_num_threads(n)
    assert inputs.limit_threads() <= inputs.MAX_THREADS


def test_run_stage_turns_kit_errors_into_one_line(capsys):
    def failing(argv, prog):
        raise MissingFileError("no such thing", "/some/file")

    assert run_stage(failing, "map", []) == 1
    assert capsys.readouterr().err.strip() == "mmn map: error: /some/file: no such thing"
    assert run_stage(lambda argv, prog: None, "map", []) == 0

    def other(argv, prog):
        raise RuntimeError("a bug, not bad input")

    with pytest.raises(RuntimeError):                          # only the kit's own errors
        run_stage(other, "map", [])


def test_round_floats_and_json_default(tmp_path):
    assert round_floats({"a": [0.1 + 0.2, 3], "b": np.float64(1 / 3), "c": "x", "d": True}) == \
        {"a": [0.3, 3], "b": 0.333333333, "c": "x", "d": True}
    assert round_floats(float("nan")) != round_floats(float("nan"))           # NaN stays NaN
    text = json.dumps({"p": tmp_path, "a": np.arange(2), "s": np.int64(3)}, default=json_default)
    assert json.loads(text) == {"p": str(tmp_path), "a": [0, 1], "s": 3}
    with pytest.raises(TypeError):
        json.dumps({"o": object()}, default=json_default)
    assert json.dumps({"o": 1j}, default=lambda o: json_default(o, strict=False)) == '{"o": "1j"}'
