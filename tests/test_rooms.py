"""The library pieces that used to live in the recipes: the picklable env factory, the collector, the optimizer
groups, the learner and the run record, each used with explicit keyword arguments and no config."""

import pickle
import subprocess
import sys

import pytest
import torch
from conftest import ROOT
from tensordict import TensorDict

from mist_torchrl import keys
from mist_torchrl.envs import EnvFactory, WorkerEnv
from mist_torchrl.training import (
    DreamerLearner,
    RunRecord,
    dreamer_param_groups,
    make_collector,
    make_dreamer_optimizer,
    make_logger,
    sequence_replay_buffer,
    worker_envs,
)
from mist_torchrl.world_model import make_dreamer_v3

TINY_NET = dict(hidden_dim=32, rnn_hidden_dim=32, num_categoricals=4, num_classes=4, obs_embed_dim=32,
                imagination_horizon=3)


def _parts(env):
    obs = env.observation_spec[keys.OBSERVATION]
    return make_dreamer_v3(obs_key=keys.OBSERVATION, obs_shape=tuple(obs.shape[1:]), action_spec=env.action_spec,
                           **TINY_NET)


def test_env_factory_pickles_by_reference_and_builds_the_env_in_a_process_without_the_recipes():
    factory = EnvFactory(suite="factored", task="default", distractors={"random_walks": 2, "oscillators": 0,
                                                                        "controllable": 0, "mode": "append"})
    worker = WorkerEnv(factory, num_envs=2, seed=3, state_dim=8, belief_dim=4)
    blob = pickle.dumps(worker)
    assert b"mist_torchrl.envs.factory" in blob  # a reference to the installed module, not the code by value
    code = ("import pickle, sys; w = pickle.loads(sys.stdin.buffer.read()); env = w(); td = env.reset(); "
            "assert not any(m in sys.modules for m in ('dreamer_builders', 'config_checks')); "
            "print(tuple(td['observation'].shape), tuple(td['state'].shape), tuple(td['belief'].shape))")
    proc = subprocess.run([sys.executable, "-c", code], input=blob, capture_output=True, cwd=ROOT / "tests",
                          timeout=120)
    assert proc.returncode == 0, proc.stderr.decode()
    base = factory(num_envs=2, seed=3).reset()["observation"].shape[-1]
    assert proc.stdout.decode().split() == ["(2,", f"{base})", "(2,", "8)", "(2,", "4)"]


def test_env_factory_distractors_and_seeds():
    plain = EnvFactory(suite="factored", task="default")
    noisy = EnvFactory(suite="factored", task="default", distractors={"random_walks": 3, "oscillators": 0,
                                                                      "controllable": 0, "mode": "append"})
    a, b = plain(num_envs=2, seed=0).reset(), noisy(num_envs=2, seed=0).reset()
    assert b["observation"].shape[-1] == a["observation"].shape[-1] + 3
    again = noisy(num_envs=2, seed=0).reset()
    assert torch.equal(b["observation"], again["observation"])
    with pytest.raises(ValueError, match=r"task_descriptor='bert' is out of range: valid choices: none, minilm, roberta"):
        EnvFactory(suite="dmc", task="cartpole-swingup", task_descriptor="bert")


def test_worker_envs_split_the_env_rows_and_refuse_an_uneven_split():
    factory = EnvFactory(suite="factored", task="default")
    fns = worker_envs(factory, num_envs=6, workers=3, seed=10, state_dim=4, belief_dim=4)
    assert [(w.num_envs, w.seed) for w in fns] == [(2, 10), (2, 12), (2, 14)]
    with pytest.raises(ValueError, match="workers=4 must be >= 1 and divide num_envs=6"):
        worker_envs(factory, num_envs=6, workers=4, seed=0, state_dim=4, belief_dim=4)


def test_make_collector_names_what_is_missing():
    env = EnvFactory(suite="factored", task="default")(num_envs=2, seed=0)
    parts = _parts(env)
    kw = dict(device=torch.device("cpu"), frames_per_batch=8, total_frames=8)
    with pytest.raises(ValueError, match="backend='slurm' is out of range: valid choices: local, ray"):
        make_collector(parts.policy, backend="slurm", env=env, **kw)
    with pytest.raises(ValueError, match="needs env"):
        make_collector(parts.policy, **kw)
    with pytest.raises(ValueError, match="give factory, state_dim and belief_dim"):
        make_collector(parts.policy, workers=2, num_envs=2, **kw)
    with pytest.raises(ValueError, match="backend='mlflow' is out of range: valid choices: wandb, tensorboard, csv, none"):
        make_logger("mlflow", run_dir=".", exp_name="x")


def test_param_groups_cover_every_parameter_once_at_their_rates():
    env = EnvFactory(suite="factored", task="default")(num_envs=1, seed=0)
    parts = _parts(env)
    groups = dreamer_param_groups(parts.loss, model_lr=3e-3, lr=1e-3)
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids)) == len(list(parts.loss.parameters()))
    assert [g["lr"] for g in groups] == [3e-3, 1e-3]
    with pytest.raises(ValueError, match=r"model_lr=0: a learning rate must be a number > 0"):
        dreamer_param_groups(parts.loss, model_lr=0, lr=1e-3)


def test_learner_trains_and_a_restored_learner_continues_as_the_unbroken_one():
    """Two learners from one seed: one takes 4 updates, the other 2, is saved and restored into a fresh learner, which
    takes the last 2; the weights then agree exactly, and they moved from their initial values."""
    factory = EnvFactory(suite="factored", task="default")

    def learner(seed):
        torch.manual_seed(seed)
        env = factory(num_envs=2, seed=0)
        parts = _parts(env)
        rb = sequence_replay_buffer(size=400, batch_size=2, seq_len=4)
        return parts, rb, DreamerLearner(parts=parts, replay_buffer=rb, batch_size=2, seq_len=4, train_ratio=8,
                                         total_frames=100, optimizer=make_dreamer_optimizer(
                                             parts.loss, model_lr=1e-3, lr=1e-3, agc=0.3, warmup_steps=0))

    torch.manual_seed(0)
    data = factory(num_envs=2, seed=0).rollout(20, break_when_any_done=False)
    data.set(keys.TRAJ_KEY, torch.arange(2)[:, None].expand(2, 20).clone())

    parts_a, rb_a, a = learner(1)
    rb_a.extend(data.clone())
    torch.manual_seed(5)
    first = a.learn_updates(1, frames=10)
    a.learn_updates(3, frames=10)
    parts_b, rb_b, b = learner(1)
    rb_b.extend(data.clone())
    torch.manual_seed(5)
    b.learn_updates(1, frames=10)
    b.learn_updates(1, frames=10)
    saved = b.state_dict()
    rng = torch.get_rng_state()
    parts_c, rb_c, c = learner(2)  # other initial weights: everything must come from the state
    rb_c.extend(data.clone())
    c.load_state_dict(saved, updates=b.updates)
    torch.set_rng_state(rng)
    c.learn_updates(2, frames=10)
    assert a.updates == c.updates == 4
    for (name, pa), pc in zip(parts_a.loss.named_parameters(), parts_c.loss.parameters()):
        assert torch.equal(pa, pc), name
    assert "loss_model_reco" in first.keys() and torch.isfinite(first["loss_model_reco"])
    fresh, _, _ = learner(1)  # the same initial weights: the updates moved them
    assert any(not torch.equal(p0, p1) for p0, p1 in zip(fresh.loss.parameters(), parts_a.loss.parameters()))
    with pytest.raises(ValueError, match="train_ratio=0 must be > 0"):
        DreamerLearner(parts=parts_a, replay_buffer=rb_a, batch_size=2, seq_len=4, train_ratio=0, total_frames=1,
                       optimizer=None)


def test_run_record_renumbers_fresh_episodes_past_the_stored_ones():
    record = RunRecord()
    batch = TensorDict({keys.TRAJ_KEY: torch.tensor([[0, 0, 1], [2, 2, 2]]),
                        ("next", keys.SIM_ERROR): torch.tensor([[False, True, False], [False, False, False]])}, [2, 3])
    record.renumber(batch)
    assert record.counters["frames"] == 6 and record.counters["traj_next"] == 3 and record.counters["sim_errors"] == 1
    record.fresh_episodes()  # a resumed collector numbers its trajectories from 0 again
    again = record.renumber(TensorDict({keys.TRAJ_KEY: torch.tensor([[0, 0, 0], [1, 1, 1]])}, [2, 3]))
    assert again[keys.TRAJ_KEY].tolist() == [[3, 3, 3], [4, 4, 4]]
    record.record_eval({"return": -5.0, "success_rate": None, "subtask_success": None})
    assert record.history["frames"] == [12] and record.history["eval_return"] == [-5.0]
    assert record.state_dict()["counters"]["traj_next"] == 5


def _recipe_imports(path, recipes):
    """``(line, module)`` of each import of a module in ``recipes`` in the Python file ``path``: ``import m``,
    ``from m import ...`` (also of a submodule) and ``importlib.import_module("m")`` / ``__import__("m")``."""
    import ast

    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None
            if name in ("import_module", "__import__"):
                names = [node.args[0].value]
        found += [(node.lineno, n) for n in names if n.split(".")[0] in recipes]
    return found


def test_no_test_benchmark_or_library_module_imports_a_recipe():
    """The recipes read a config and call the library; the tests, the benchmarks and the library never import them
    (a test runs a recipe as a command). Every .py under tests/, benchmarks/ and src/ is parsed; a recipe module is
    one of recipes/*.py."""
    recipes = {p.stem for p in (ROOT / "recipes").glob("*.py")}
    assert {"mist_dreamer", "dreamer_builders", "config_checks"} <= recipes
    files = sorted(p for folder in ("tests", "benchmarks", "src") for p in (ROOT / folder).rglob("*.py"))
    assert {ROOT / "tests" / "conftest.py", ROOT / "benchmarks" / "update_cost.py",
            ROOT / "src" / "mist_torchrl" / "agent.py"} <= set(files)
    bad = [f"{path.relative_to(ROOT)}:{line} imports the recipe module {module!r}"
           for path in files for line, module in _recipe_imports(path, recipes)]
    assert not bad, "\n".join(bad)
