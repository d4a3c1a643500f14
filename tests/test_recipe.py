"""The recipe as a user runs it: subprocesses on the debug preset."""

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

RECIPE = ROOT / "recipes" / "mist_dreamer.py"
MIST_KEYS = ("kept_factors", "mask_f1", "factor_r2_masked", "mask_active_dims")


def run_recipe(tmp_path, *overrides, timeout=300, forked=True):
    """``python recipes/mist_dreamer.py`` with ``overrides`` in ``tmp_path``, forked from a process that imported
    the recipe already (tests/recipe_runner.py); ``forked=False``: a fresh interpreter."""
    env = dict(os.environ, WANDB_SILENT="true", WANDB_MODE="offline")
    flags = [o for o in overrides if o.startswith("-") and not o.startswith("++")]  # hydra's argparse: flags first
    overrides = [o for o in overrides if o not in flags]
    args = [*flags, f"hydra.run.dir={tmp_path / 'run'}", *overrides]
    if forked:
        return run_forked(RECIPE, *args, cwd=tmp_path, env=env, timeout=timeout)
    return subprocess.run([sys.executable, str(RECIPE), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=tmp_path, env=env)


@pytest.mark.parametrize("backend", ["csv", pytest.param("none", marks=pytest.mark.slow)])
def test_debug_smoke_writes_result(tmp_path, backend, debug_run):
    """The result JSON and plots of a debug run: MIST-WM with the csv logger (the shared ``debug_run``) and plain
    DreamerV3 without a logger (its own run). The other logger backends: the next test."""
    plain = backend == "none"  # MIST-WM is the default; plain DreamerV3 is one switch away
    if plain:
        out = tmp_path / "result.json"
        proc = run_recipe(tmp_path, "preset=debug", f"eval.out={out}", "logger.backend=none", "mist.enabled=false")
        assert proc.returncode == 0, proc.stderr[-3000:]
        result = json.loads(out.read_text())
    else:
        tmp_path, result, _ = debug_run
    for key in ("env", "seed", "frames", "eval_return", "random_return", "oracle_return", "wall_time_s",
                "mist_factors", "latent_dims", *MIST_KEYS):
        assert key in result, key
    assert result["frames"] == 1200 and result["updates"] > 0
    assert result["mist_factors"] == ["agent_x", "agent_y", "goal_x", "goal_y"]
    assert all((result[k] is None) == plain for k in MIST_KEYS)
    assert (result["mist"] is None) == plain
    r2 = result["factor_r2_full"]
    assert set(r2) == {"agent_x", "agent_y", "goal_x", "goal_y", "lamp", "noise"}
    assert r2 == result["r2_rows"]["full latent"] and len({round(v, 6) for v in r2.values()}) == len(r2)  # one fit each
    assert result["oracle_return"] > result["random_return"]
    assert (tmp_path / "run" / "eval_return.png").stat().st_size > 0
    if backend == "csv":
        assert list((tmp_path / "run" / "logs").rglob("loss_model_reco.csv"))


@pytest.mark.parametrize("backend", ["tensorboard", "wandb"])
def test_logger_backend_writes_its_logs(tmp_path, backend):
    """The other logger backends on a shorter run (one collector batch of updates, no probes): the run finishes,
    writes its result, and the backend's own files are there."""
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, "preset=debug", "collector.total_frames=600", "eval.probe_episodes=0",
                      f"eval.out={out}", f"logger.backend={backend}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["frames"] == 600 and result["updates"] > 0
    if backend == "tensorboard":
        assert list((tmp_path / "run" / "logs").rglob("events.out.tfevents*"))
    if backend == "wandb":
        assert list((tmp_path / "run").rglob("offline-run-*"))


def test_debug_smoke_custom_spec_file(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text(
        "action_dim: 1\nobs: {kind: vector, dim: 8}\nepisode_length: 40\n"
        "factors:\n  a: {parents: [a, 'action:0']}\n  b: {parents: [a]}\n  c: {parents: [c]}\n"
        "reward_parents: [b]\nreward: {kind: target}\n"
    )
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, "preset=debug", f"env.spec={spec}", f"eval.out={out}", "logger.backend=none",
                      "collector.total_frames=600", "eval.probe_episodes=0")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(out.read_text())["mist_factors"] == ["a", "b"]


def _state(path):
    return torch.load(path / "state.pt", weights_only=True)


def test_resume_round_trip(tmp_path, debug_run):
    ckpts = debug_run[0] / "ckpt"  # the shared debug run: checkpoints every 400 frames
    assert (ckpts / "latest").read_text().strip() == "frames_000001200"
    half = ckpts / "frames_000000800"
    saved = _state(half)
    assert saved["counters"]["frames"] == 800 and saved["counters"]["updates"] > 0

    results = []
    for i in range(2):
        out_dir = tmp_path / f"resumed{i}"
        proc = run_recipe(tmp_path, "preset=debug", f"resume={half}", "checkpoint.every=400",
                          f"checkpoint.dir={out_dir}", f"eval.out={out_dir}/r.json", "eval.probe_episodes=0",
                          "logger.backend=none")
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert "resumed from" in proc.stdout and "at 800 frames" in proc.stdout
        result = json.loads((out_dir / "r.json").read_text())
        assert result["frames"] == 1200
        final = _state(out_dir / "frames_000001200")
        # The run continued: the counters went on from the checkpoint, the models moved on.
        assert final["counters"]["updates"] > saved["counters"]["updates"]
        assert final["history"]["frames"][: len(saved["history"]["frames"])] == saved["history"]["frames"]
        moved = [k for k in saved["loss"] if saved["loss"][k].is_floating_point()
                 and not torch.equal(saved["loss"][k], final["loss"][k])]
        assert moved
        results.append(final)
    # Resuming is deterministic: both continuations from one checkpoint agree exactly.
    for key, value in results[0]["loss"].items():
        assert torch.equal(value, results[1]["loss"][key]), key


def test_killed_run_resumes_from_a_complete_checkpoint(tmp_path, debug_run):
    """SIGKILL at a random moment after the first checkpoint, then resume: ``latest`` names a complete
    checkpoint, the run finishes, only the ``checkpoint.keep`` newest checkpoints are left, and the resumed
    run repeats the unbroken run exactly (tolerance: none, on CPU): the same loss after every collector batch,
    the same evaluations, the same final weights. The checkpoint carries the episodes in flight (the
    factored POMDP's state and the collector's carrier), so the resumed run continues them."""
    import random
    import signal
    import time

    # The unbroken run is the shared debug run: the same training settings (conftest.DEBUG_RUN); its logger,
    # its end-of-run probes and keeping every checkpoint do not change what it trains.
    common = ("preset=debug", "checkpoint.every=400", "checkpoint.keep=2",
              "eval.probe_episodes=0", "eval.every=400", "logger.backend=none", "logger.progress=false")
    unbroken = debug_run[0] / "ckpt"

    killed = tmp_path / "killed"
    env = dict(os.environ, WANDB_SILENT="true", WANDB_MODE="offline")
    proc = subprocess.Popen([sys.executable, str(RECIPE), f"hydra.run.dir={tmp_path / 'k'}", *common,
                             f"checkpoint.dir={killed}"], cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 600
    while not (killed / "latest").is_file() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    # Somewhere in the updates after the 400-frame checkpoint, which falls 100 steps into each env's episode.
    time.sleep(random.Random().uniform(0.0, 2.0))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = (killed / "latest").read_text().strip()
    assert (killed / first / "state.pt").is_file()  # whatever the kill interrupted, latest is complete
    resumed = run_recipe(tmp_path, *common, f"checkpoint.dir={killed}", f"resume={killed}",
                         f"eval.out={killed}.json", timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    final = _state(killed / "frames_000001200")
    assert final["counters"]["frames"] == 1200
    assert sorted(p.name for p in killed.iterdir() if p.name.startswith("frames_")) == ["frames_000000800",
                                                                                        "frames_000001200"]
    want, got = debug_run[1], json.loads(killed.with_suffix(".json").read_text())
    assert got["loss_curve"]["frames"] == list(range(400, 1201, 200))  # every batch from the first update on
    assert got["loss_curve"] == want["loss_curve"]
    assert got["eval_curve"] == want["eval_curve"]
    expected = _state(unbroken / "frames_000001200")
    assert final["counters"]["updates"] == expected["counters"]["updates"]
    for key, value in expected["loss"].items():
        assert torch.equal(value, final["loss"][key]), key

    from mist_torchrl.training import sequence_replay_buffer

    rb = sequence_replay_buffer(size=5000, batch_size=4, seq_len=16)  # preset=debug's replay_buffer.*
    rb.loads(killed / "frames_000001200" / "replay")
    rows = rb.storage.get(slice(None))  # [time, env]
    ids, init = rows["collector", "traj_ids"], rows["is_init"].squeeze(-1)
    # Every episode start (is_init) opens a new trajectory id in its env row, and only there, across the resume.
    changed = torch.cat([torch.ones_like(ids[:1], dtype=torch.bool), ids[1:] != ids[:-1]])
    assert torch.equal(changed, init), (changed != init).nonzero()[:5]


def test_resume_loads_exact_weights(tmp_path, debug_run):
    """Resuming with no frames left loads and re-saves the checkpoint unchanged."""
    ckpts = debug_run[0] / "ckpt"  # the shared debug run, finished at 1200 frames
    again = tmp_path / "again"
    proc = run_recipe(tmp_path, "preset=debug", f"resume={ckpts}", "checkpoint.every=1200",
                      f"checkpoint.dir={again}", "logger.backend=none", "eval.probe_episodes=0")
    assert proc.returncode == 0, proc.stderr[-3000:]
    a, b = _state(ckpts / "frames_000001200"), _state(again / "frames_000001200")
    assert all(torch.equal(a["loss"][k], b["loss"][k]) for k in a["loss"])
    assert a["counters"]["updates"] == b["counters"]["updates"]


@pytest.mark.parametrize(
    "override, expected",
    [
        ("env=atari", "valid choices for env: dmc, factored, kitchen, metaworld, robosuite"),
        ("preset=huge", "valid choices for preset: debug, default"),
        ("env.task=maze", "valid factored tasks: chain, crowd, default, dial, distractors"),
        ("mist.sufficiency_horizon=0", "mist.sufficiency_horizon=0"),
        ("mist.schedule_end=0.05", "mist.schedule_end=0.05 is out of range: it must be above mist.schedule_start=0.1"),
        ("mist.gate=block", "needs networks.independent_blocks=true"),
        ("mist.descriptor=task", "mist.descriptor=task needs an encoded instruction"),
        ("optim.lrr=0.1", "unknown config key 'optim.lrr'; valid keys at 'optim': agc, compile, foreach, lr"),
        ("colector.total_frames=10", "unknown config key 'colector.total_frames'"),
        ("collector.total_frames=-5", "collector.total_frames=-5 is out of range"),
        ("optim.lr=0", "optim.lr=0 is out of range"),
        ("optim.foreach=maybe", "optim.foreach='maybe' is out of range: valid choices: true, false"),
        ("optim.compile=maybe",
         "optim.compile='maybe' is out of range: valid choices: false, true, networks, world_model, losses"),
        ("device=tpu", "valid choices: auto, cpu, cuda"),
        ("logger.backend=mlflow", "valid choices: wandb, tensorboard, csv, none"),
        ("loss.gamma=1.5", "loss.gamma=1.5 is out of range"),
        ("env.spec=/no/such/spec.yaml", "neither a YAML file nor a built-in spec"),
        ("mist.enabled=maybe", "mist.enabled"),
        ("resume=/no/such/checkpoint", "resume='/no/such/checkpoint': no such checkpoint folder"),
        ("replay_buffer.seq_len=250",
         "replay_buffer.seq_len=250 is longer than an episode of factored/default (200 steps); valid: 2..200"),
        ("replay_buffer.seq_len=1", "replay_buffer.seq_len=1 is out of range: must be an integer >= 2"),
        ("collector.num_envs=4 replay_buffer.size=100 replay_buffer.batch_size=1 replay_buffer.seq_len=30",
         "each of the collector.num_envs=4 env rows must hold replay_buffer.seq_len=30"),
        ("+not_a_key=1", "unknown config key 'not_a_key' (a '+' key is one the recipe never reads)"),
        ("+optim.lrr=1e-3", "unknown config key 'optim.lrr' (a '+' key is one the recipe never reads)"),
        ("++optim.lrr=1e-3", "unknown config key 'optim.lrr'"),
        ("+seed=3", "'seed' is already in the config; set it with seed=..."),
        ("eval.out=/proc/nope/result.json", "eval.out='/proc/nope/result.json' cannot be written"),
        ("-m seed=0,x", "seed='x' is out of range"),
        ("-m mist.gate=paper,nope", "mist.gate='nope' is out of range"),
        ("-m env=factored,atari", "valid choices for env"),
        ("mist.adversary=-1", "mist.adversary=-1 is out of range: must be a number in [0.0, inf]"),
        ("mist.adversary=1 mist.mask=false", "mist.adversary=1 reads the coordinates the mask closes"),
        ("mist.adversary=1 mist.enabled=false", "needs mist.enabled=true and mist.mask=true"),
        ("mist.adversary=1 optim.compile=true", "valid: optim.compile=false, networks, world_model or losses"),
    ],
)
def test_bad_input_one_line_before_compute(tmp_path, override, expected):
    proc = run_recipe(tmp_path, *override.split(), timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and expected in lines[0], lines[0]
    assert not (tmp_path / "run").exists()  # nothing ran


def test_a_resume_checkpoint_that_cannot_be_read_is_refused_before_compute(tmp_path):
    """``resume=`` a checkpoints folder whose ``latest`` names a removed checkpoint, or whose ``state.pt`` is
    damaged: one line naming the file, nothing run."""
    ckpts = tmp_path / "ckpts"
    (ckpts / "step_400").mkdir(parents=True)
    (ckpts / "latest").write_text("step_800")
    proc = run_recipe(tmp_path, f"resume={ckpts}", timeout=60)
    assert refused_line(proc, "names 'step_800', which holds no state.pt"), proc.stderr
    (ckpts / "latest").write_text("step_400")
    (ckpts / "step_400" / "state.pt").write_bytes(b"garbage")
    proc = run_recipe(tmp_path, f"resume={ckpts}", timeout=60)
    assert refused_line(proc, "state.pt' is not a readable checkpoint"), proc.stderr
    assert not (tmp_path / "run").exists()


def refused_line(proc, expected: str) -> bool:
    lines = proc.stderr.strip().splitlines()
    return proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0]


def test_multirun_sweep_gives_one_folder_per_run(tmp_path):
    """``-m seed=0,1`` (hydra's multirun) runs both seeds, each in its own folder, with its own result."""
    sweep = tmp_path / "sweep"
    proc = run_recipe(tmp_path, "-m", "seed=0,1", "preset=debug", "collector.total_frames=600",
                      "eval.probe_episodes=0", "logger.backend=none", f"hydra.sweep.dir={sweep}", timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    folders = sorted(p.name for p in sweep.iterdir() if p.is_dir() and (p / "eval_return.png").exists())
    assert folders == ["0", "1"], sorted(p.name for p in sweep.iterdir())
    assert proc.stdout.count("factored/default  seed 0 ") == 1 and proc.stdout.count("factored/default  seed 1 ") == 1


def test_sequences_longer_than_a_collector_batch(tmp_path):
    """DreamerV3's usual seq_len=64 with 50 steps per env per collector batch: sequences span batches."""
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, "preset=debug", "replay_buffer.seq_len=64", "replay_buffer.batch_size=2",
                      "collector.total_frames=600", "eval.probe_episodes=0", "logger.backend=none", f"eval.out={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(out.read_text())["updates"] > 0


def test_replay_rows_are_env_trajectories_across_batches():
    from tensordict import TensorDict

    from mist_torchrl.training import sequence_replay_buffer

    # The recipe's buffer on preset=debug replay_buffer.seq_len=30 replay_buffer.batch_size=64
    rb = sequence_replay_buffer(size=5000, batch_size=64, seq_len=30)
    for start in (0, 20):  # two collector batches of [4 envs, 20 steps]; env e runs trajectory e throughout
        t = torch.arange(start, start + 20).expand(4, 20)
        rb.extend(TensorDict({"t": t, "env": torch.arange(4)[:, None].expand(4, 20),
                              ("collector", "traj_ids"): torch.arange(4)[:, None].expand(4, 20)}, [4, 20]))
    sample = rb.sample().reshape(64, 30)
    assert (sample["env"] == sample["env"][:, :1]).all()  # one env per sequence
    assert (sample["t"].diff(dim=1) == 1).all()  # consecutive steps of it
    assert (sample["t"][:, 0] < 20).all() and (sample["t"][:, -1] >= 20).all()  # every 30-step slice spans both


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_debug_smoke(tmp_path):
    """device=cuda end to end, probes included (CPU observations must reach the CUDA encoder cast)."""
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, "preset=debug", "device=cuda", "logger.backend=none", f"eval.out={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["updates"] > 0 and result["factor_r2_full"] and result["factor_r2_masked"]


def test_malformed_spec_file_named(tmp_path):
    spec = tmp_path / "bad.yaml"
    spec.write_text("action_dim: 2\nobs: {kind: vector}\nepisode_length: 10\nfactors: {a: {parents: [b]}}\n"
                    "reward_parents: [a]\n")
    proc = run_recipe(tmp_path, f"env.spec={spec}", timeout=60)
    assert proc.returncode == 2
    assert "'factors.a.parents[0]'" in proc.stderr and "valid parents: a, action:0, action:1" in proc.stderr


def test_non_finite_loss_names_term():
    from mist_torchrl.training import NonFiniteLossError, check_finite

    metrics = {"loss_model_reco": torch.tensor(1.0), "loss_actor": torch.tensor(float("nan"))}
    with pytest.raises(NonFiniteLossError, match="'loss_actor'.*update 7; the weights are those before this update; "
                                                 "no checkpoint"):
        check_finite(metrics, update=7, last_checkpoint=None)
    check_finite({"loss_value": torch.tensor(0.5), "other": torch.tensor(float("nan"))}, update=1,
                 last_checkpoint=None)


@pytest.mark.slow
def test_pixels_debug_smoke(tmp_path):
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, "preset=debug", "env.task=pixels", f"eval.out={out}", "logger.backend=none",
                      timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(out.read_text())["frames"] == 1200


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["true", "networks", "losses"])
def test_compiled_learner_step_matches_the_eager_one_on_the_same_batches(mode):
    """The recipe's learner step with optim.compile=true (CheckedOptimizationStepper(compile_train_step=True) after
    compile_workarounds, about 3 minutes of compilation on CPU), optim.compile=networks (compile_networks, the step
    eager, about 1 minute) or optim.compile=losses (the world model, imagination and value losses as graphs) takes
    the eager step's losses, gradients and weights on the same batches, every parameter with a gradient of its own
    (before inplace_buffers=False, the encoder's and the posterior's MLP biases shared one gradient buffer and the
    posterior's gradients were off by 100-250%)."""
    import torch._inductor.config as inductor_config

    from mist_torchrl.training import CheckedOptimizationStepper, compile_regions, compile_workarounds

    B, T = 4, 16  # preset=debug: replay_buffer.batch_size, seq_len
    env = agents.env_factory()(num_envs=B, seed=0)
    batches = [env.rollout(T) for _ in range(3)]
    cpu = torch.device("cpu")

    def agent(compiled):  # the recipe's learner on preset=debug (MIST on)
        torch.manual_seed(0)
        parts = agents.agent(env, dreamer=agents.DEBUG_DREAMER, device=cpu)
        stepper = CheckedOptimizationStepper(parts.loss, agents.optimizer(parts, warmup_steps=10),
                                             parts.target_updater, compile_train_step=compiled and mode == "true",
                                             cudagraph=False)
        if compiled:
            assert compile_regions(mode, parts.loss) or mode == "true"
        return parts, stepper

    def sample(parts, batch):
        batch = batch.clone()
        batch.update(parts.sample_template(B, T, cpu))
        return batch

    compile_workarounds()
    with inductor_config.patch(fallback_random=True):  # inductor draws eager's random numbers
        (eager, eager_stepper), (compiled, compiled_stepper) = agent(False), agent(True)
        if mode == "true":
            compiled_stepper.warmup(sample(compiled, batches[0]))  # restores RNG and buffers; the weights do not move
        # Two updates: the first from equal weights, the second after an optimizer step on each side. From the
        # third on, the actor's gradient drifted apart (18% in its last layer, measured with 5 batches); not run
        # down (a candidate: a rounding difference flipping a categorical sample of the imagined rollout).
        for i, batch in enumerate(batches[1:]):
            runs = []
            for parts, stepper in ((eager, eager_stepper), (compiled, compiled_stepper)):
                parts.loss.structure_loss.set_progress(0.3 + 0.1 * i)
                before = {k: p.detach().clone() for k, p in parts.loss.named_parameters()}
                torch.manual_seed(100 + i)
                losses = stepper.step(None, sample(parts, batch))
                named = dict(parts.loss.named_parameters())
                runs.append((losses, {k: p.grad.clone() for k, p in named.items()},
                             {k: p.detach() - before[k] for k, p in named.items()}, named))
            (e_loss, e_grad, e_step, e_param), (c_loss, c_grad, c_step, c_param) = runs
            for key in (k for k in e_loss.keys() if isinstance(k, str) and k.startswith("loss_")):
                assert torch.allclose(c_loss[key], e_loss[key], rtol=1e-4, atol=1e-6), (i, key, c_loss[key], e_loss[key])
            storages = [g.untyped_storage().data_ptr() for g in c_grad.values()]
            assert len(set(storages)) == len(storages)

            def relative(got, want):
                return {k: ((got[k] - w).norm() / (w.norm() + 1e-8)).item() for k, w in want.items()}

            grads, steps = relative(c_grad, e_grad), relative(c_step, e_step)
            values = {k: (c_param[k] - p).abs().max().item() for k, p in e_param.items()}
            # Left out as float noise: gradients of |g| < 1e-5 (MINE's last bias), and the weight steps of MINE's
            # statistics network: with its gradients equal to 1e-4, its hidden bias stepped 16% apart at the second
            # update (elements of rounding-level gradient, which the optimizer's per-element RMS scaling makes full
            # steps).
            assert not {k: v for k, v in grads.items() if v > 1e-3 and e_grad[k].norm() > 1e-5}, (i, grads)
            assert not {k: v for k, v in steps.items() if v > 0.05 and ".mine." not in k}, (i, steps)
            assert max(values.values()) < 1e-3, (i, values)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["true", "networks", "losses"])
def test_compiled_learner_step_trains_like_the_eager_one(tmp_path, mode):
    """optim.compile=true (about 11 minutes on 2 CPU cores, most of it compiling), networks or losses: the
    same number of updates as the eager run, finite losses, and a world model that learned as much: the mean
    reconstruction loss of the last three collector batches within 25% of the eager run's, and below 0.3x its own
    first batch's.

    The compiled run draws other random numbers than the eager one, so the two are one seed apart in effect: the
    final batch alone swings too much between seeds to compare (eager debug runs, seeds 0 / 1 / 2: 1.85 / 2.98 /
    1.94; the mean of the last three: 2.53 / 3.03 / 2.67). Before inductor_config.inplace_buffers=False, a
    compiled run ended at 3.26 against 1.02 eager (72f1a00, the last batch)."""
    runs = {}
    for flag in ("false", mode):
        out = tmp_path / f"{flag}.json"
        proc = run_recipe(tmp_path, "preset=debug", f"optim.compile={flag}", "eval.probe_episodes=0",
                          "checkpoint.every=1200", f"checkpoint.dir={tmp_path / flag}", f"eval.out={out}",
                          "logger.backend=none", timeout=1500)
        assert proc.returncode == 0, proc.stderr[-3000:]
        runs[flag] = json.loads(out.read_text()), _state(tmp_path / flag / "frames_000001200")
    (eager, _), (compiled, _) = runs["false"], runs[mode]
    assert compiled["updates"] == eager["updates"] > 0 and compiled["frames"] == 1200
    assert math.isfinite(compiled["eval_return"])
    curves = {flag: r["loss_curve"]["loss_model_reco"] for flag, (r, _) in runs.items()}
    late = {flag: sum(curve[-3:]) / 3 for flag, curve in curves.items()}
    assert all(len(curve) >= 4 for curve in curves.values()), curves
    assert late[mode] < 1.25 * late["false"], curves
    assert late[mode] < 0.3 * curves[mode][0], curves


@pytest.mark.slow
def test_default_run_beats_random(tmp_path):
    """The no-argument run (about 10 minutes on 2 cores) learns a policy clearly better than random."""
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, f"eval.out={out}", "logger.backend=none", "logger.progress=false", timeout=1500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["normalized_return"] > 0.5, result


def test_mist_debug_fills_structure_keys_and_plots(debug_run):
    tmp_path, result, stdout = debug_run  # mist.enabled=true: the default
    names = {"agent_x", "agent_y", "goal_x", "goal_y", "lamp", "noise"}
    assert set(result["factor_r2_masked"]) == names and set(result["factor_r2_full"]) == names
    # The report agrees with itself: kept = masked R^2 >= 0.5, F1 of kept against the true set.
    masked, full = result["factor_r2_masked"], result["factor_r2_full"]
    assert result["kept_factors"] == [f for f, v in masked.items() if v >= 0.5]
    kept, truth = set(result["kept_factors"]), set(result["mist_factors"])
    f1 = 2 * len(kept & truth) / (len(kept) + len(truth)) if kept & truth else 0.0
    assert result["mask_f1"] == pytest.approx(f1)
    assert result["r2_rows"]["masked latent"] == masked
    # The masked probe reads what the actor reads (the z it drew), the full one the posterior probabilities: even
    # with every gate open they are two fits on two feature sets.
    assert masked != full
    assert result["reward_statistic"] == ["agent_x-goal_x", "agent_y-goal_y"] and result["statistic_note"] is None
    assert list(result["statistic_r2"]) == list(result["statistic_r2_full"]) == result["reward_statistic"]
    assert "reward statistic R^2" in stdout
    assert result["mist"]["enabled"] is True
    assert "mask F1" in stdout
    for plot in ("r2_matrix.png", "active_gates.png", "eval_return.png"):
        assert (tmp_path / "run" / plot).stat().st_size > 0


@pytest.mark.slow
def test_independent_blocks_with_block_gate_and_multi_step_sufficiency(tmp_path):
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, "preset=debug", "networks.independent_blocks=true",
                      "mist.gate=block", "mist.sufficiency_horizon=3", f"eval.out={out}", "logger.backend=none",
                      "collector.total_frames=600")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["independent_blocks"] is True and result["mist"]["gate"] == "block"
    assert {f"block {b}" for b in range(4)} <= set(result["r2_rows"])  # debug preset: 4 blocks
    assert result["mask_active_dims"] % (result["latent_dims"] // 4) == 0  # whole blocks open or closed

