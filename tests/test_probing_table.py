"""The probing table (recipes/probing_table.py, mist_torchrl.exploration) as a user runs it: debug preset."""

import json
import math
import os
import subprocess
import sys

import agents
import pytest
import torch
from conftest import ROOT
from recipe_runner import run_forked
from torchrl.envs import TransformedEnv

from mist_torchrl.envs import FactoredPOMDPEnv, load_spec
from mist_torchrl.exploration import ExplorationData, SkillSetTransform, controllable_factors
from mist_torchrl.training.replay import TRAJ_KEY

RECIPE = ROOT / "recipes" / "probing_table.py"
METHODS = ["random", "diayn", "metra", "mist"]


def run(tmp_path, *overrides, timeout=300, forked=True):
    tmp_path.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    args = [f"hydra.run.dir={tmp_path / 'run'}", *overrides]
    if forked:  # from a process that imported the recipe (tests/recipe_runner.py); False: a fresh interpreter
        return run_forked(RECIPE, *args, cwd=tmp_path, env=env, timeout=timeout)
    return subprocess.run([sys.executable, str(RECIPE), *args],
                          capture_output=True, text=True, timeout=timeout, cwd=tmp_path, env=env)


@pytest.fixture(scope="module")
def debug_table(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("probing")
    out = tmp / "table.json"
    proc = run(tmp, "preset=debug", f"out={out}", "progress=false")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text()), proc.stdout


def test_debug_table_has_every_method_and_factor(debug_table):
    table, stdout = debug_table
    assert table["setup"]["env"] == "factored/probe_mass" and table["setup"]["probe"]["init"] == "uniform"
    assert table["setup"]["probe"]["hidden_factors"] == ["mass_a", "mass_b"]
    names = list(load_spec("probe_mass").factor_names)  # the default scaffold
    for method in METHODS:
        row = table[method]
        assert sorted(row) == sorted([*names, "average"])
        assert all(math.isfinite(row[n]) for n in row)
        assert row["average"] == pytest.approx(sum(row[n] for n in names) / len(names))
        assert f"| {method} |" in stdout
    assert table["setup"]["frames_per_method"] == 2400
    mist = table["skill_stats"]["mist"]
    assert sum(mist["phase_frames"].values()) == 2400 and len(mist["candidate_scores"]) == 2
    assert mist["kept"] == [min(range(2), key=lambda i: mist["candidate_scores"][i])]  # lowest L_cl is kept
    assert mist["scoring_split"] == "in_sample"  # auto on the debug preset's 4 envs
    for method in ("diayn", "metra", "mist"):
        assert table["skill_stats"][method]["coverage"] > 0


def test_skill_training_learns_in_the_debug_run(debug_table):
    """DIAYN's discriminator beats chance on rollouts of its skills; METRA's skill reward rises under SAC."""
    stats = json.loads(json.dumps(debug_table[0]["skill_stats"]))
    diayn, metra = stats["diayn"], stats["metra"]
    assert diayn["diayn_accuracy"] > diayn["diayn_chance"] + 0.05
    assert metra["intrinsic_reward_last_quarter"] > metra["intrinsic_reward_first_quarter"] + 0.01
    assert metra["metra_phi_spread"] > 0


@pytest.mark.parametrize("override, expected", [
    ("methods=[random,plan3explore]", "methods='plan3explore' is out of range: unknown method; valid choices: "
                                      "random, diayn, metra, mist"),
    ("mist.library=rnd", "mist.library='rnd' is out of range: valid choices: diayn, metra"),
    ("mist.factors=[agent_x,mass]", "mist.factors='mass' is out of range: unknown factor; valid factors"),
    ("mist.candidates=40", "mist.candidates=40 is out of range: the scoring rollouts"),
    ("budget.frames=2500", "budget.frames=2500 is out of range: must be a multiple of budget.frames_per_batch=200"),
    ("budget.num_envs=3 budget.frames_per_batch=201 budget.frames=2412", "budget.num_envs=3 is out of range: mist needs"),
    ("budget.framez=10", "unknown config key 'budget.framez'"),
    ("mist.separability_weight=-0.5", "mist.separability_weight=-0.5 is out of range: must be a number in [0.0, inf]"),
    ("probe.init=box", "probe.init='box' is out of range: valid choices: auto, env, uniform"),
    ("mist.segment_at=middle", "mist.segment_at='middle' is out of range: valid choices: start, end"),
    ("mist.rollout_length=zero", "mist.rollout_length='zero' is out of range: auto (from the spec's reveal horizon) "
                                 "or an integer >= 1"),
    ("mist.segment_window=2", "mist.segment_window=2 is out of range: auto, null (the whole rollout) or an integer >= "
                              "mist.segment_length=4"),
    ("mist.segment_window=40", "mist.segment_window=40 is out of range: at most mist.rollout_length=16"),
    ("mist.scoring=pairs", "mist.scoring='pairs' is out of range: valid choices: per_factor, joint"),
    ("mist.scoring_encoder=library", "mist.scoring_encoder='library' is out of range: needs "
                                     "mist.separability_weight > 0"),
    ("mist.scoring_encoder=own", "mist.scoring_encoder='own' is out of range: valid choices: auto, fresh, library"),
    ("mist.scoring_split=crossfit", "mist.scoring_split='crossfit' is out of range: valid choices: auto, heldout, "
                                     "in_sample"),
    ("mist.scoring_split=heldout", "budget.num_envs=4 is out of range: mist.scoring_split=heldout needs a multiple of 4"),
    ("mist.scoring_split=heldout mist.scoring=per_factor", "mist.scoring_split='heldout' is out of range: needs "
                                                           "mist.scoring=joint"),
    ("env.task=default", "mist.factors='lift' is out of range: unknown factor; valid factors of factored/default"),
    ("preset=huge", "unknown preset 'huge'; valid choices for preset: debug, default"),
    ("skills.input=pixels", "skills.input='pixels' is out of range: valid choices: observation, latent"),
    ("skills.latent_updates_per_frame=0", "skills.latent_updates_per_frame=0 is out of range"),
])
def test_bad_override_fails_in_one_line_before_compute(tmp_path, override, expected):
    proc = run(tmp_path, "preset=debug", *override.split())
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], proc.stderr
    assert not (tmp_path / "run").exists()  # nothing was started


def test_controllable_factors_follow_the_graph():
    assert controllable_factors(load_spec("default")) == ("agent_x", "agent_y", "lamp")
    assert controllable_factors(load_spec("pair_lamp")) == ("agent_x", "agent_y", "lamp", "heat")


def test_skill_set_transform_draws_only_from_its_set():
    skills = torch.nn.functional.normalize(torch.randn(2, 3), dim=-1)
    env = TransformedEnv(FactoredPOMDPEnv("default", num_envs=6), SkillSetTransform(skills, every=2))
    drawn = env.rollout(7)["skill"].reshape(-1, 3)
    distance = (drawn.unsqueeze(1) - skills.unsqueeze(0)).norm(dim=-1).min(1).values
    assert bool((distance < 1e-6).all())
    assert len({tuple(row.tolist()) for row in drawn}) == 2


def test_exploration_data_keeps_trajectories_of_sources_apart():
    from tensordict import TensorDict

    data = ExplorationData()
    for _ in range(2):  # two collectors, each numbering its trajectories from 0 across its batches
        data.new_source()
        for _ in range(2):
            data.extend(TensorDict({TRAJ_KEY: torch.tensor([[0, 0], [1, 1]])}, [2, 2]))
    ids = [b.get(TRAJ_KEY).unique().tolist() for b in data.batches]
    assert ids == [[0, 1], [0, 1], [2, 3], [2, 3]] and data.frames == 16


def test_debug_table_writes_the_generic_exploration_baselines(tmp_path):
    """plan2explore (SAC on ensemble disagreement) and curious_replay (loss-prioritised world-model replay) run at
    random's env-step budget and world-model updates and land in the JSON (smaller than preset=debug)."""
    out = tmp_path / "table.json"
    methods = ["random", "plan2explore", "curious_replay"]
    proc = run(tmp_path, "preset=debug", f"methods=[{','.join(methods)}]", f"out={out}", "progress=false",
               "budget.frames=1600", "world_model.updates=30", "probe.fit_steps=50")
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = json.loads(out.read_text())
    names = list(load_spec("probe_mass").factor_names)  # the default scaffold
    for method in methods:
        assert sorted(table[method]) == sorted([*names, "average"])
        assert all(math.isfinite(v) for v in table[method].values())
        assert f"| {method} |" in proc.stdout
    assert "diayn" not in table and table["setup"]["frames_per_method"] == 1600
    p2e = table["skill_stats"]["plan2explore"]
    assert p2e["sac_updates"] > 0 and p2e["plan2explore_disagreement"] > 0 and p2e["coverage"] > 0
    assert set(table["timing"]) == set(methods)


def test_segments_cut_at_the_rollouts_end_and_probe_starts_uniform():
    """``segment_at="end"`` takes the last k + 1 observations of each intervention rollout; ``init="uniform"``
    probe resets set every factor on [-1, 1] (lift too, which the scaffold's own reset keeps below -0.8)."""
    from mist_torchrl import exploration

    env = FactoredPOMDPEnv("probe_mass", num_envs=4, seed=0)
    names = env.factor_names
    def reseed():
        torch.manual_seed(0)
        env.set_seed(0)

    reseed()
    kwargs = {"factor_names": names, "ranges": {"lift": (-1.0, 1.0)}, "length": 6, "segment_length": 2}
    skills = torch.eye(2)[:1]
    starts = exploration.intervention_segments(env, None, lambda z: env, skills, ["lift"], **kwargs)
    reseed()
    ends = exploration.intervention_segments(env, None, lambda z: env, skills, ["lift"], segment_at="end", **kwargs)
    reseed()
    values = torch.tensor([-0.5, 0.5, -0.5, 0.5])
    reset = env.reset_with({"lift": values})
    roll = env.rollout(6, tensordict=reset, auto_reset=False)
    obs = torch.cat([roll["observation"][:, :1], roll["next", "observation"]], 1)
    assert torch.allclose(starts["segments", "anchor"][0, 0], obs[:, :3])
    assert torch.allclose(ends["segments", "anchor"][0, 0], obs[:, -3:])
    with pytest.raises(ValueError, match="segment_at"):
        exploration.intervention_segments(env, None, lambda z: env, skills, ["lift"], segment_at="middle", **kwargs)
    many = FactoredPOMDPEnv("probe_mass", num_envs=256, seed=0)
    td = many.reset(exploration.uniform_factor_reset(256, many.spec_.num_factors))
    lift = td["state_factors"][:, names.index("lift")]
    assert lift.min() < -0.8 and lift.max() > 0.8 and (many.reset()["state_factors"][:, 1] <= -0.8).all()


def test_interventions_reach_the_env_under_transforms():
    """The recipe's envs are ``TransformedEnv``s (InitTracker; the skill library's transforms on top): the probe's
    uniform reset and mist's intervention rollouts must set the factors there too (``TransformedEnv`` drops an
    intervention inside the reset tensordict; ``rollout_policy`` passes it as the reset keyword)."""
    from torchrl.envs import InitTracker

    from mist_torchrl import exploration

    env = TransformedEnv(FactoredPOMDPEnv("probe_mass", num_envs=8, seed=0), InitTracker())
    names = list(env.base_env.factor_names)
    torch.manual_seed(0)
    reset = exploration.uniform_factor_reset(8, len(names))
    roll = exploration.rollout_policy(env, None, 3, reset)
    assert torch.allclose(roll["state_factors"][:, 0], reset["intervention", "values"])
    library = exploration.SkillLibrary("metra", 32, env.action_spec, skill_dim=4, num_cells=16, depth=1)
    data = ExplorationData()
    exploration.intervention_segments(env, library.actor, lambda z: library.make_env(env, z),
                                      exploration.prior_skills(1, 4, 0), ["mass_a"], factor_names=names,
                                      ranges={"mass_a": (-1.0, 1.0)}, length=4, segment_length=2, data=data)
    mass = data.batches[0]["state_factors"][:, 0, names.index("mass_a")]
    assert torch.allclose(mass, torch.tensor([-0.75, -0.25, 0.25, 0.75]).repeat(2))


def test_debug_mist_with_separability_in_the_skill_reward(tmp_path):
    """``mist.separability_weight > 0``: mist trains its own library with paired intervention rounds; every env
    step is counted, and the rounds' encoder learns (accuracy above the 1 / (V - 1 + 1) = 0.5 chance of V = 2)."""
    out = tmp_path / "sep.json"
    proc = run(tmp_path, "preset=debug", "methods=[metra,mist]", "mist.separability_weight=10", f"out={out}",
               "progress=false")
    assert proc.returncode == 0, proc.stderr[-3000:]
    stats = json.loads(out.read_text())["skill_stats"]
    assert stats["mist"]["library_rounds"] == 2 and stats["mist"]["library_round_frames"] == 128
    assert stats["mist"]["library_separability_accuracy_last"] > 0.5
    assert "library_rounds" not in stats["metra"]
    # the debug preset's rollout_length=16 and factors [lift, mass_a]: the masses show after h = 42 steps, so the
    # auto window is one segment (k = 4) at the rollouts' end; the candidates are scored by the library's encoder
    lengths = stats["mist"]["lengths"]
    assert lengths == {"rollout_length": 16, "segment_window": 4, "reveal_horizon": 42}
    assert stats["mist"]["scoring"] == "joint" and stats["mist"]["scoring_encoder"] == "library"
    assert stats["mist"]["phase_frames"]["scoring"] == 2 * 4 * 16  # candidates x num_envs x rollout_length


ROBOSUITE_TINY = ("preset=debug", "env=robosuite", "env.task=probe", "env.horizon=24", "probe.steps=24",
                  "mist.factors=hidden", "mist.rollout_length=16", "mist.segment_window=8", "mist.probing_fraction=0.5")


@pytest.mark.slow
@pytest.mark.robosuite
def test_robosuite_probe_scene_table_has_the_papers_columns(tmp_path):
    """``env=robosuite env.task=probe``: the table in the paper's columns, ``Size`` undefined (the cubes never
    change size), the average over the paper's six columns, the per-factor R^2 kept in the JSON; mist scores its
    candidates on held-out paired sets of the scene's variants."""
    pytest.importorskip("robosuite")
    out = tmp_path / "table.json"
    proc = run(tmp_path, *ROBOSUITE_TINY, "methods=[random,mist]", "budget.frames=800", "budget.num_envs=8",
               "world_model.updates=10",
               "probe.episodes=4", "probe.envs=2", "coverage.episodes=2", "obs_norm.episodes=2", f"out={out}",
               "progress=false")
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = json.loads(out.read_text())
    assert table["setup"]["env"] == "robosuite/probe" and table["setup"]["probe"]["init"] == "env"
    assert table["setup"]["observation_norm"] is True  # obs_norm.enabled=auto: on for the scene
    columns = ["Size", "C-pos", "C-orient", "G-pos", "G-orient", "G-openness", "C-mass", "C-friction"]
    paper = ["C-pos", "C-orient", "G-pos", "G-orient", "G-openness", "C-mass"]
    for method in ("random", "mist"):
        row = table[method]
        assert list(row) == [*columns, "average"]
        assert math.isnan(row["Size"])
        defined = [row[c] for c in paper if not math.isnan(row[c])]
        assert row["average"] == pytest.approx(sum(defined) / len(defined))
        assert len(table["per_factor"][method]) == 44 + 1  # every state factor, and their average
        assert f"| {method} |" in proc.stdout
    mist = table["skill_stats"]["mist"]
    assert mist["scoring"] == "joint" and mist["lengths"]["reveal_horizon"] is None
    assert mist["scoring_split"] == "heldout"  # auto on 8 envs, as preset=robosuite_small: 2 variants per set
    assert mist["infonce_identical"] == pytest.approx(math.log(2))
    assert sum(mist["phase_frames"].values()) == 800 and mist["coverage"] > 0


@pytest.mark.robosuite
@pytest.mark.parametrize("override, expected", [
    ("env.task=lift", "env.task='lift' is out of range: valid choices for env=robosuite: probe"),
    ("env.parallel=true", "env.parallel=True is out of range: must be false"),
    ("probe.init=uniform", "probe.init='uniform' is out of range: auto or env on the RoboSuite scene"),
    ("mist.scoring=per_factor", "mist.scoring='per_factor' is out of range: must be joint on the RoboSuite scene"),
    ("mist.factors=[eef_x]", "mist.factors=['eef_x'] is out of range: no probe variant changes any of ['eef_x']"),
    ("env.probe_variant=3", "env.probe_variant=3 is out of range: must be null"),
    ("obs_norm.enabled=maybe", "obs_norm.enabled='maybe' is out of range: valid choices: auto, true, false"),
    ("probe.envs=3", "probe.envs=3 is out of range: must divide probe.episodes=8"),
])
def test_robosuite_bad_override_fails_in_one_line_before_compute(tmp_path, override, expected):
    proc = run(tmp_path, *ROBOSUITE_TINY, *override.split())
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], proc.stderr
    assert not (tmp_path / "run").exists()


def test_reseeded_probe_sees_the_same_episodes_whatever_ran_before():
    """The table probes every method on the same episodes: ``probe_world_model(env_seed=...)`` re-seeds the probe
    env, so the same world model scores the same R^2 after the env's stream has moved on (without it, not)."""
    from mist_torchrl import exploration

    # mist_dreamer.py's env and agent on preset=debug env.task=probe_mass (MIST on)
    env = agents.env_factory("factored", "probe_mass")(num_envs=6, seed=3)
    torch.manual_seed(0)
    parts = agents.agent(env, dreamer=agents.DEBUG_DREAMER)
    kwargs = {"steps": 20, "seed": 0, "probe_steps": 20, "init": "uniform"}
    first = exploration.probe_world_model(parts, env, env_seed=11, **kwargs)
    exploration.rollout_policy(env, None, 7)  # another method's use of the env in between
    assert exploration.probe_world_model(parts, env, env_seed=11, **kwargs) == first
    exploration.rollout_policy(env, None, 7)
    assert exploration.probe_world_model(parts, env, **kwargs) != first


def test_a_methods_row_does_not_depend_on_the_methods_before_it(debug_table, tmp_path):
    """mist alone gives the row it gets after random, diayn and metra (whose library's first part it shares):
    every method starts from the same seed and is probed on the same episodes."""
    out = tmp_path / "mist.json"
    proc = run(tmp_path, "preset=debug", "methods=[mist]", f"out={out}", "progress=false")
    assert proc.returncode == 0, proc.stderr[-3000:]
    alone = json.loads(out.read_text())
    assert alone["mist"] == debug_table[0]["mist"]
    assert alone["skill_stats"]["mist"]["candidate_scores"] == debug_table[0]["skill_stats"]["mist"]["candidate_scores"]


def test_debug_mist_scores_its_candidates_on_heldout_rollouts(tmp_path):
    """``mist.scoring_split=auto`` is ``heldout`` on 8 envs: each candidate rolls out two paired sets at the same values (num_envs / 4
    each: one negative per anchor), and is scored on the set its encoder did not train on."""
    out = tmp_path / "heldout.json"
    proc = run(tmp_path, "preset=debug", "methods=[mist]", "budget.num_envs=8", f"out={out}", "progress=false")
    assert proc.returncode == 0, proc.stderr[-3000:]
    mist = json.loads(out.read_text())["skill_stats"]["mist"]
    assert mist["scoring_split"] == "heldout" and mist["infonce_identical"] == pytest.approx(math.log(2))
    assert mist["phase_frames"]["scoring"] == 2 * 8 * 16 and len(mist["candidate_scores"]) == 2
    assert mist["kept"] == [min(range(2), key=lambda i: mist["candidate_scores"][i])]


@pytest.mark.slow
def test_latent_skill_input_trains_each_explorers_world_model_and_leaves_random_alone(debug_table, tmp_path):
    """skills.input=latent: metra and plan2explore read the latent of a world model of their own, trained on their
    batches (0.05 updates per env step of the debug preset's 2,400); the random row, which reads nothing, is the
    one of the observation-input table, and metra's row is not."""
    out = tmp_path / "latent.json"
    proc = run(tmp_path, "preset=debug", "methods=[random,metra,plan2explore]", "skills.input=latent",
               f"out={out}", "progress=false")
    assert proc.returncode == 0, proc.stderr[-3000:]
    latent = json.loads(out.read_text())
    observation = debug_table[0]
    assert latent["random"] == observation["random"]
    assert latent["metra"] != observation["metra"]
    for method in ("metra", "plan2explore"):
        stats = latent["skill_stats"][method]
        assert stats["latent_world_model_updates"] == 120
        assert all(math.isfinite(v) for v in stats["latent_world_model_losses"].values())
    assert "latent_world_model_updates" not in observation["skill_stats"]["metra"]
