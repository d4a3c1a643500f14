"""The copies of the recipes' settings (benchmarks/_common.py, tests/agents.py) against the recipes' hydra config.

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


def test_the_tests_agents_are_the_recipes():
    """tests/agents.py's copy (the recipe's agent, optimizer and env groups for the tests) against the config."""
    import agents

    def composed(*overrides):
        with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
            return OmegaConf.to_container(compose("config", overrides=list(overrides)), resolve=True)

    default, debug = composed(), composed("preset=debug")
    for copy, cfg in ((agents.DREAMER, default), (agents.DEBUG_DREAMER, debug)):
        assert copy == {k: {**cfg["networks"], **cfg["loss"]}[k] for k in copy}
    m = default["mist"]
    assert agents.MIST_STRUCTURE == {"cover": m["cover"], "use_mask": m["mask"], "mine_hidden": m["mine_hidden"],
                                     "gate": m["gate"], "masked_dynamics": m["sufficiency_horizon"] > 1}
    assert agents.MIST_LOSS == {"use_task": False, "lambda_sufficiency": m["sufficiency"],
                                "mi_weight_end": m["mi_weight"], "sparsity_end": m["sparsity"],
                                "schedule_start": m["schedule_start"], "schedule_end": m["schedule_end"],
                                "sufficiency_horizon": m["sufficiency_horizon"]}
    o = default["optim"]
    assert agents.OPTIM == {"model_lr": o["model_lr"], "lr": o["lr"], "structure_lr": m["lr"], "agc": o["agc"],
                            "warmup_steps": o["warmup_steps"], "foreach": o["foreach"]}
    for suite, task in agents.TASKS.items():
        env = composed(f"env={suite}")["env"]
        assert env["task"] == task, suite
        if suite != "factored":
            copy = agents.SUITE_ENV[suite]
            assert {k: env.get(k, False) for k in copy if k != "suite_kwargs"} == {
                k: v for k, v in copy.items() if k != "suite_kwargs"}, suite
