"""Env steps/s of every simulator suite, raw and through TorchRL, and the recipe's collector rate.

Prints one JSON object. Per suite (one task each, random actions, one env, action repeat 1):

* ``raw_states``: the simulator's own step loop (dm_control ``env.step``; gymnasium / robosuite
  ``env.step``), no TorchRL;
* ``worker_states``: the project's TorchRL wrapper of that simulator (``DMControlWrapper`` /
  ``GymWrapper`` subclass), ``env.step`` + ``step_mdp`` with one fixed action;
* ``make_env_states``: ``make_env(num_envs=1)``: the worker inside ``SerialEnv`` with
  ``StepCounter`` and ``InitTracker``, as the recipe builds it;
* ``raw_pixels`` / ``make_env_pixels``: the same with a 64x64 frame rendered every step (EGL),
  fast render (no shadows, no multisampling); DMControl also as shipped (``*_shipped``).

DMControl adds ``torchrl_dmcontrolenv_states``: TorchRL's own ``DMControlEnv`` (no project code),
the number the issue compares with raw dm_control.

``collector``: a TorchRL ``Collector`` at the recipe's default settings (``env=<suite>``:
``collector.num_envs`` envs in a ``SerialEnv``, ``frames_per_batch``, the suite's action repeat)
driven by the recipe's DreamerV3 policy (``dreamer_policy``) and by random actions
(``random_policy``), in agent steps/s and simulator steps/s (x action repeat), next to the raw
simulator rate (``fraction_of_raw`` = simulator steps/s through the collector / raw steps/s).

    MUJOCO_GL=egl python benchmarks/suite_throughput.py [--suites dmc,metaworld,kitchen,robosuite]
        [--seconds 3] [--no-collector] [--profile]

``--profile`` adds ``profile``: where a TorchRL step on DMControl states goes (cProfile of TorchRL's
``DMControlEnv``, the project's worker and ``make_env``: microseconds per step by call site, own
time by package), next to the raw dm_control step.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import time
from pathlib import Path

import numpy as np
import torch

from mist_torchrl.envs import make_env

TASKS = {"dmc": "cheetah-run", "metaworld": "door-open", "kitchen": "microwave", "robosuite": "lift"}
ROOT = Path(__file__).resolve().parents[1]


def _rate(step, seconds: float, min_steps: int = 20) -> float:
    """Steps per second of ``step()`` over about ``seconds`` (after a short warm-up)."""
    for _ in range(3):
        step()
    n, start = 0, time.perf_counter()
    while n < min_steps or time.perf_counter() - start < seconds:
        step()
        n += 1
    return n / (time.perf_counter() - start)


# --------------------------------------------------------------------------- raw simulators
def _raw_dmc(pixels: bool, fast: bool):
    from dm_control import suite

    from mist_torchrl.envs.common import fast_render_model

    env = suite.load("cheetah", "run", task_kwargs={"random": 0})
    if pixels and fast:
        fast_render_model(env.physics.model)
    spec = env.action_spec()
    rng = np.random.default_rng(0)
    env.reset()

    def step():
        ts = env.step(rng.uniform(spec.minimum, spec.maximum))
        if pixels:
            env.physics.render(64, 64, camera_id=0)
        if ts.last():
            env.reset()

    return step


def _raw_gym(make, pixels: bool):
    env = make()
    env.reset(seed=0)
    env.action_space.seed(0)

    def step():
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if pixels:
            env.render()
        if terminated or truncated:
            env.reset()

    return step


def _raw_metaworld(pixels: bool):
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers Meta-World/*)

    from mist_torchrl.envs.common import fast_render_model

    def make():
        kw = {"render_mode": "rgb_array", "width": 64, "height": 64, "camera_name": "corner2"} if pixels else {}
        env = gym.make("Meta-World/MT1", env_name="door-open-v3", seed=0, disable_env_checker=True, **kw)
        if pixels:
            fast_render_model(env.unwrapped.model)
        return env

    return _raw_gym(make, pixels)


def _raw_kitchen(pixels: bool):
    import gymnasium as gym

    from mist_torchrl.envs.common import fast_render_model, require

    gym.register_envs(require("gymnasium_robotics", suite="kitchen", extra="kitchen", quiet=True))

    def make():
        kw = {"render_mode": "rgb_array", "width": 64, "height": 64} if pixels else {}
        env = gym.make("FrankaKitchen-v1", tasks_to_complete=["microwave"], disable_env_checker=True, **kw)
        if pixels:
            fast_render_model(env.unwrapped.robot_env.model)
        return env

    return _raw_gym(make, pixels)


def _raw_robosuite(pixels: bool):
    from mist_torchrl.envs.common import require

    suite = require("robosuite", suite="robosuite", extra="robosuite", quiet=True)
    env = suite.make("Lift", robots="Panda", has_renderer=False, has_offscreen_renderer=pixels,
                     use_camera_obs=pixels, camera_names="agentview", camera_heights=64, camera_widths=64,
                     reward_shaping=True, control_freq=20, horizon=500, hard_reset=False, seed=0)
    low, high = env.action_spec
    rng = np.random.default_rng(0)
    env.reset()

    def step():
        _, _, done, _ = env.step(rng.uniform(low, high))
        if done:
            env.reset()

    return step


RAW = {"dmc": lambda px: _raw_dmc(px, True), "metaworld": _raw_metaworld, "kitchen": _raw_kitchen,
       "robosuite": _raw_robosuite}


# --------------------------------------------------------------------------- TorchRL
def _torchrl_step(env):
    td = env.reset()
    td["action"] = env.action_spec.rand()

    def step():
        nonlocal td
        out = env.step(td)
        td = env.step_mdp(out)
        if out["next", "done"].any():
            td = env.reset()
        td["action"] = out["action"]

    return step


def _worker(suite: str, pixels: bool, fast: bool = True):
    from mist_torchrl.envs.make import _worker_factory

    env, _ = _worker_factory(suite)(TASKS[suite], from_pixels=pixels, action_repeat=1, fast_render=fast, seed=0)
    return env


def measure_suite(suite: str, seconds: float) -> dict:
    task = TASKS[suite]
    out = {"task": task}
    px_seconds = seconds
    out["raw_states"] = _rate(RAW[suite](False), seconds)
    out["worker_states"] = _rate(_torchrl_step(_worker(suite, False)), seconds)
    out["make_env_states"] = _rate(_torchrl_step(make_env(suite, task=task, action_repeat=1)), seconds)
    if suite == "dmc":
        from torchrl.envs import DMControlEnv

        out["torchrl_dmcontrolenv_states"] = _rate(_torchrl_step(DMControlEnv("cheetah", "run")), seconds)
    out["raw_pixels"] = _rate(RAW[suite](True), px_seconds, min_steps=10)
    out["make_env_pixels"] = _rate(_torchrl_step(make_env(suite, task=task, action_repeat=1, from_pixels=True)),
                                   px_seconds, min_steps=10)
    if suite == "dmc":
        out["raw_pixels_shipped"] = _rate(_raw_dmc(True, False), px_seconds, min_steps=10)
        out["make_env_pixels_shipped"] = _rate(
            _torchrl_step(make_env(suite, task=task, action_repeat=1, from_pixels=True, render={"fast": False})),
            px_seconds, min_steps=10)
    return {k: (round(v, 1) if isinstance(v, float) else v) for k, v in out.items()}


def measure_collector(suite: str, batches: int, raw_states: float) -> dict:
    """The recipe's Collector at its default settings for ``env=<suite>``."""
    sys.path.insert(0, str(ROOT / "recipes"))
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from mist_dreamer_utils import build_agent, build_env
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose("config", overrides=[f"env={suite}", f"env.task={TASKS[suite]}", "device=cpu"])
    GlobalHydra.instance().clear()
    device = torch.device("cpu")
    parts = build_agent(cfg, build_env(cfg, num_envs=1, seed=0), device)
    env = build_env(cfg, num_envs=cfg.collector.num_envs, seed=0, parts=parts)
    fpb = cfg.collector.frames_per_batch
    result = {"num_envs": cfg.collector.num_envs, "frames_per_batch": fpb, "action_repeat": cfg.env.action_repeat}
    for name, random_frames in (("dreamer_policy", 0), ("random_policy", fpb * (batches + 1))):
        collector = Collector(env, parts.policy, frames_per_batch=fpb, total_frames=fpb * (batches + 1),
                              init_random_frames=random_frames, exploration_type=ExplorationType.RANDOM,
                              policy_device=device, env_device="cpu", storing_device="cpu")
        it = iter(collector)
        next(it)  # warm-up batch
        start = time.perf_counter()
        for _ in range(batches):
            next(it)
        frames_per_s = batches * fpb / (time.perf_counter() - start)
        collector.shutdown()
        sim = frames_per_s * cfg.env.action_repeat
        result[name] = {"agent_steps_per_s": round(frames_per_s, 1), "sim_steps_per_s": round(sim, 1),
                        "fraction_of_raw": round(sim / raw_states, 3)}
    return result


_CALL_SITES = (  # (label, file suffix, function): cumulative time per step
    ("EnvBase.step (whole step, outer env)", "envs/common.py", "step"),
    ("step_mdp (next -> root tensordict)", "envs/common.py", "step_mdp"),
    ("SerialEnv._step (batched env)", "envs/batched_envs.py", "_step"),
    ("GymLikeEnv._step (wrapper: numpy <-> tensordict)", "envs/gym_like.py", "_step"),
    ("  read_action (tensor -> numpy)", "envs/gym_like.py", "read_action"),
    ("  read_obs (numpy -> tensors, spec.encode per key)", "envs/gym_like.py", "read_obs"),
    ("  read_reward", "envs/gym_like.py", "read_reward"),
    ("  read_done", "envs/gym_like.py", "read_done"),
    ("  dm_control Environment.step (the simulator)", "rl/control.py", "step"),
    ("EnvBase._step_proc_data (done keys, checks)", "envs/common.py", "_step_proc_data"),
)


def _profile(env, steps: int) -> dict:
    step = _torchrl_step(env)
    for _ in range(50):
        step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    unprofiled_us = (time.perf_counter() - start) / steps * 1e6
    profiler = cProfile.Profile()
    profiler.enable()
    for _ in range(steps):
        step()
    profiler.disable()
    stats = pstats.Stats(profiler).stats  # (file, line, name) -> (cc, nc, tottime, cumtime, callers)
    total = sum(v[2] for v in stats.values())
    sites = {}
    for label, suffix, name in _CALL_SITES:
        cum = sum(v[3] for k, v in stats.items() if k[0].endswith(suffix.replace("/", os.sep)) and k[2] == name)
        if cum:
            sites[label] = round(cum / steps * 1e6, 1)
    own = {}
    for label, parts in (("simulator (mujoco, dm_control, dm_env, numpy)", ("dm_control", "mujoco", "dm_env", "numpy")),
                         ("tensordict", ("tensordict",)), ("torchrl", ("torchrl",)), ("mist_torchrl", ("mist_torchrl",))):
        own[label] = round(sum(v[2] for k, v in stats.items() if any(f"{os.sep}{p}{os.sep}" in k[0] for p in parts))
                           / total, 3)
    own["other (builtins, torch C calls)"] = round(1 - sum(own.values()), 3)
    top = sorted(stats.items(), key=lambda kv: kv[1][2], reverse=True)[:8]
    return {
        "us_per_step": round(unprofiled_us, 1),
        "profiled_us_per_step_by_call_site": sites,
        "own_time_share_by_package": own,
        "top_functions_by_own_time": [f"{Path(k[0]).name}:{k[2]} {v[2] / total:.1%} ({v[1] / steps:.0f}/step)"
                                      for k, v in top],
    }


def profile_dmc(steps: int = 3000) -> dict:
    """Where a TorchRL step on DMControl states goes (cheetah-run, one env, action repeat 1).

    Three envs: TorchRL's own ``DMControlEnv``, the project's worker, and ``make_env`` (the worker in
    ``SerialEnv`` with ``StepCounter`` and ``InitTracker``). Timings under cProfile are inflated for
    Python-heavy code; ``us_per_step`` is measured without the profiler.
    """
    from torchrl.envs import DMControlEnv

    raw = _raw_dmc(False, True)
    for _ in range(50):
        raw()
    start = time.perf_counter()
    for _ in range(steps):
        raw()
    out = {"raw_dm_control_us_per_step": round((time.perf_counter() - start) / steps * 1e6, 1), "steps": steps}
    out["torchrl_DMControlEnv"] = _profile(DMControlEnv("cheetah", "run"), steps)
    out["project_worker"] = _profile(_worker("dmc", False), steps)
    out["make_env"] = _profile(make_env("dmc", task="cheetah-run", action_repeat=1), steps)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suites", default="dmc,metaworld,kitchen,robosuite")
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per rate")
    parser.add_argument("--batches", type=int, default=3, help="collector batches measured (after one warm-up)")
    parser.add_argument("--no-collector", action="store_true")
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    report = {
        "benchmark": "suite_throughput",
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "units": "steps per second; simulator steps unless named agent_steps",
        "suites": {},
        "collector": {},
    }
    for suite in [s for s in args.suites.split(",") if s]:
        report["suites"][suite] = measure_suite(suite, args.seconds)
        if not args.no_collector:
            report["collector"][suite] = measure_collector(suite, args.batches, report["suites"][suite]["raw_states"])
    if args.profile:
        report["profile"] = profile_dmc()
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
