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
``collector.num_envs`` envs, ``frames_per_batch``, the suite's action repeat) driven by the recipe's
DreamerV3 policy (``dreamer_policy``) and by random actions (``random_policy``), in agent steps/s and
simulator steps/s (x action repeat), next to the raw simulator rate (``fraction_of_raw`` = simulator
steps/s through the collector / raw steps/s); medians of ``--repeats`` interleaved rounds, one per
variant of the env (DMControl and Meta-World: ``serial``, the ``SerialEnv`` path, and ``batched``,
``env.batched=true``).

    MUJOCO_GL=egl python benchmarks/suite_throughput.py [--suites dmc,metaworld,kitchen,robosuite]
        [--seconds 3] [--repeats 3] [--no-collector | --only-collector] [--profile]
        [--profile-collector] [--env-paths serial,batched] [overrides ...]
    MUJOCO_GL=egl python benchmarks/suite_throughput.py --suites dmc --only-collector --env-paths batched \
        --compile-policy collector.num_envs=32   # the collector at another env count

Recipe overrides (``collector.num_envs=32``) apply to the collector measurements and profiles; the
JSON names them. The recipe's default settings they override are copied in ``benchmarks/_common.py``.
``--env-paths`` picks the env variants measured (default: both).

``--profile-collector`` adds ``collector_profile``: cProfile of the recipe's collector with its policy
(policy / env step / collector shares, own time by package, top functions), per env variant.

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
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from _common import DREAMER_PRESETS, build_agent, build_env, settings

from mist_torchrl.envs import make_env

TASKS = {"dmc": "cheetah-run", "metaworld": "door-open", "kitchen": "microwave", "robosuite": "lift"}


def recipe_settings(suite: str, overrides):
    """``mist_dreamer.py``'s defaults for ``env=<suite>`` at ``TASKS[suite]`` (``benchmarks/_common.py``), with the
    recipe overrides."""
    return settings([f"env={suite}", f"env.task={TASKS[suite]}", *overrides], presets=DREAMER_PRESETS)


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


#: Env variants measured per suite: name -> recipe overrides.
VARIANTS = {suite: {"serial": ["env.batched=false"], "batched": ["env.batched=true"]} for suite in ("dmc", "metaworld")}


def measure_collector(suite: str, batches: int, seconds: float, repeats: int = 3, compiled: bool = False,
                      overrides: tuple = (), env_paths: tuple | None = None) -> dict:
    """The recipe's Collector at its default settings for ``env=<suite>``, medians of ``repeats`` rounds.

    Each round measures every env variant (``VARIANTS``: DMControl's
    ``SerialEnv`` path and ``env.batched=true``) with the recipe's policy (``dreamer_policy``: the
    one-module :class:`DreamerCollectionPolicy`), with the same networks as TorchRL's
    ``TensorDictSequential`` (``dreamer_policy_sequence``, the policy before it) and with random actions,
    interleaved, each right after a raw-simulator measurement (``seconds`` long); ``fraction_of_raw`` is the
    median over rounds of (simulator steps/s through the collector) / (the raw steps/s measured just before),
    so a shared machine's load, which moves within a round, touches both alike.
    """
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    from mist_torchrl.world_model.dreamer import policy_sequence

    variants = VARIANTS.get(suite, {"default": []})
    if env_paths is not None and suite in VARIANTS:
        variants = {name: variants[name] for name in env_paths}
    cfgs = {name: recipe_settings(suite, [*extra, *overrides]) for name, extra in variants.items()}
    device = torch.device("cpu")
    first = next(iter(cfgs.values()))
    torch.manual_seed(0)
    parts = build_agent(first, build_env(first, num_envs=1, seed=0), device)  # one agent for every variant
    policies = {"dreamer_policy": (parts.policy, 0, False),
                "dreamer_policy_sequence": (policy_sequence(encoder=parts.encoder, posterior=parts.posterior_net,
                                                            actor=parts.actor, prior=parts.prior_net,
                                                            obs_key=parts.obs_key), 0, False)}
    if compiled:  # collector.compile_policy=true: the same policy through torch.compile (TorchRL's compile_policy)
        policies["dreamer_policy_compiled"] = (parts.policy, 0, True)
    envs = {name: build_env(cfg, num_envs=cfg.collector.num_envs, seed=0, parts=parts) for name, cfg in cfgs.items()}
    fpb, repeat = first.collector.frames_per_batch, first.env.action_repeat
    policies["random_policy"] = (parts.policy, fpb * (batches + 1), False)  # init_random_frames: random actions
    result = {"overrides": list(overrides), "num_envs": first.collector.num_envs, "frames_per_batch": fpb,
              "action_repeat": repeat, "repeats": repeats, "raw_states_runs": []}
    runs: dict = {}
    warmups: dict = {}
    raw_step = RAW[suite](False)
    for _ in range(repeats):
        for name, env in envs.items():
            for label, (policy, random_frames, compile_policy) in policies.items():
                raw = _rate(raw_step, seconds)  # right before each measurement: the load of a shared machine moves
                result["raw_states_runs"].append(round(raw, 1))
                collector = Collector(env, policy, frames_per_batch=fpb, total_frames=fpb * (batches + 1),
                                      init_random_frames=random_frames, exploration_type=ExplorationType.RANDOM,
                                      policy_device=device, env_device="cpu", storing_device="cpu",
                                      compile_policy=compile_policy)
                it = iter(collector)
                start = time.perf_counter()
                next(it)  # warm-up batch (with compile_policy: the compile)
                warmups.setdefault(name, {}).setdefault(label, []).append(time.perf_counter() - start)
                start = time.perf_counter()
                for _ in range(batches):
                    next(it)
                rate = batches * fpb / (time.perf_counter() - start)
                collector.shutdown(close_env=False)  # the env is measured again in the next rounds
                runs.setdefault(name, {}).setdefault(label, []).append((rate, rate * repeat / raw))
    result["raw_states"] = round(statistics.median(result["raw_states_runs"]), 1)
    for name, by_policy in runs.items():
        for label, pairs in by_policy.items():
            agent = statistics.median(r for r, _ in pairs)
            result.setdefault(name, {})[label] = {
                "agent_steps_per_s": round(agent, 1), "sim_steps_per_s": round(agent * repeat, 1),
                "fraction_of_raw": round(statistics.median(f for _, f in pairs), 3),
                "fraction_of_raw_runs": [round(f, 3) for _, f in pairs],
                "warmup_batch_s": [round(w, 2) for w in warmups[name][label]]}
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


def profile_collector(suite: str, overrides: list[str], batches: int = 4) -> dict:
    """Where the recipe's collector (its default settings, the recipe's policy) spends a batch: cProfile.

    ``us_per_agent_step``: unprofiled; ``profiled_share``: cumulative time of the policy's forward, of the
    env's step (``step_and_maybe_reset``: simulators, the TorchRL wrapper, the transforms) and the rest
    (the collector's own bookkeeping), as shares of the profiled total; ``own_time_share_by_package``.
    """
    import inspect

    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    from mist_torchrl.world_model.dreamer import DreamerCollectionPolicy

    cfg = recipe_settings(suite, overrides)
    device = torch.device("cpu")
    torch.manual_seed(0)
    parts = build_agent(cfg, build_env(cfg, num_envs=1, seed=0), device)
    env = build_env(cfg, num_envs=cfg.collector.num_envs, seed=0, parts=parts)
    fpb = cfg.collector.frames_per_batch
    collector = Collector(env, parts.policy, frames_per_batch=fpb, total_frames=fpb * (2 * batches + 1),
                          exploration_type=ExplorationType.RANDOM, policy_device=device, env_device="cpu",
                          storing_device="cpu")
    it = iter(collector)
    next(it)
    start = time.perf_counter()
    for _ in range(batches):
        next(it)
    us = (time.perf_counter() - start) / (batches * fpb) * 1e6
    profiler = cProfile.Profile()
    profiler.enable()
    for _ in range(batches):
        next(it)
    profiler.disable()
    collector.shutdown()
    stats = pstats.Stats(profiler).stats
    total = sum(v[2] for v in stats.values())
    line = inspect.getsourcelines(DreamerCollectionPolicy.forward)[1]
    policy = sum(v[3] for k, v in stats.items() if k[0].endswith("dreamer.py") and k[1] == line)
    env_step = sum(v[3] for k, v in stats.items() if k[0].endswith(os.path.join("envs", "common.py"))
                   and k[2] == "step_and_maybe_reset")
    own = {}
    for label, pkgs in (("simulator (mujoco, dm_control, dm_env, numpy, metaworld, gymnasium)",
                         ("dm_control", "mujoco", "dm_env", "numpy", "metaworld", "gymnasium")),
                        ("torch (python)", ("torch",)), ("tensordict", ("tensordict",)), ("torchrl", ("torchrl",)),
                        ("mist_torchrl", ("mist_torchrl",))):
        own[label] = round(sum(v[2] for k, v in stats.items() if any(f"{os.sep}{p}{os.sep}" in k[0] for p in pkgs))
                           / total, 3)
    own["other (builtins, torch C calls, importlib)"] = round(1 - sum(own.values()), 3)
    top = sorted(stats.items(), key=lambda kv: kv[1][2], reverse=True)[:8]
    return {"overrides": overrides, "us_per_agent_step": round(us, 1),
            "profiled_share": {"policy": round(policy / total, 3), "env_step": round(env_step / total, 3),
                               "collector_rest": round(1 - (policy + env_step) / total, 3)},
            "own_time_share_by_package": own,
            "top_functions_by_own_time": [f"{Path(k[0]).name}:{k[2]} {v[2] / total:.1%}" for k, v in top]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suites", default="dmc,metaworld,kitchen,robosuite")
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per rate")
    parser.add_argument("--batches", type=int, default=3, help="collector batches measured (after one warm-up)")
    parser.add_argument("--repeats", type=int, default=3, help="collector rounds (the medians are reported)")
    parser.add_argument("--no-collector", action="store_true")
    parser.add_argument("--only-collector", action="store_true", help="skip the per-suite env rates")
    parser.add_argument("--compile-policy", action="store_true",
                        help="add dreamer_policy_compiled: the recipe's policy with collector.compile_policy=true")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--profile-collector", action="store_true", help="cProfile of the recipe's collector per suite")
    parser.add_argument("overrides", nargs="*",
                        help="recipe overrides for the collector measurements, e.g. collector.num_envs=32")
    parser.add_argument("--env-paths", default=None,
                        help="env variants to measure, comma-separated (DMControl, Meta-World): serial, batched")
    args = parser.parse_args()
    env_paths = None
    if args.env_paths is not None:
        env_paths = tuple(p for p in args.env_paths.split(",") if p)
        bad = [p for p in env_paths if p not in ("serial", "batched")]
        if bad or not env_paths:
            parser.error(f"--env-paths {args.env_paths!r}: valid names are serial, batched")
    if args.overrides:  # before any measurement: a bad key or value fails here, in one line
        try:
            settings(args.overrides, presets=DREAMER_PRESETS)
        except ValueError as err:
            parser.error(str(err))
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
        if not args.only_collector:
            report["suites"][suite] = measure_suite(suite, args.seconds)
        if not args.no_collector:
            report["collector"][suite] = measure_collector(suite, args.batches, args.seconds, args.repeats,
                                                          compiled=args.compile_policy, overrides=args.overrides,
                                                          env_paths=env_paths)
    if args.profile:
        report["profile"] = profile_dmc()
    if args.profile_collector:
        report["collector_profile"] = {
            suite: [profile_collector(suite, [*extra, *args.overrides])
                    for name, extra in VARIANTS.get(suite, {"default": []}).items()
                    if env_paths is None or suite not in VARIANTS or name in env_paths]
            for suite in args.suites.split(",") if suite}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
