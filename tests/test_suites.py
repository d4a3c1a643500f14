"""The simulator suites, for real (no mocks): specs, layout, errors, simulator failures.

Each test carries its suite's marker (``dmc``, ``metaworld``, ``robosuite``, ``kitchen``), so
``pytest -m dmc`` runs one suite and ``pytest -m 'not robosuite'`` leaves one out.
"""

import math
import subprocess
import sys

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from mist_torchrl import keys
from mist_torchrl.envs import MissingDependencyError, UnknownTaskError, make_env, suite_tasks
from mist_torchrl.envs.common import require

CASES = [
    pytest.param("dmc", "cheetah-run", {}, marks=pytest.mark.dmc, id="dmc"),
    pytest.param("metaworld", "door-open", {}, marks=pytest.mark.metaworld, id="metaworld"),
    pytest.param("kitchen", "mt1", {}, marks=pytest.mark.kitchen, id="kitchen"),
    pytest.param("robosuite", "lift", {"horizon": 50}, marks=pytest.mark.robosuite, id="robosuite"),
]


def _layout_ok(env, td, from_pixels):
    info = env.suite_info
    nxt = td["next"]
    assert nxt[keys.STATE_FACTORS].shape[-1] == len(info.factor_names)
    assert torch.isfinite(nxt[keys.STATE_FACTORS]).all()
    assert nxt[keys.REWARD].dtype == torch.float32 and td[keys.ACTION].dtype == torch.float32
    assert not nxt[keys.SIM_ERROR].any()
    if from_pixels:
        assert info.obs_key == keys.PIXELS and keys.OBSERVATION not in nxt.keys()  # noqa: SIM118 (tensordict membership goes through keys())
        pixels = nxt[keys.PIXELS]
        assert pixels.dtype == torch.uint8 and pixels.shape[-3:] == (3, 64, 64)
        assert pixels.float().std() > 1.0  # a rendered scene, not a blank frame
    else:
        assert info.obs_key == keys.OBSERVATION and keys.PIXELS not in nxt.keys()  # noqa: SIM118 (tensordict membership goes through keys())
        assert torch.isfinite(nxt[keys.OBSERVATION]).all()
    for key in info.success_keys:
        assert nxt[key].dtype == torch.bool


@pytest.mark.parametrize("from_pixels", [False, True], ids=["states", "pixels"])
@pytest.mark.parametrize("suite, task, kwargs", CASES)
def test_check_env_specs_and_layout(suite, task, kwargs, from_pixels):
    env = make_env(suite, task=task, num_envs=2, seed=0, from_pixels=from_pixels, suite_kwargs=kwargs)
    check_env_specs(env)
    td = env.rollout(4)
    _layout_ok(env, td, from_pixels)
    assert td["next", "step_count"][:, -1].eq(4).all()
    env.close()


@pytest.mark.parametrize("suite, task, kwargs", CASES)
def test_unknown_task_lists_valid_names(suite, task, kwargs):
    with pytest.raises(UnknownTaskError) as err:
        make_env(suite, task="no-such-task")
    message = str(err.value)
    assert "\n" not in message and f"unknown {suite} task 'no-such-task'; valid tasks: " in message
    assert task in message.split("valid tasks: ")[1].split(", ")
    assert task in suite_tasks(suite)


def test_missing_dependency_message_names_extra():
    with pytest.raises(MissingDependencyError, match=r"pip install 'mist-torchrl\[dmc\]'$"):
        require("no_such_simulator_package", suite="dmc", extra="dmc")


@pytest.mark.parametrize("suite, module, extra", [
    pytest.param("dmc", "dm_control", "dmc", marks=pytest.mark.dmc),
    pytest.param("metaworld", "metaworld", "metaworld", marks=pytest.mark.metaworld),
    pytest.param("kitchen", "gymnasium_robotics", "kitchen", marks=pytest.mark.kitchen),
    pytest.param("robosuite", "robosuite", "robosuite", marks=pytest.mark.robosuite),
])
def test_missing_simulator_is_one_line_naming_extra(suite, module, extra):
    """A fresh interpreter in which the simulator package cannot be imported."""
    code = (
        f"import sys; sys.modules[{module!r}] = None\n"
        "from mist_torchrl.envs import make_env\n"
        f"make_env({suite!r}, task='x')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("mist_torchrl.envs.common.MissingDependencyError: ")
    assert f"pip install 'mist-torchrl[{extra}]'" in last


@pytest.mark.dmc
def test_dmc_physics_error_resets_and_counts():
    """NaN in the physics state: dm_control raises PhysicsError; the episode ends, the env goes on."""
    env = make_env("dmc", task="cheetah-run", num_envs=1, seed=0)
    worker = env.base_env._envs[0]
    td = env.reset()
    td["action"] = env.action_spec.zero()
    td = env.step(td)
    worker._env.physics.data.qvel[:] = np.nan
    td = env.step(env.step_mdp(td).set("action", env.action_spec.zero()))
    assert td["next", keys.SIM_ERROR].all() and td["next", "truncated"].all() and td["next", "done"].all()
    assert td["next", keys.REWARD].eq(0).all() and worker.sim_errors == 1
    # The collector's path: the done env is reset and runs on.
    rollout = env.rollout(5, break_when_any_done=False)
    assert torch.isfinite(rollout["next", keys.OBSERVATION]).all() and not rollout["next", keys.SIM_ERROR].any()
    assert worker.sim_errors == 1


@pytest.mark.metaworld
def test_mujoco_instability_in_gym_suite_resets_and_counts():
    """A huge velocity makes MuJoCo flag the state as bad (and reset it); the adapter turns it into an episode end."""
    env = make_env("metaworld", task="reach", num_envs=1, seed=0)
    worker = env.base_env._envs[0]
    sim = worker._env.env.unwrapped
    td = env.reset().set("action", env.action_spec.zero())
    td = env.step_mdp(env.step(td)).set("action", env.action_spec.zero())
    sim.data.qvel[:] = 1e12
    td = env.step(td)
    assert td["next", keys.SIM_ERROR].all() and td["next", "done"].all() and worker.sim_errors == 1
    rollout = env.rollout(5, break_when_any_done=False)
    assert not rollout["next", keys.SIM_ERROR].any() and rollout["next", "step_count"][0, -1].item() == 5


@pytest.mark.dmc
def test_dmc_action_repeat_and_fast_render():
    """Action repeat 2 halves the episode; fast render turns off shadows and multisampling."""
    two = make_env("dmc", task="reacher-hard", num_envs=1, seed=0)
    one = make_env("dmc", task="reacher-hard", num_envs=1, seed=0, action_repeat=1)
    assert two.suite_info.episode_length == 500 and one.suite_info.episode_length == 1000
    px = make_env("dmc", task="reacher-hard", num_envs=1, from_pixels=True, render={"fast": True})
    quality = px.base_env._envs[0]._env.physics.model.vis.quality
    assert quality.shadowsize == 0 and quality.offsamples == 0
    shipped = make_env("dmc", task="reacher-hard", num_envs=1, from_pixels=True, render={"fast": False})
    assert shipped.base_env._envs[0]._env.physics.model.vis.quality.shadowsize > 0
    with pytest.raises(ValueError, match="unknown render option"):
        make_env("dmc", task="reacher-hard", render={"shadows": False})


@pytest.mark.dmc
def test_dmc_state_factors_are_the_physics_state():
    env = make_env("dmc", task="walker-walk", num_envs=1, seed=0)
    td = env.rollout(3)
    physics = env.base_env._envs[0]._env.physics
    expected = np.concatenate([physics.data.qpos, physics.data.qvel]).astype(np.float32)
    assert np.allclose(td["next", keys.STATE_FACTORS][0, -1].numpy(), expected)
    names = env.suite_info.factor_names
    assert names[0].startswith("qpos/") and names[-1].startswith("qvel/") and len(set(names)) == len(names)


@pytest.mark.metaworld
def test_metaworld_success_and_paper_tasks():
    from mist_torchrl.envs.metaworld import PAPER_TASKS

    valid = set(suite_tasks("metaworld"))
    assert all(t in valid for group in PAPER_TASKS.values() for t in group) and len(valid) == 50
    env = make_env("metaworld", task="reach", num_envs=1, seed=0)
    sim = env.base_env._envs[0]._env.env.unwrapped
    td = env.reset()
    # Drive the hand to the goal with the simulator's own positions: success must rise.
    for _ in range(120):
        delta = np.clip((sim._target_pos - sim.tcp_center) * 30.0, -1, 1)
        td["action"] = torch.tensor([*delta, 0.0], dtype=torch.float32).unsqueeze(0)
        td = env.step(td)
        if td["next", keys.SUCCESS].any():
            break
        td = env.step_mdp(td)
    assert td["next", keys.SUCCESS].all()
    names = env.suite_info.factor_names
    goal = td["next", keys.STATE_FACTORS][0, [names.index(f"goal_{c}") for c in "xyz"]]
    assert np.allclose(goal.numpy(), sim._target_pos, atol=1e-5)


@pytest.mark.kitchen
def test_kitchen_sequences_and_subtasks():
    from mist_torchrl.envs.kitchen import KITCHEN_TASKS

    assert KITCHEN_TASKS["mt1"][0] == ("microwave", "kettle", "bottom burner", "light switch")
    assert KITCHEN_TASKS["mt2"][0] == ("microwave", "bottom burner", "light switch", "slide cabinet")
    env = make_env("kitchen", task="mt2", num_envs=1, seed=0)
    assert env.suite_info.subtasks == KITCHEN_TASKS["mt2"][0] and env.suite_info.episode_length == 280
    td = env.rollout(3)
    assert td["next", keys.SUBTASK_SUCCESS].shape == (1, 3, 4)
    single = make_env("kitchen", task="light", num_envs=1, seed=0)
    assert keys.SUBTASK_SUCCESS not in single.rollout(2)["next"].keys()  # noqa: SIM118 (tensordict membership goes through keys())


@pytest.mark.robosuite
def test_robosuite_probe_scene_varies_one_factor_on_two_cubes():
    from mist_torchrl.envs.robosuite import PROBE_VARIANTS

    assert len(PROBE_VARIANTS) == 10
    env = make_env("robosuite", task="probe", num_envs=1, seed=0, suite_kwargs={"horizon": 20, "probe_variant": 1})
    names = env.suite_info.factor_names
    for required in ("cube0_mass", "cube2_friction", "cube1_qw", "eef_x", "eef_qw", "gripper_open", "cube0_size_x"):
        assert required in names
    masses = set()
    for _ in range(4):
        f = env.reset()[keys.STATE_FACTORS][0]
        mass = [f[names.index(f"cube{i}_mass")].item() for i in range(3)]
        base = min(mass)
        heavy = [m for m in mass if not math.isclose(m, base, rel_tol=1e-4)]
        assert len(heavy) == 2 and all(math.isclose(m, 4.0 * base, rel_tol=1e-4) for m in heavy)  # variant 1: 4x mass
        friction = [f[names.index(f"cube{i}_friction")].item() for i in range(3)]
        assert len({round(x, 6) for x in friction}) == 1  # the other factors stay at the baseline
        masses.add(tuple(round(m, 6) for m in mass))
    assert len(masses) > 1  # the two differing cubes are drawn per episode
    rotated = make_env("robosuite", task="probe", num_envs=1, seed=0, suite_kwargs={"horizon": 20, "probe_variant": 7})
    f = rotated.reset()[keys.STATE_FACTORS][0]
    qw = sorted(abs(f[names.index(f"cube{i}_qw")].item()) for i in range(3))
    assert math.isclose(qw[0], math.cos(math.radians(30)), abs_tol=1e-3) and math.isclose(qw[1], qw[0], abs_tol=1e-3)
    assert math.isclose(qw[2], 1.0, abs_tol=1e-3)  # yaw 60 on two cubes, the third unrotated


@pytest.mark.dmc
def test_collector_goes_on_after_a_simulator_failure():
    """A TorchRL Collector over a DMControl env whose physics is poisoned mid-collection keeps collecting."""
    from torchrl.collectors import Collector

    env = make_env("dmc", task="cheetah-run", num_envs=2, seed=0)
    physics = env.base_env._envs[1]._env.physics
    calls = {"n": 0}

    def policy(tensordict):
        calls["n"] += 1
        if calls["n"] == 10:
            physics.data.qvel[:] = np.nan  # env 1 becomes invalid before its next step
        return tensordict.set("action", torch.zeros(*tensordict.batch_size, 6))

    collector = Collector(env, policy, frames_per_batch=40, total_frames=80)
    batches = list(collector)
    collector.shutdown()
    data = torch.cat(batches, -1)
    errors = data["next", keys.SIM_ERROR]
    assert errors.sum() == 1 and errors[1].any() and not errors[0].any()
    after = errors[1].squeeze(-1).nonzero()[0, 0].item()
    assert data["next", "done"][1, after].all()
    assert data["is_init"][1, after + 1].all()  # the next step starts a fresh episode
    assert torch.isfinite(data["next", keys.OBSERVATION]).all() and data.shape == (2, 40)


@pytest.mark.dmc
def test_parallel_workers_same_layout():
    """``parallel=True``: one process per env (TorchRL ParallelEnv), same specs and layout."""
    env = make_env("dmc", task="cheetah-run", num_envs=2, seed=0, parallel=True)
    try:
        check_env_specs(env)
        td = env.rollout(3)
        _layout_ok(env, td, from_pixels=False)
        assert not torch.equal(td["next", keys.STATE_FACTORS][0], td["next", keys.STATE_FACTORS][1])  # own seeds
    finally:
        env.close()


@pytest.mark.robosuite
def test_robosuite_accepts_its_own_task_names(tmp_path):
    """``env.task=PickPlaceCan`` (robosuite's name) builds the same task as ``pickplace``, in any case."""
    from test_recipe import run_recipe

    from mist_torchrl.envs import canonical_task

    for name, short in (("Lift", "lift"), ("PickPlaceCan", "pickplace"), ("STACK", "stack"), ("pickplace", "pickplace"),
                        ("MistProbeCubes", "probe")):
        assert canonical_task("robosuite", name) == short
    env = make_env("robosuite", task="PickPlaceCan", num_envs=1, seed=0, suite_kwargs={"horizon": 5})
    assert env.suite_info.task == "pickplace" and env.rollout(2)[keys.OBSERVATION].shape[0] == 1
    env.close()
    with pytest.raises(UnknownTaskError, match="valid tasks: lift, pickplace, stack, probe"):
        make_env("robosuite", task="PickPlaceBread", num_envs=1, seed=0)
    # The recipe's checks: Lift passes (hydra's --cfg=job: the config printed, nothing run), Lifts is named.
    ok = run_recipe(tmp_path, "--cfg=job", "env=robosuite", "env.task=Lift", timeout=120)
    assert ok.returncode == 0, ok.stderr[-3000:]
    bad = run_recipe(tmp_path, "env=robosuite", "env.task=Lifts", timeout=120)
    assert bad.returncode == 2
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and "env.task='Lifts' is out of range: valid robosuite tasks: lift" in lines[0], bad.stderr
    assert not (tmp_path / "run").exists()  # nothing ran


@pytest.mark.dmc
def test_rng_state_of_a_simulator_env_reseeds_instead_of_reading_a_generator():
    from mist_torchrl.training.checkpoint import rng_state, set_rng_state

    env = make_env("dmc", task="cartpole-swingup", num_envs=2, seed=0)
    env.rollout(3)
    set_rng_state(rng_state(env), env, reseed=5)  # no generator: re-seeded
    env.close()  # the recipe's last checkpoint comes after the collector has closed the env: a closed
    assert rng_state(env)["env"] is None  # SerialEnv's attribute forwarding recursed on a generator lookup


def _gymnasium_env(suite):
    import gymnasium as gym

    render = {"render_mode": "rgb_array", "width": 64, "height": 64}
    if suite == "kitchen":
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        env = gym.make("FrankaKitchen-v1", tasks_to_complete=["microwave"], disable_env_checker=True, **render)
        return env, env.unwrapped.robot_env.mujoco_renderer
    import metaworld  # noqa: F401 (registers Meta-World/MT1)

    env = gym.make("Meta-World/MT1", env_name="reach-v3", seed=0, disable_env_checker=True, camera_name="corner2",
                   **render)
    return env, env.unwrapped.mujoco_renderer


@pytest.mark.dmc
@pytest.mark.parametrize("suite", [pytest.param("kitchen", marks=pytest.mark.kitchen),
                                   pytest.param("metaworld", marks=pytest.mark.metaworld)])
def test_a_gymnasium_frame_is_drawn_in_its_own_context_after_another_renderer(suite):
    """Gymnasium's renderer makes its GL context current only when it holds two viewers: after another MuJoCo
    renderer in the process (here dm_control's) ``env.render()`` drew into that one's context (a blank frame
    here). ``gymnasium_frame``, which the Kitchen and Meta-World pixel envs render with, gives the same frame of the
    same state whatever rendered in between."""
    from dm_control import suite as dmc_suite

    from mist_torchrl.envs.common import gymnasium_frame

    env, renderer = _gymnasium_env(suite)
    env.reset(seed=0)
    first = gymnasium_frame(env, renderer).copy()
    assert first.std() > 1.0
    other = dmc_suite.load("cartpole", "swingup")
    other.reset()
    assert other.physics.render(32, 32).std() > 1.0
    again = gymnasium_frame(env, renderer)
    np.testing.assert_array_equal(again, first)
    env.close()


@pytest.mark.kitchen
@pytest.mark.metaworld
def test_kitchen_pixels_stay_the_same_after_another_suite_renders():
    """End to end: the Kitchen env's first frame from a seeded reset is the same before and after a Meta-World
    pixel env (another gymnasium renderer) has rendered in the same process; it was all zeros before the fix."""
    env = make_env("kitchen", task="microwave", num_envs=1, seed=0, from_pixels=True)
    first = env.reset()[keys.PIXELS].clone()
    other = make_env("metaworld", task="reach", num_envs=1, seed=0, from_pixels=True)
    assert other.rollout(2)["next", keys.PIXELS].float().std() > 1.0
    env.set_seed(0)
    again = env.reset()[keys.PIXELS]
    assert again.float().std() > 1.0 and torch.equal(again, first)
    env.close()
    other.close()
