"""Scale-out: the recipe's collector in worker processes (MultiSyncCollector), on Ray (RayCollector), and
hydra's multirun launchers (joblib locally, submitit for SLURM). Tests needing Ray or a launcher plugin
skip without the ``scale`` extra."""

import json
import math

import agents
import pytest
import torch
from conftest import ROOT
from tensordict import TensorDict
from test_recipe import run_recipe

SCALE = 'needs the scale extra: pip install -e ".[scale]"'
TINY = ("preset=debug", "collector.total_frames=800", "eval.probe_episodes=0", "logger.backend=none")


def _gate_key(policy):
    (key,) = [k for k in TensorDict.from_module(policy).keys(True, True) if k[-2:] == ("mask", "b_gate")]
    return key


def _mask_reaches_workers(*, workers=1, backend="local", compile_policy=False):
    """Collect with the learner's mask open, close every gate on the learner only, and collect again: the
    workers' policies (or the one collector's, with workers=1) must write an all-zero masked latent from the next
    batch on. The recipe's collector on preset=debug (MIST on) with collector.init_random_frames=0 and
    collector.workers / backend / compile_policy."""
    num_envs, frames_per_batch, total_frames = 4, 200, 1200  # preset=debug's collector.*
    factory = agents.env_factory()
    probe = factory(num_envs=1, seed=0)
    parts = agents.agent(probe, dreamer=agents.DEBUG_DREAMER)
    probe.close()
    # The mask is a registered part of the collection policy: that is what a weight sync carries.
    assert _gate_key(parts.policy)
    distributed = workers > 1 or backend == "ray"  # worker processes build their own envs
    env = None if distributed else factory(num_envs=num_envs, seed=0, state_dim=parts.state_dim,
                                           belief_dim=parts.belief_dim)
    collector = agents.collector(env, parts.policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
                                 init_random_frames=0, compile_policy=compile_policy, factory=factory,
                                 num_envs=num_envs, workers=workers, backend=backend, parts=parts)
    masked = []
    try:
        for i, data in enumerate(collector):
            assert list(data.shape) == [num_envs, frames_per_batch // num_envs]
            masked.append(float(data["mist_state"].abs().sum() + data["mist_belief"].abs().sum()))
            traj = data["collector", "traj_ids"]
            assert len({int(row[0]) for row in traj}) == num_envs  # one trajectory per env row
            if i == 0:
                with torch.no_grad():
                    parts.structure.mask.b_gate.fill_(-10.0)  # paper gate 1(|s| + b > 0): every gate closed
            if i == 2:
                break
    finally:
        collector.shutdown()
    assert masked[0] > 0
    assert masked[1] == 0 and masked[2] == 0, masked


def test_multisync_workers_see_a_mask_update():
    _mask_reaches_workers(workers=2)


def test_debug_run_with_two_workers_trains_and_writes_its_result(tmp_path):
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, *TINY, "collector.workers=2", f"eval.out={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["frames"] == 800 and result["updates"] > 0
    assert all(math.isfinite(v) for v in result["final_losses"].values())
    assert (tmp_path / "run" / "eval_return.png").stat().st_size > 0


@pytest.mark.parametrize(
    "override, expected",
    [
        ("collector.workers=0", "collector.workers=0 is out of range: must be an integer >= 1"),
        ("collector.workers=3", ("collector.workers=3 is out of range: each worker steps collector.num_envs / "
                                 "workers envs: it must divide collector.num_envs=4")),
        ("collector.backend=nope", "collector.backend='nope' is out of range: valid choices: local, ray"),
        ("collector.workers=2 collector.sync=false", "collector.sync=false is not supported"),
        ("collector.ray_address=auto", ("collector.ray_address='auto' is out of range: applies to "
                                        "collector.backend=ray only")),
        ("collector.compile_policy=3", "collector.compile_policy=3 is out of range: valid choices: true, false"),
        pytest.param("env=dmc env.parallel=true collector.workers=2", "env.parallel=true with collector.workers > 1",
                     marks=pytest.mark.dmc),
    ],
)
def test_bad_collector_input_one_line_before_compute(tmp_path, override, expected):
    proc = run_recipe(tmp_path, "preset=debug", *override.split(), timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and expected in lines[0], lines[0]
    assert not (tmp_path / "run").exists()  # nothing ran


def test_ray_missing_is_one_line_naming_the_extra(tmp_path, monkeypatch):
    # Ray hidden from the recipe's process, installed or not: a None entry in sys.modules makes both
    # ``import ray`` and ``importlib.util.find_spec("ray")`` (what TorchRL checks) see no ray.
    hide = tmp_path / "no_ray"
    hide.mkdir()
    (hide / "sitecustomize.py").write_text("import sys\nsys.modules['ray'] = None\n")
    monkeypatch.setenv("PYTHONPATH", str(hide))
    # a fresh interpreter: sitecustomize runs at start-up, which a fork of the test helper has passed
    proc = run_recipe(tmp_path, "preset=debug", "collector.backend=ray", timeout=120, forked=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines == ["error: collector.backend=ray needs the package ray: pip install -e '.[scale]'"], proc.stderr
    assert not (tmp_path / "run").exists()


def test_ray_batches_are_env_rows_with_unique_trajectories():
    from mist_torchrl.training import merge_worker_rows

    traj = torch.tensor([[[0, 0, 1], [1, 1, 1]], [[0, 0, 0], [1, 2, 2]]])  # [workers, envs, time], ids per worker
    data = TensorDict({("collector", "traj_ids"): traj, "t": torch.arange(3).expand(2, 2, 3)}, [2, 2, 3])
    data.refine_names(None, None, "time")
    rows = merge_worker_rows(data)
    assert list(rows.shape) == [4, 3]
    assert rows["collector", "traj_ids"].tolist() == [[0, 0, 2], [2, 2, 2], [1, 1, 1], [3, 5, 5]]
    assert (rows["t"] == torch.arange(3)).all()


def test_ray_workers_see_a_mask_update(monkeypatch):
    pytest.importorskip("ray", reason=SCALE)
    from datetime import timedelta

    # TorchRL 0.14's Ray weight sync waits a fixed 60 s for the workers to join its store (a private constant, not
    # the TORCHRL_WEIGHT_SYNC_TIMEOUT its other schemes read); on 2 cores shared with other jobs two Ray workers
    # took longer to start, and the test failed on the wait, not on the mask.
    monkeypatch.setattr("torchrl.weight_update._ray._DIST_TIMEOUT", timedelta(seconds=300), raising=False)
    _mask_reaches_workers(workers=2, backend="ray")


@pytest.mark.slow  # 40-140 s on 2 shared cores (a local Ray cluster starts and stops)
def test_ray_recipe_run_trains_and_writes_its_result(tmp_path):
    pytest.importorskip("ray", reason=SCALE)
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, *TINY, "collector.workers=2", "collector.backend=ray", f"eval.out={out}",
                      timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["frames"] == 800 and result["updates"] > 0


def test_joblib_multirun_makes_one_folder_per_job(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher", reason=SCALE)
    sweep = tmp_path / "sweep"
    proc = run_recipe(tmp_path, "-m", "seed=0,1", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", *TINY,
                      "collector.total_frames=400", "collector.init_random_frames=200", f"hydra.sweep.dir={sweep}",
                      timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Joblib.Parallel" in proc.stdout + proc.stderr  # the joblib launcher ran the jobs
    folders = sorted(p.name for p in sweep.iterdir() if p.is_dir() and (p / "eval_return.png").exists())
    assert folders == ["0", "1"], sorted(p.name for p in sweep.iterdir())


def test_submitit_slurm_launcher_dry_run(tmp_path):
    """``hydra/launcher=slurm`` (recipes/config/hydra/launcher/slurm.yaml) composes to hydra's submitit SLURM
    launcher with the recipe's sizes; nothing is submitted. The recipe's override check lets it through."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason=SCALE)
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    argv = ["hydra/launcher=slurm", "hydra.launcher.partition=gpu", "hydra.launcher.timeout_min=600", "seed=3"]
    # The recipe's command line with hydra's --cfg=job: its checks pass, it prints the job's config and runs nothing.
    proc = run_recipe(tmp_path, "--cfg=job", *argv, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "seed: 3" in proc.stdout.splitlines(), proc.stdout[-3000:]
    assert not (tmp_path / "run").exists()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose("config", overrides=argv, return_hydra_config=True)
    GlobalHydra.instance().clear()
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert (launcher.partition, launcher.timeout_min) == ("gpu", 600)
    assert (launcher.nodes, launcher.tasks_per_node, launcher.gpus_per_node) == (1, 1, 1)
    assert launcher.cpus_per_task >= 1 and launcher.mem_gb > 0
    assert launcher.submitit_folder.endswith(".submitit/%j")
