"""The benchmarks' copy of the recipes' settings (benchmarks/_common.py) against the recipes' hydra config.

The benchmarks import no recipe, so they hold the defaults they read as constants; this test composes the recipes'
config (recipes/config, read as data) and fails naming the first key whose value the copy no longer matches."""

import importlib.util
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "recipes" / "config"


def _common():
    spec = importlib.util.spec_from_file_location("bench_common", ROOT / "benchmarks" / "_common.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _mismatches(copy, recipe, path=""):
    for key, value in copy.items():
        where = f"{path}{key}"
        if key not in recipe:
            yield f"{where}: not in the recipe's config"
        elif isinstance(value, dict):
            yield from _mismatches(value, recipe[key], where + ".")
        elif value != recipe[key]:
            yield f"{where}: benchmarks {value!r}, recipe {recipe[key]!r}"


@pytest.mark.parametrize("overrides", [[], ["preset=debug"], *[[f"env={s}"] for s in
                                                                   ("dmc", "metaworld", "robosuite", "kitchen")]],
                         ids=["default", "debug", "dmc", "metaworld", "robosuite", "kitchen"])
def test_dreamer_settings_are_the_recipes(overrides):
    common = _common()
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        recipe = OmegaConf.to_container(compose("config", overrides=overrides), resolve=True)
    copy = OmegaConf.to_container(common.settings(overrides, presets=common.DREAMER_PRESETS))
    assert list(_mismatches(copy, recipe)) == []


def test_probing_settings_are_the_recipes():
    common = _common()
    with initialize_config_dir(config_dir=str(CONFIG / "probing"), version_base="1.3"):
        recipe = OmegaConf.to_container(compose("config"), resolve=True)
    copy = OmegaConf.to_container(common.settings([], defaults=common.PROBING, env=None))
    assert list(_mismatches(copy, recipe)) == []
