"""Task sequences: the curriculum's proxy, the agent carried between tasks, transfer figures, and the recipe's
``sequence.*`` run (bad inputs refused before compute, a run resumed across a task boundary)."""

import json
import re

import agents
import pytest
import torch
from test_recipe import run_recipe

from mist_torchrl.curriculum import TaskScorer, carry_agent, choose_task, latent_transitions
from mist_torchrl.evaluation.transfer import steps_to_reach, transfer_summary
from mist_torchrl.training import replay_keys

TINY = ("preset=debug", "collector.total_frames=400", "eval.every=200", "eval.probe_episodes=0", "sequence.grow=4",
        "logger.backend=none", "logger.progress=false")


def refused(proc, message):
    lines = proc.stderr.strip().splitlines()
    return proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and re.search(message, lines[0])


def test_the_scorer_disagrees_most_on_the_pair_it_has_not_seen_and_the_curriculum_picks_it():
    """One pair's transitions are learnable and were fitted; the other pair's inputs lie where no member was fitted.
    Its disagreement is the larger, and at a low temperature without domain randomisation the curriculum picks it."""
    g = torch.Generator().manual_seed(0)
    x, a = torch.rand(2000, 6, generator=g), torch.rand(2000, 2, generator=g)
    w = torch.randn(8, 4, generator=g)
    target = torch.tanh(torch.cat([x, a], -1) @ w)
    scorer = TaskScorer(x_dim=6, action_dim=2, target_dim=4, members=5, hidden=32, seed=0)
    before = scorer.disagreement(x, a)
    scorer.fit(x, a, target, updates=300, generator=g)
    seen = scorer.disagreement(x, a)
    unexplored = scorer.disagreement(x + 3.0, a)
    assert seen < before and unexplored > 3 * seen
    choice = choose_task(torch.tensor([float(seen), float(unexplored)]), [1, 1], eta=1e-3, p_dr=0.0, generator=g)
    assert choice.task == 1 and choice.mode == "boltzmann"


def test_latent_transitions_pair_each_step_with_the_next_posterior():
    env = agents.env_factory()(num_envs=2, seed=0, state_dim=16, belief_dim=16)
    parts = agents.agent(env, dreamer=agents.DEBUG_DREAMER)
    keep = [k for k in replay_keys(parts.loss) if not (isinstance(k, tuple) and k[0] == "collector")]
    batch = env.rollout(9, break_when_any_done=False).select(*keep, strict=False)
    t = latent_transitions(parts, batch)
    assert t["x"].shape == (16, 32) and t["action"].shape == (16, 2) and t["target"].shape == (16, 16)
    torch.testing.assert_close(t["action"].reshape(2, 8, 2), batch["action"][:, 1:])
    assert torch.allclose(t["target"].reshape(16, 4, 4).sum(-1), torch.ones(16, 4))  # class probabilities
    assert t["reward_loss"].ndim == 0 and torch.isfinite(t["reward_loss"])


@pytest.mark.parametrize("carry", ["all", "world_model"])
def test_carry_keeps_the_world_model_and_resets_the_task_heads_only_when_asked(carry):
    env = agents.env_factory()(num_envs=1, seed=0, state_dim=16, belief_dim=16)
    parts = agents.agent(env, dreamer=agents.DEBUG_DREAMER)
    with torch.no_grad():  # a trained agent's heads differ from a fresh agent's
        for p in parts.loss.parameters():
            p.add_(0.01)
    opt = agents.optimizer(parts)
    grown = carry_agent(parts, opt, grow=4, carry=carry, seed=1)
    assert grown.parts.state_dim == parts.state_dim + 4
    old, new = parts.encoder.state_dict(), grown.parts.encoder.state_dict()
    assert all(torch.equal(old[k], new[k]) for k in old)  # the encoder is kept as it was
    old_actor = dict(parts.actor.named_parameters())
    new_actor = dict(grown.parts.actor.named_parameters())
    # the actor's hidden layers read the same width after the first: kept (all) or fresh (world_model)
    same = [torch.equal(old_actor[k], new_actor[k]) for k in old_actor if old_actor[k].shape == new_actor[k].shape]
    assert same and (all(same) if carry == "all" else not any(same))
    if carry == "world_model":
        params = dict(grown.parts.loss.named_parameters())
        actor_param = next(p for n, p in params.items() if n.startswith("actor_loss.actor_model."))
        moments = [v for v in grown.optimizer.state.get(actor_param, {}).values()
                   if torch.is_tensor(v) and v.shape == actor_param.shape]
        assert all(not m.any() for m in moments)


def test_transfer_summary_reads_steps_to_the_scratch_level_and_the_gap_at_equal_steps():
    def task(name, frames, returns):
        return {"name": name, "eval_curve": {"frames": frames, "eval_return": returns}, "random_return": -100.0,
                "oracle_return": 0.0}

    prior = {"tasks": [task("a", [10, 20], [-50, -40]), task("b", [10, 20, 30, 40], [-80, -30, -20, -20])]}
    scratch = {"tasks": [task("a", [10, 20], [-60, -50]), task("b", [10, 20, 30, 40], [-90, -70, -50, -30])]}
    (row,) = transfer_summary(prior, scratch)
    assert row["name"] == "b" and row["steps_to_reach"] == 20 and row["steps_ratio"] == 0.5
    assert row["normalized_gap"] == pytest.approx(0.8 - 0.7)
    assert steps_to_reach({"frames": [1, 2], "eval_return": [0, 1]}, 2) is None
    with pytest.raises(ValueError, match="'b' is not in the from-scratch result"):
        transfer_summary(prior, {"tasks": scratch["tasks"][:1]})


def _error_line(capsys, main, argv) -> str:
    """The one ``error:`` line an evaluation CLI exits 2 with (argparse's usage line before it dropped)."""
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    lines = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("usage:")]
    assert len(lines) == 1, lines
    return lines[0]


def test_the_transfer_and_curriculum_tools_name_a_bad_file_in_one_line(tmp_path, capsys):
    from mist_torchrl.evaluation.curriculum import main as curriculum
    from mist_torchrl.evaluation.transfer import main as transfer

    def task(name):
        return {"name": name, "eval_curve": {"frames": [10], "eval_return": [-1.0]}, "random_return": -2.0,
                "oracle_return": 0.0}

    files = {"prior": {"sequence": {"prior": True}, "tasks": [task("a"), task("b")]},
             "scratch": {"sequence": {"prior": False}, "tasks": [task("a"), task("b")]},
             "other": {"sequence": {"prior": False}, "tasks": [task("a"), task("c")]},
             "one": {"sequence": {"prior": True}, "tasks": [task("a")]},
             "nocurve": {"tasks": [{"name": "a"}]}, "list": [1, 2]}
    for name, payload in files.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(payload))
    (tmp_path / "text.json").write_text("not json")
    f = {name: str(tmp_path / f"{name}.json") for name in [*files, "text", "missing"]}
    for argv, message in [
        ([f["missing"], f["scratch"]], r"missing.json' cannot be read: No such file"),
        ([f["text"], f["scratch"]], r"text.json' is not JSON"),
        ([f["list"], f["scratch"]], r"list.json' is not a sequence result"),
        ([f["nocurve"], f["scratch"]], r"nocurve.json': tasks\[0\] is not a task result"),
        ([f["prior"], f["prior"]], r"prior and scratch are the same file"),
        ([f["scratch"], f["prior"]], r"scratch.json was run with sequence.prior=false: the first argument"),
        ([f["one"], f["scratch"]], r"one.json holds 1 task\(s\)"),
        ([f["prior"], f["other"]], r"prior.json against .*other.json: task 'b' is not in the from-scratch result"),
    ]:
        assert re.search(message, _error_line(capsys, transfer, argv)), (argv, message)
    transfer([f["prior"], f["scratch"]])  # the good pair prints its rows
    assert json.loads(capsys.readouterr().out)[0]["name"] == "b"
    sequence = {**files["prior"], "curriculum": {"mode": "fixed"},
                "world_model_error": [{"stage": 0, "frames": 10, "max": 1.0, "argmax": "a", "tasks": {}}]}
    (tmp_path / "seq.json").write_text(json.dumps(sequence))
    seq = str(tmp_path / "seq.json")
    for argv, message in [
        ([f["text"]], r"text.json' is not JSON"),
        ([f["prior"]], r"prior.json has no world_model_error"),
        ([seq, "--plot", str(tmp_path)], r"--plot .*: give an image file ending in .png, .pdf, .svg"),
        ([seq, "--plot", str(tmp_path / "no" / "c.png")], r"its folder .* does not exist or is not writable"),
    ]:
        assert re.search(message, _error_line(capsys, curriculum, argv)), (argv, message)
    (tmp_path / "nocurr.json").write_text(json.dumps({k: v for k, v in sequence.items() if k != "curriculum"}))
    assert "has no curriculum.mode" in _error_line(capsys, curriculum, [str(tmp_path / "nocurr.json")])


def test_the_sequence_plot_names_the_task_each_scored_pick_entered(tmp_path, monkeypatch):
    import matplotlib.axes

    from mist_torchrl.evaluation.transfer import plot_sequence

    ticks = []
    monkeypatch.setattr(matplotlib.axes.Axes, "set_xticks",
                        lambda self, t, labels=None, **kw: ticks.append((list(t), list(labels or []))))
    curve = {"frames": [10, 20], "eval_return": [-5.0, -4.0]}
    result = {"sequence": {"prior": True}, "tasks": [{"name": n, "eval_curve": curve} for n in "abc"],
              "curriculum": {"picks": [
                  {"candidates": ["a", "b", "c"], "scores": None, "probs": [1 / 3] * 3, "chosen": "a", "how": "random",
                   "stage": 0},
                  {"candidates": ["b", "c"], "scores": [2.0, 1.0], "probs": [0.99, 0.01], "chosen": "c",
                   "how": "random", "stage": 1},
                  {"candidates": ["b"], "scores": None, "probs": None, "chosen": "b", "how": "last", "stage": 2}]},
              "world_model_error": [{"stage": i, "frames": 10 * (i + 1), "tasks": {n: {"total": 1.0 + i} for n in "abc"},
                                     "max": 1.0 + i, "argmax": "a"} for i in range(3)]}
    plot_sequence(tmp_path / "s.png", result)
    assert (tmp_path / "s.png").stat().st_size > 0
    assert ticks == [([1], ["pick 1\nc (uniform)"])]  # one scored pick; the uniform one's choice, not the argmax


def test_the_curriculum_summary_compares_the_final_max_error_and_returns_by_curriculum(tmp_path):
    from mist_torchrl.evaluation.curriculum import curriculum_summary, main

    def run(mode, seed, maxima, returns):
        return {"curriculum": {"mode": mode}, "seed": seed,
                "tasks": [{"name": n, "normalized_return": r} for n, r in zip("abc", returns)],
                "world_model_error": [{"stage": i, "frames": 10 * (i + 1), "max": m, "argmax": "a", "tasks": {
                    "a": {"loss_model_reco": 1.0, "loss_model_reward": m, "loss_model_continue": 0.5, "total": 0.0},
                    "b": {"loss_model_reco": 2.0 + m, "loss_model_kl": 1.0, "loss_model_reward": 0.0}}}
                                      for i, m in enumerate(maxima)]}

    summary = curriculum_summary([run("random", 0, [3.0, 2.0], [0.2, 0.4, 0.6]),
                                  run("random", 1, [3.0, 1.0], [0.0, 0.0, 0.3]),
                                  run("disagreement", 0, [4.0, 0.5], [1.0, 1.0, 1.0])])
    assert summary["by_curriculum"]["random"]["final_max_error"] == [2.0, 1.0]
    assert summary["by_curriculum"]["random"]["mean_final_max_error"] == 1.5
    assert summary["by_curriculum"]["random"]["mean_of_mean_normalized_return"] == pytest.approx(0.25)
    assert summary["by_curriculum"]["disagreement"]["mean_final_max_error"] == 0.5
    assert summary["runs"][0]["order"] == ["a", "b", "c"]
    # The parts: reward and continuation against the rest; "total" counted in neither.
    assert summary["runs"][0]["final_max_by_part"] == {"observation": {"max": 5.0, "argmax": "b"},
                                                       "reward": {"max": 2.5, "argmax": "a"}}
    assert summary["by_curriculum"]["random"]["mean_final_max_observation"] == pytest.approx(4.5)
    assert summary["by_curriculum"]["random"]["mean_final_max_reward"] == pytest.approx(2.0)
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps({"tasks": [], "curriculum": {"mode": "fixed"}}))
    with pytest.raises(SystemExit):
        main([str(bare)])


def test_branched_targets_start_from_the_sources_agent_also_after_a_kill_and_resume(tmp_path):
    """``sequence.branch=true``, one source and two targets, killed once the first target's boundary is written:
    the killed run left no ``eval.out`` (only the run folder's ``sequence.json``), and the resumed run trains the
    second target from the agent the source left, kept in the boundary: both targets have the latent grown once
    (source + 4; from the first target's agent it would be grown twice, + 8)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from test_recipe import RECIPE

    args = [*TINY, "sequence.tasks=[pair_reach,pair_lamp,seq_move_1]", "sequence.targets=2", "sequence.branch=true",
            "sequence.error_steps=0", "checkpoint.every=400", f"checkpoint.dir={tmp_path / 'ckpt'}",
            f"eval.out={tmp_path / 'r.json'}"]
    boundary = tmp_path / "ckpt" / "boundary_002" / "sequence.pt"
    env = dict(os.environ, WANDB_SILENT="true", WANDB_MODE="offline")
    log = tmp_path / "killed.log"
    with open(log, "w") as out:  # a file, not a pipe: a full pipe would stall the run before its boundary
        proc = subprocess.Popen([sys.executable, str(RECIPE), f"hydra.run.dir={tmp_path / 'run'}", *args],
                                cwd=tmp_path, env=env, stdout=out, stderr=subprocess.STDOUT)
        deadline = time.time() + 600
        while not boundary.is_file() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert boundary.is_file(), log.read_text()[-3000:]
    assert not (tmp_path / "r.json").exists()  # a killed sequence leaves no result where a finished one is looked for
    assert len(json.loads((tmp_path / "run" / "sequence.json").read_text())["tasks"]) == 2
    proc = run_recipe(tmp_path, *args, f"resume={tmp_path / 'ckpt'}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resumed the sequence after 2 of 3 tasks" in proc.stdout
    result = json.loads((tmp_path / "r.json").read_text())
    source, first, second = result["tasks"]
    assert [t["name"] for t in result["tasks"]] == ["pair_reach", "pair_lamp", "seq_move_1"]
    assert [p["how"] for p in result["curriculum"]["picks"]] == ["last", "target", "target"]
    assert first["latent_dims"] == second["latent_dims"] == source["latent_dims"] + 4


@pytest.mark.parametrize("overrides, message", [
    (["sequence.tasks=[pair_reach,pair_lamp,chain]", "sequence.targets=1", "sequence.branch=true"],
     r"sequence.branch=true with sequence.targets=1: .* needs sequence.targets >= 2"),
    (["sequence.tasks=[pair_reach,no_such_task]"], r"'no_such_task' is not a task: give suite/task"),
    (["sequence.tasks=[pair_reach]"], r"needs at least 2 tasks"),
    (["sequence.tasks=[pair_reach,pair_lamp]", "sequence.grow=6"], r"sequence.grow=6 .* multiple of networks"),
    (["sequence.tasks=[pair_reach,pair_lamp]", "sequence.curriculum=greedy"], r"sequence.curriculum='greedy'; valid"),
    (["sequence.tasks=[pair_reach,pair_lamp]", "sequence.error_steps=-1"], r"sequence.error_steps=-1 is out of range"),
    (["sequence.tasks=[pair_reach,missing.yaml]"], r"'missing.yaml': no such spec file"),
    (["sequence.tasks=[metaworld/door-unlock,metaworld/door-shut]"], r"'metaworld/door-shut': unknown metaworld task"),
    (["sequence.tasks=pair_reach"], r"sequence.tasks='pair_reach' is not a list: give sequence.tasks=\[A,B"),
    (["sequence.tasks={a:pair_reach,b:pair_lamp}"], r"override sequence.tasks=\{a:pair_reach.*Cannot merge DictConfig"),
    (["sequence.tasks=[factored/pair_reach,pair_reach]"], r"names one task twice \('factored/pair_reach' and "),
])
def test_a_bad_sequence_is_refused_before_compute(tmp_path, overrides, message):
    proc = run_recipe(tmp_path, *overrides)
    assert refused(proc, message), proc.stderr


def test_a_spec_path_in_a_folder_named_like_a_suite_is_a_path_and_its_twin_a_duplicate(tmp_path):
    """``factored/c.yaml`` is the file in the folder ``factored/`` (not the factored suite's task ``c.yaml``), and
    a built-in spec named once by its name and once by its file is one task twice."""
    from mist_torchrl.envs import builtin_specs

    (tmp_path / "factored").mkdir()
    (tmp_path / "factored" / "c.yaml").write_text(builtin_specs()["seq_object_1"].read_text())
    proc = run_recipe(tmp_path, "sequence.tasks=[factored/c.yaml,factored/d.yaml]")
    assert refused(proc, r"entry 'factored/d.yaml': no such spec file"), proc.stderr  # c.yaml was read as a file
    proc = run_recipe(tmp_path, f"sequence.tasks=[pair_reach,{builtin_specs()['pair_reach']}]")
    assert refused(proc, r"names one task twice \('pair_reach' and '.*pair_reach.yaml'\)"), proc.stderr


def test_a_spec_that_does_not_parse_or_cannot_share_the_agent_is_refused(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("action_dim: 2\nobs: {kind: vector, dim: 32}\nepisode_length: 200\nfactors: {}\n")
    proc = run_recipe(tmp_path, f"sequence.tasks=[pair_reach,{bad}]")
    assert refused(proc, r"sequence.tasks entry '.*bad.yaml': invalid factored spec field"), proc.stderr
    narrow = tmp_path / "narrow.yaml"
    narrow.write_text("action_dim: 2\nobs: {kind: vector, dim: 16}\nepisode_length: 200\n"
                      "factors:\n  a: {parents: [a, 'action:0']}\nreward_parents: [a]\n"
                      "reward: {kind: target, targets: {a: 0.5}}\n")
    proc = run_recipe(tmp_path, f"sequence.tasks=[pair_reach,{narrow}]")
    assert refused(proc, r"sequence.tasks: .*obs.dim 16 .* 32"), proc.stderr


@pytest.mark.parametrize("content", [b"not a checkpoint", b"PK\x03\x04" + b"\x00" * 40])
def test_a_damaged_boundary_state_is_named_before_compute(tmp_path, content):
    """``resume=`` a boundary whose ``sequence.pt`` is damaged (not a zip; a zip cut short): one line naming the
    file, before any env is built (the recipe once ended in torch's traceback after the preflight)."""
    for folder in (tmp_path / "b", tmp_path / "ck" / "boundary_001"):  # a boundary, a sequence's checkpoints
        folder.mkdir(parents=True)
        (folder / "sequence.pt").write_bytes(content)
    for resume in (tmp_path / "b", tmp_path / "ck"):
        proc = run_recipe(tmp_path, *TINY, "sequence.tasks=[pair_reach,pair_lamp]", f"resume={resume}")
        assert refused(proc, r"resume: '.*sequence.pt' is not a readable sequence state"), proc.stderr
        assert not (tmp_path / "run" / "tasks").exists()


@pytest.mark.metaworld
def test_tasks_whose_actions_differ_are_refused_before_training(tmp_path):
    proc = run_recipe(tmp_path, *TINY, "sequence.tasks=[pair_reach,metaworld/door-open]")
    assert refused(proc, r"'metaworld/door-open' has observation .* action \(4,\).* share one agent"), proc.stderr
    assert not (tmp_path / "run" / "tasks").exists()


def test_a_sequence_run_resumes_across_a_task_boundary(tmp_path):
    """A two-task run with the prior, and the same run resumed from the checkpoint at its task boundary: the second
    task's result is the same to the last digit, the latent grew on entering it, the first task was not run again."""
    seq = ("sequence.tasks=[pair_reach,pair_lamp]", "eval.probe_episodes=4", "eval.probe_steps=100")
    full, again = tmp_path / "full", tmp_path / "again"
    full.mkdir()
    again.mkdir()
    proc = run_recipe(full, *TINY, *seq, "checkpoint.every=400", f"eval.out={full / 'r.json'}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((full / "r.json").read_text())
    first, second = result["tasks"]
    assert [t["name"] for t in result["tasks"]] == ["pair_reach", "pair_lamp"]
    assert second["latent_dims"] == first["latent_dims"] + 4
    for key in ("eval_return", "random_return", "oracle_return", "normalized_return", "eval_curve", "mask_f1",
                "factor_r2_masked", "factor_r2_full", "mist_factors", "latent_dims"):
        assert key in second
    assert second["mist_factors"] == ["lamp", "heat"] and first["frames"] == second["frames"] == 400
    assert [p["how"] for p in result["curriculum"]["picks"]] == ["fixed", "last"]
    assert (full / "run" / "sequence.png").stat().st_size > 0
    errors = result["world_model_error"]  # after each task, every task of the set on its fixed batch
    assert [(e["stage"], e["frames"], sorted(e["tasks"])) for e in errors] == [
        (0, 400, ["pair_lamp", "pair_reach"]), (1, 800, ["pair_lamp", "pair_reach"])]
    for e in errors:
        totals = {name: terms["total"] for name, terms in e["tasks"].items()}
        assert e["max"] == max(totals.values()) and totals[e["argmax"]] == e["max"]
        assert all(t["loss_model_reco"] > 0 and t["loss_model_reward"] >= 0 for t in e["tasks"].values())
    assert errors[0]["tasks"] != errors[1]["tasks"]  # the second task's training moved the world model
    # the first task's mask read on the final latent: its own selection there, the 4 coordinates added since closed
    earlier = first["mask_on_final_latent"]
    assert earlier["latent_dims"] == second["latent_dims"] and set(earlier["factor_r2_masked"]) == set(
        first["factor_r2_masked"]) and earlier["mask_active_dims"] <= first["latent_dims"]
    assert "mask_on_final_latent" not in second

    proc = run_recipe(again, *TINY, *seq, f"resume={full / 'run' / 'checkpoints' / 'boundary_001'}",
                      f"eval.out={again / 'r.json'}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resumed the sequence after 1 of 2 tasks" in proc.stdout
    resumed = json.loads((again / "r.json").read_text())
    assert resumed["tasks"][0] == first  # its mask on the final latent read again from the boundary's snapshot
    assert resumed["tasks"][1]["eval_curve"] == second["eval_curve"]
    assert not (again / "run" / "tasks" / "0-pair_reach").exists()  # the first task was not trained again
    # the first entry comes back from the boundary, the second is measured again on the same fixed batches
    assert resumed["world_model_error"] == errors
