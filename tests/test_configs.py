"""The one registry of named configurations and the config base class (mmn.configs), and the one
command-line convention for inputs (mmn.inputs.add_input_arguments)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from mmn import configs
from mmn.errors import ConfigError
from mmn.inputs import add_input_arguments, folder_of


def test_every_kind_has_names_and_each_config_round_trips():
    for kind in configs.KIND_OWNERS:
        names = configs.names(kind)
        assert names, kind
        for name in names:
            cfg = configs.get(kind, name)
            assert isinstance(cfg, configs.Config), (kind, name)
            d = cfg.to_dict()
            assert json.loads(json.dumps(d)) == d                      # JSON-ready
            assert type(cfg).from_dict(d) == cfg, (kind, name)         # nested configs and tuples back
            assert configs.describe(kind)[name], (kind, name)


def test_the_registry_holds_what_the_stages_use():
    assert configs.get("mining", "authors-code").min_views == 4
    assert configs.get("map", "paper").ground == "plane"
    assert configs.get("model", "tiny").descriptor_dim == 64
    assert configs.get("train", "tiny").resolved().epochs == 3
    assert configs.get("localization", "kit").sampler == "prosac"
    assert configs.get("city", "full").route_length_m == 5000
    world = configs.get("world", "tiny", runs=2, camera_size=128, ins_error=False)
    assert world.runs == 2 and world.camera.size == 128 and not world.ins_error.enabled
    assert world.city == "tiny" and configs.get("city", world.city).route_length_m == 300


def test_overrides_are_validated_and_unknown_names_refused():
    assert configs.get("mining", "paper", occlusion=False).occlusion is False
    paper = configs.get("mining", "paper")
    assert paper.occlusion is True                                     # the registered object is unchanged
    nested = paper.replace(iss={"non_max_radius": 0.5})
    assert nested.iss.non_max_radius == 0.5 and nested.iss.salient_radius == paper.iss.salient_radius
    with pytest.raises(ConfigError, match="unknown field"):
        configs.get("mining", "paper", no_such_field=1)
    with pytest.raises(ConfigError, match="min_views"):
        configs.get("mining", "paper", min_views=0)                    # validation runs on replace
    with pytest.raises(ConfigError, match="choose one of"):
        configs.get("world", "huge")
    with pytest.raises(ConfigError, match="kinds are"):
        configs.get("colour", "red")
    with pytest.raises(ConfigError, match="unknown field"):
        type(paper).from_dict({**paper.to_dict(), "colour": 1})


def test_register_a_derived_configuration():
    base = configs.get("map", "default")
    configs.register("map", "coarse-test", base.replace(grid_cell_m=2.0), "a test entry")
    try:
        assert configs.get("map", "coarse-test").grid_cell_m == 2.0
        assert "coarse-test" in configs.names("map")
    finally:
        configs._REGISTRY["map"].pop("coarse-test")
    with pytest.raises(ConfigError):
        configs.register("map", "bad", 42)


def _parser(**kw):
    p = argparse.ArgumentParser()
    add_input_arguments(p, **kw)
    return p


def test_one_input_convention_with_the_old_spellings_kept():
    p = _parser()
    a = p.parse_args(["--dataset", "D", "--checkpoint", "c.pt"])
    assert folder_of(a) == Path("D") and a.checkpoint == "c.pt" and a.world_preset is None
    a = p.parse_args(["--world-preset", "tiny", "--world-seed", "3"])
    assert folder_of(a) is None and (a.world_preset, a.world_seed) == ("tiny", 3)
    old = p.parse_args(["W", "--preset", "tiny", "--seed", "3"])      # recorded commands still run
    assert folder_of(old) == Path("W") and (old.world_preset, old.world_seed) == ("tiny", 3)
    with pytest.raises(ConfigError, match="one input folder"):
        folder_of(p.parse_args(["--dataset", "D", "--world", "W"]))
    with pytest.raises(SystemExit):
        p.parse_args(["--world-preset", "no-such-preset"])
    own_seed = _parser(dataset=False, checkpoint=False, seed_means_world=False)
    own_seed.add_argument("--seed", type=int, default=7)               # the stage's own seed
    a = own_seed.parse_args(["--world", "W", "--seed", "1"])
    assert a.seed == 1 and a.world_seed == 0
    assert "--world-preset" in _parser(default_world_preset="small").format_help()
