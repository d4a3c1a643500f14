"""``mist_dreamer.py sequence.tasks=[A,B,C]``: tasks trained one after another, each from the agent the last one left
(``sequence.prior=true``: the latent grown by ``sequence.grow``) or from scratch (``false``, the baseline).

How growth and the curriculum combine (README, "Task sequences"): a task is *entered* once, when the curriculum
picks it among the tasks not trained yet, and entering it grows the latent; it is then trained for
``collector.total_frames`` on its own replay buffer, with its own mask, policy and value (each task's copy, started
from the last task's with ``sequence.carry=all``, fresh with ``world_model``). ``sequence.curriculum``: ``fixed``
the given order; ``random`` uniform among the tasks left (the paper's w/o-curriculum ablation); ``disagreement``
Eq. 6: an ensemble of one-step latent predictors fitted on the last task's latent transitions scores each task left
on a batch of random-policy steps in its env (disagreement plus the world model's reward loss), and the next task
is drawn from the Boltzmann distribution of the scores (with domain randomisation ``sequence.p_dr``; uniform
before any world model is trained, the empty-buffer rule).
"""

from __future__ import annotations

import contextlib
import copy
from pathlib import Path

import torch
import yaml
from config_checks import CONFIG_DIR, ConfigError
from omegaconf import DictConfig, ListConfig, OmegaConf

from mist_torchrl.curriculum import CARRY, carry_agent, choose_task, score_candidates, world_model_error
from mist_torchrl.envs import SUITES, MissingDependencyError, SpecError, builtin_specs, canonical_task, suite_tasks
from mist_torchrl.evaluation import write_json
from mist_torchrl.training import read_state_file, replay_keys, rng_state, set_rng_state
from mist_torchrl.world_model import earlier_mask_state

CURRICULA = ("fixed", "random", "disagreement")
SEQUENCE_STATE = "sequence.pt"


# --------------------------------------------------------------------------- tasks
def parse_task(entry) -> tuple[str, str, str | None]:
    """``(suite, task, spec path or None)`` of one ``sequence.tasks`` entry: ``suite/task`` (``metaworld/door-open``),
    a factored spec path (``*.yaml``), or a built-in factored spec name (``pair_reach``)."""
    entry = str(entry)
    if entry.endswith((".yaml", ".yml")):  # a path first: factored/a.yaml is a file in a folder, not suite/task
        if not Path(entry).is_file():
            raise ConfigError(f"sequence.tasks entry {entry!r}: no such spec file")
        return "factored", Path(entry).stem, entry
    suite, _, task = entry.partition("/")
    if task and suite in SUITES:
        return suite, task, None
    if Path(entry).is_file():
        return "factored", Path(entry).stem, entry
    if entry in builtin_specs():
        return "factored", entry, None
    raise ConfigError(f"sequence.tasks entry {entry!r} is not a task: give suite/task (suites: {', '.join(SUITES)}), "
                      f"a factored spec path (*.yaml) or a built-in spec ({', '.join(sorted(builtin_specs()))})")


def _spec_source(suite_task: tuple[str, str, str | None]) -> str:
    _, task, path = suite_task
    return path or task


def _task_identity(suite_task: tuple[str, str, str | None]) -> tuple[str, str]:
    """What a duplicate is: the same spec file (a built-in name and its file are one task) or the same suite task
    under the suite's own name (robosuite's ``lift`` and ``Lift``)."""
    suite, task, path = suite_task
    if suite == "factored":
        source = Path(path) if path else builtin_specs().get(task)
        return suite, str(source.resolve()) if source is not None else task
    return suite, str(canonical_task(suite, task))


def check_sequence(cfg: DictConfig) -> None:
    """``sequence.*`` before any compute: every entry a task, the factored specs able to share one agent, the
    switches valid, and growth possible on this config's latent (one line naming the bad value)."""
    s = cfg.sequence
    if s.tasks is not None and not isinstance(s.tasks, (ListConfig, list, tuple)):
        raise ConfigError(f"sequence.tasks={s.tasks!r} is not a list: give sequence.tasks=[A,B,...] (in brackets)")
    tasks = list(s.tasks or [])
    if len(tasks) < 2:
        raise ConfigError(f"sequence.tasks={tasks} needs at least 2 tasks (one task: leave sequence.tasks empty)")
    parsed = [parse_task(t) for t in tasks]
    for key, valid in (("curriculum", CURRICULA), ("carry", CARRY)):
        if s[key] not in valid:
            raise ConfigError(f"sequence.{key}={s[key]!r}; valid choices: {', '.join(valid)}")
    for key in ("prior", "branch"):
        if not isinstance(s.get(key, False), bool):
            raise ConfigError(f"sequence.{key}={s[key]!r}; valid choices: true, false")
    grow, classes = s.grow, cfg.networks.num_classes
    if isinstance(grow, bool) or not isinstance(grow, int) or grow < 0 or grow % classes:
        raise ConfigError(f"sequence.grow={grow!r} is out of range: an integer multiple of "
                          f"networks.num_classes={classes} (the latent grows by whole categoricals), >= 0")
    if s.prior and grow and cfg.networks.independent_blocks:
        raise ConfigError("sequence.grow > 0 with networks.independent_blocks=true: growth would reassign the "
                          "categoricals to blocks; use sequence.grow=0 or independent_blocks=false")
    if s.prior and grow and cfg.mist.get("latent", "stock") != "stock":
        raise ConfigError(f"sequence.grow > 0 with mist.latent={cfg.mist.latent}: growth knows the stock latent only; "
                          "use sequence.grow=0 or mist.latent=stock")
    if s.prior and grow and cfg.mist.enabled and cfg.mist.gate == "block":
        raise ConfigError("sequence.grow > 0 with mist.gate=block: the block gate follows the independent blocks")
    for key, low, high in (("eta", 0.0, float("inf")), ("p_dr", 0.0, 1.0)):
        value = s[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high or (
                key == "eta" and value == 0):
            raise ConfigError(f"sequence.{key}={value!r} is out of range: valid {'> 0' if key == 'eta' else '0..1'}")
    targets = s.get("targets", 0)
    if isinstance(targets, bool) or not isinstance(targets, int) or not 0 <= targets < len(tasks):
        raise ConfigError(f"sequence.targets={targets!r} is out of range: an integer, the number of final entries of "
                          f"sequence.tasks held for last, 0..{len(tasks) - 1}")
    if s.get("branch", False) and targets < 2:
        raise ConfigError(f"sequence.branch=true with sequence.targets={targets}: branching starts every target from "
                          "the agent the sources left, so it needs sequence.targets >= 2")
    if cfg.get("resume") is not None and Path(str(cfg.resume)).exists():  # a missing one: validate_config names it
        _resume_point(cfg.resume)  # a damaged boundary state named now, not after the envs are built
    target_frames = s.get("target_frames")
    low = cfg.collector.num_envs * cfg.replay_buffer.seq_len
    if target_frames is not None and (isinstance(target_frames, bool) or not isinstance(target_frames, int)
                                      or target_frames < low):
        raise ConfigError(f"sequence.target_frames={target_frames!r} is out of range: null (collector.total_frames) "
                          f"or an integer >= num_envs * seq_len = {low}")
    error_steps = s.get("error_steps", 0)
    if isinstance(error_steps, bool) or not isinstance(error_steps, int) or error_steps < 0:
        raise ConfigError(f"sequence.error_steps={error_steps!r} is out of range: an integer >= 0 (0: the world-model "
                          "error per task is not measured)")
    for key in ("score_steps", "ensemble_updates", "members"):
        if isinstance(s[key], bool) or not isinstance(s[key], int) or s[key] < (2 if key == "members" else 1):
            raise ConfigError(f"sequence.{key}={s[key]!r} is out of range: an integer >= "
                              f"{2 if key == 'members' else 1}")
    for entry, (suite, task, _) in zip(tasks, parsed):
        if suite != "factored":
            try:
                valid = suite_tasks(suite)
            except MissingDependencyError as err:
                raise ConfigError(f"sequence.tasks entry {str(entry)!r}: {err}") from None
            if canonical_task(suite, task) not in valid:
                raise ConfigError(f"sequence.tasks entry {str(entry)!r}: unknown {suite} task {task!r}; valid "
                                  f"{suite} tasks: {', '.join(valid)}")
    seen = {}
    for entry, p in zip(tasks, parsed):
        key, entry = _task_identity(p), str(entry)
        if key in seen:
            twice = f"{entry!r} twice" if seen[key] == entry else f"one task twice ({seen[key]!r} and {entry!r})"
            raise ConfigError(f"sequence.tasks={[str(t) for t in tasks]} names {twice}; each task is entered once")
        seen[key] = entry
    factored = [(i, p) for i, p in enumerate(parsed) if p[0] == "factored"]
    if factored:
        from mist_torchrl.envs import load_spec, sequence_specs

        for i, p in factored:
            try:
                load_spec(_spec_source(p))
            except SpecError as err:
                raise ConfigError(f"sequence.tasks entry {str(tasks[i])!r}: {err}") from None
        try:
            specs = sequence_specs([_spec_source(p) for _, p in factored])
        except SpecError as err:
            raise ConfigError(f"sequence.tasks: {err}") from None
        pixels = any(sp.obs_kind == "pixels" for sp in specs)
        if pixels and s.prior and grow:
            raise ConfigError("sequence.grow > 0 on pixel observations: growth keeps the function of vector "
                              "agents only (mist_torchrl.world_model.grow_latent); use sequence.grow=0")
    if s.prior and grow and any(p[0] != "factored" for p in parsed) and cfg.env.get("from_pixels", False):
        raise ConfigError("sequence.grow > 0 with env.from_pixels=true: growth keeps the function of vector agents "
                          "only; use sequence.grow=0")


def task_configs(cfg: DictConfig, run_dir: Path) -> list[tuple[str, DictConfig]]:
    """``(entry, config)`` of each ``sequence.tasks`` entry: ``cfg`` with its ``env`` section for that task (a
    suite task: the suite's ``env/<suite>.yaml`` unless the run's env is that suite, with the run's distractors and
    task descriptor), one-task keys (no sequence, no ``eval.out``), and a checkpoint folder per task. Factored
    specs are written to ``<run_dir>/specs/`` with ``draws: per_name`` and the first one's seed, so that a factor of
    one name keeps its dynamics and its part of the observation in every task (``mist_torchrl.envs.sequence_specs``)."""
    from mist_torchrl.envs import sequence_specs, spec_dict

    entries = [str(t) for t in cfg.sequence.tasks]
    parsed = [parse_task(t) for t in entries]
    factored = [i for i, p in enumerate(parsed) if p[0] == "factored"]
    specs = dict(zip(factored, sequence_specs([_spec_source(parsed[i]) for i in factored]))) if factored else {}
    root = Path(cfg.checkpoint.dir) if cfg.checkpoint.dir else run_dir / "checkpoints"
    out = []
    for i, (entry, (suite, task, _)) in enumerate(zip(entries, parsed)):
        base = OmegaConf.to_container(cfg, resolve=True)
        base.pop("sequence")
        if suite == "factored":
            spec_path = run_dir / "specs" / f"{i}-{task}.yaml"
            spec_path.parent.mkdir(parents=True, exist_ok=True)
            spec_path.write_text(yaml.safe_dump(spec_dict(specs[i]), sort_keys=False))
            env = {**base["env"], "name": "factored", "task": task, "spec": str(spec_path)} if base["env"]["name"] == \
                "factored" else {**OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / "env" / "factored.yaml")),
                                 "task": task, "spec": str(spec_path)}
        elif base["env"]["name"] == suite:
            env = {**base["env"], "task": task, "spec": None}
        else:
            env = {**OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / "env" / f"{suite}.yaml")), "task": task}
        for key in ("distractors", "task_descriptor"):
            if key in base["env"] and key in env:
                env[key] = base["env"][key]
        base.update(env=env, resume=None)
        base["eval"]["out"] = None
        base["checkpoint"]["dir"] = str(root / f"task_{i}")
        if i >= len(entries) - cfg.sequence.get("targets", 0) and cfg.sequence.get("target_frames") is not None:
            base["collector"]["total_frames"] = cfg.sequence.target_frames
        out.append((entry, OmegaConf.create(base)))
    return out


# --------------------------------------------------------------------------- curriculum
def _loss_keys(parts) -> list:
    """The keys the loss reads of a batch, less the collector's bookkeeping."""
    return [k for k in replay_keys(parts.loss) if not (isinstance(k, tuple) and k[0] == "collector")]


def _samples(replay_buffer, parts, *, count: int, batch_size: int, seq_len: int, device) -> list:
    keep = _loss_keys(parts)
    return [replay_buffer.sample().reshape(batch_size, seq_len).select(*keep, strict=False).to(device)
            for _ in range(count)]


def score_tasks(cfg: DictConfig, candidates: list[tuple[str, DictConfig]], *, parts, replay_buffer, build_env,
                device, seed: int) -> dict:
    """Eq. 6's score of each candidate (:func:`~mist_torchrl.curriculum.score_candidates`): the ensemble fitted on
    16 replayed batches of the last task, each candidate's batch ``sequence.score_steps`` random-policy steps of its
    env in ``collector.num_envs`` envs."""
    s, rb = cfg.sequence, cfg.replay_buffer
    fit = _samples(replay_buffer, parts, count=16, batch_size=rb.batch_size, seq_len=rb.seq_len, device=device)
    keep = _loss_keys(parts)
    batches = []
    for _, task_cfg in candidates:
        with contextlib.closing(build_env(task_cfg, num_envs=cfg.collector.num_envs, seed=seed, parts=parts)) as env:
            batches.append(env.rollout(s.score_steps, break_when_any_done=False).select(*keep, strict=False).to(device))
    return score_candidates(parts, fit, batches, members=s.members, updates=s.ensemble_updates, seed=seed)


#: Offset of the seed of the random-policy batches the world-model error is measured on (one fixed batch per task).
ERROR_SEED_OFFSET = 7919


def error_batches(cfg: DictConfig, configs, *, parts, build_env, device) -> list:
    """One ``[num_envs, sequence.error_steps]`` batch of random-policy steps per task of ``configs``, the keys the
    loss reads: the same data however the sequence went (its own random stream, seeded by ``seed`` and the task's
    position; the global stream untouched), so the errors of different runs and stages compare."""
    keep = _loss_keys(parts)
    batches = []
    for i, (_, task_cfg) in enumerate(configs):
        seed = cfg.seed + ERROR_SEED_OFFSET + i
        with torch.random.fork_rng(devices=[]), contextlib.closing(
                build_env(task_cfg, num_envs=cfg.collector.num_envs, seed=seed, parts=parts)) as env:
            torch.manual_seed(seed)
            batch = env.rollout(cfg.sequence.error_steps, break_when_any_done=False)
        batches.append(batch.select(*keep, strict=False).to(device))
    return batches


def error_entry(configs, batches, *, parts, stage: int, frames: int) -> dict:
    """``world_model_error`` entry after stage ``stage`` (``frames`` env steps in all so far): each task's world-model
    loss terms (:func:`~mist_torchrl.curriculum.world_model_error`) on its fixed batch, and ``max`` / ``argmax``:
    the largest ``total`` over the tasks and whose it is (the paper's min-max target)."""
    per_task = {}
    with torch.random.fork_rng(devices=[]):  # the model's sampled posterior draws leave the global stream alone
        for (name, _), batch in zip(configs, batches):
            per_task[name] = {k: round(v, 6) for k, v in world_model_error(parts, batch).items()}
    worst = max(per_task, key=lambda n: per_task[n]["total"])
    return {"stage": stage, "frames": frames, "tasks": per_task, "max": per_task[worst]["total"], "argmax": worst}


def next_task(cfg: DictConfig, left: list[int], configs, *, trained, generator, build_env, device, seed) -> dict:
    """The curriculum's pick among ``left`` (indices of ``configs``): a log entry with the candidates, their
    scores and probabilities, the task chosen and how."""
    names = [configs[i][0] for i in left]
    mode = cfg.sequence.curriculum
    entry = {"candidates": names, "scores": None, "probs": None}
    if len(left) == 1 or mode == "fixed":
        return {**entry, "chosen": left[0], "how": "last" if len(left) == 1 else "fixed"}
    scores = torch.zeros(len(left))
    sizes = torch.zeros(len(left)) if trained is None else torch.ones(len(left))  # nothing trained: uniform
    p_dr = 1.0 if mode == "random" else cfg.sequence.p_dr
    if mode == "disagreement" and trained is not None:
        parts, replay_buffer = trained
        entry.update(score_tasks(cfg, [configs[i] for i in left], parts=parts, replay_buffer=replay_buffer,
                                 build_env=build_env, device=device, seed=seed))
        scores = torch.tensor(entry["score"])
    choice = choose_task(scores, sizes, eta=cfg.sequence.eta, p_dr=p_dr, generator=generator)
    entry.update(probs=[round(float(p), 6) for p in choice.probs], chosen=left[choice.task], how=choice.mode)
    if "score" in entry:
        entry["scores"] = entry.pop("score")
    return entry


def pick_next(cfg: DictConfig, left: list[int], configs, **kwargs) -> dict:
    """:func:`next_task` among the sources left; once none is left, the targets (the last ``sequence.targets``
    entries) one by one in the given order (``how``: ``target``)."""
    first_target = len(configs) - cfg.sequence.get("targets", 0)
    sources = [i for i in left if i < first_target]
    if sources:
        return next_task(cfg, sources, configs, **kwargs)
    return {"candidates": [configs[i][0] for i in left], "scores": None, "probs": None, "chosen": left[0],
            "how": "target"}


# --------------------------------------------------------------------------- the run
def _resume_point(path) -> tuple[dict | None, Path | None]:
    """``(boundary state, checkpoints folder of the sequence)`` of ``resume=``: a boundary folder
    (``boundary_<n>/``: the next task from its start) or the sequence's checkpoints folder (its latest boundary, and
    the next task's own checkpoints when it has some)."""
    path = Path(path)
    if (path / SEQUENCE_STATE).is_file():
        return _read_state(path / SEQUENCE_STATE), None
    boundaries = sorted(path.glob("boundary_*/" + SEQUENCE_STATE))
    if not boundaries and not list(path.glob("task_*/latest")):
        raise ConfigError(f"resume={str(path)!r}: neither a sequence boundary (a folder with {SEQUENCE_STATE}) nor "
                          "a sequence's checkpoints folder (boundary_*/ or task_*/latest)")
    return (_read_state(boundaries[-1]) if boundaries else None), path


def _read_state(file: Path) -> dict:
    """A boundary's ``sequence.pt``; one line naming it when it is not a state torch can read (damaged)."""
    try:
        return read_state_file(file, what="sequence state", weights_only=False, map_location=None)
    except ValueError as err:
        raise ConfigError(f"resume: {err}") from None


def mask_snapshot(parts) -> dict | None:
    """The task's mask as training left it (``None`` without one, or a ``gate="block"`` mask): its state and the
    state size it covers."""
    structure = parts.structure
    if structure is None or structure.mask.gate == "block":
        return None
    return {"mask": {k: v.detach().clone() for k, v in structure.mask.state_dict().items()},
            "state_dim": int(parts.state_dim)}


#: What an earlier task's mask on the final latent reports (``mask_on_final_latent``).
EARLIER_MASK_KEYS = ("factor_r2_masked", "kept_factors", "mask_f1", "mask_active_dims", "statistic_r2")


def earlier_masks(configs, order: list[int], results: list, snapshots: list, *, parts, probe_task) -> None:
    """Each earlier task's mask on the latent the last task left (:func:`~mist_torchrl.world_model.
    earlier_mask_state`: its own selection, the coordinates added since closed), probed on that task's env
    (``probe_task``): ``results[i]["mask_on_final_latent"]``. The final mask is restored afterwards."""
    mask = parts.structure.mask
    final = {k: v.detach().clone() for k, v in mask.state_dict().items()}
    for i, snapshot in enumerate(snapshots[:-1]):
        if snapshot is None:
            continue
        folder = Path(results[i]["run_dir"]) / "mask_on_final_latent"
        folder.mkdir(parents=True, exist_ok=True)
        try:
            mask.load_state_dict(earlier_mask_state(snapshot["mask"], state_dim=snapshot["state_dim"],
                                                    new_state_dim=parts.state_dim))
            report = probe_task(configs[order[i]][1], parts, folder)
        finally:
            mask.load_state_dict(final)
        if report:
            results[i]["mask_on_final_latent"] = {"latent_dims": int(parts.state_dim + parts.belief_dim),
                                                  **{k: report.get(k) for k in EARLIER_MASK_KEYS}}


def train_sequence(cfg: DictConfig, envs: contextlib.ExitStack, run_dir: Path, *, train_task, build_optimizer,
                   build_env, device, probe_task=None) -> dict:
    """Every task of ``sequence.tasks`` (module docstring); the result holds ``tasks`` (each task's result, in
    training order) and ``curriculum`` (each pick's candidates, scores, probabilities). ``probe_task``
    (``(task_cfg, parts, folder) -> structure report``): with the prior and a mask, each earlier task's mask is
    probed on the final latent at the end (:func:`earlier_masks`)."""
    configs = task_configs(cfg, run_dir)
    preflight(configs, build_env)
    s = cfg.sequence
    root = Path(cfg.checkpoint.dir) if cfg.checkpoint.dir else run_dir / "checkpoints"
    generator = torch.Generator().manual_seed(cfg.seed)
    results, order, picks, carried, in_task_root, pick = [], [], [], None, None, None
    errors, batches, snapshots, branch_point = [], None, [], None
    if cfg.resume is not None:
        state, in_task_root = _resume_point(cfg.resume)
        if state is not None:
            results, order, picks, pick = state["results"], state["order"], state["picks"], state["pick"]
            errors, snapshots, branch_point = state.get("errors", []), state.get("masks", []), state.get("branch")
            generator.set_state(state["generator"])
            set_rng_state(state["rng"])
            carried = _rebuild(state, configs[order[-1]][1], build_optimizer=build_optimizer, device=device)
        print(f"resumed the sequence after {len(order)} of {len(configs)} tasks")
    if pick is None:
        pick = pick_next(cfg, list(range(len(configs))), configs, trained=None, generator=generator,
                         build_env=build_env, device=device, seed=cfg.seed)
    while True:
        k = pick["chosen"]
        entry, task_cfg = configs[k]
        if in_task_root is not None and (in_task_root / f"task_{k}" / "latest").is_file():
            task_cfg = OmegaConf.merge(task_cfg, {"resume": str(in_task_root / f"task_{k}")})
        in_task_root = None
        start = None
        if s.prior and s.get("branch", False) and pick["how"] == "target":  # each target from the sources' agent
            if branch_point is None:  # the first target: the agent the last source left
                branch_point = _agent_state(*carried)
            carried = _rebuild(branch_point, task_cfg, build_optimizer=build_optimizer, device=device)
        if s.prior and carried is not None:
            start = carry_agent(*carried, grow=s.grow, carry=s.carry, seed=cfg.seed + len(order))
        picks.append({**pick, "chosen": entry, "stage": len(order)})
        handoff = {}
        task_dir = run_dir / "tasks" / f"{len(order)}-{Path(entry).stem.replace('/', '-')}"
        task_dir.mkdir(parents=True, exist_ok=True)
        with contextlib.ExitStack() as task_envs:  # the task's envs are closed before the next task's
            result = train_task(task_cfg, task_envs, task_dir, start=start, handoff=handoff)
        results.append({"name": entry, "position": k, "run_dir": str(task_dir), **result})
        order.append(k)
        snapshots.append(mask_snapshot(handoff["parts"]))
        if s.get("error_steps", 0):
            if batches is None:
                batches = error_batches(cfg, configs, parts=handoff["parts"], build_env=build_env, device=device)
            errors.append(error_entry(configs, batches, parts=handoff["parts"], stage=len(order) - 1,
                                      frames=sum(int(r.get("frames", 0)) for r in results)))
        write_sequence_result(cfg, run_dir, results, picks, errors, final=False)
        left = [i for i in range(len(configs)) if i not in order]
        if not left:
            if s.prior and probe_task is not None and handoff["parts"].structure is not None:
                earlier_masks(configs, order, results, snapshots, parts=handoff["parts"], probe_task=probe_task)
            break
        pick = pick_next(cfg, left, configs, trained=(handoff["parts"], handoff["replay_buffer"]),
                         generator=generator, build_env=build_env, device=device, seed=cfg.seed + 1000 * len(order))
        carried = (handoff["parts"], handoff["optimizer"])
        if cfg.checkpoint.every:
            save_boundary(root / f"boundary_{len(order):03d}", results=results, order=order, picks=picks, pick=pick,
                          generator=generator, parts=carried[0], optimizer=carried[1], errors=errors,
                          masks=snapshots, branch=branch_point)
    return write_sequence_result(cfg, run_dir, results, picks, errors)


def preflight(configs, build_env) -> None:
    """Build each task's env once (one env) before training: the tasks must share observation and action shapes."""
    shapes = []
    for entry, task_cfg in configs:
        with contextlib.closing(build_env(task_cfg, num_envs=1, seed=task_cfg.seed)) as env:
            obs = tuple(env.observation_spec[env.suite_info.obs_key].shape[1:])
            act = tuple(env.action_spec.shape[1:])
        shapes.append((entry, obs, act))
    first = shapes[0]
    for entry, obs, act in shapes[1:]:
        if (obs, act) != first[1:]:
            raise ConfigError(f"sequence.tasks: {entry!r} has observation {obs} and action {act}, {first[0]!r} has "
                              f"{first[1]} and {first[2]}: the tasks of a sequence share one agent")


def _agent_state(parts, optimizer) -> dict:
    """A copy of an agent that later training does not touch: its spec, weights and optimizer state."""
    return {"agent": parts.spec, "loss": {k: v.detach().clone() for k, v in parts.loss.state_dict().items()},
            "optimizer": copy.deepcopy(optimizer.state_dict())}


def _rebuild(state: dict, task_cfg: DictConfig, *, build_optimizer, device) -> tuple:
    """``(parts, optimizer)`` from :func:`_agent_state`'s (or a boundary's) ``agent`` / ``loss`` / ``optimizer``; the
    global random stream is left as it was (the weights drawn at build are overwritten)."""
    from mist_torchrl.agent import make_agent

    with torch.random.fork_rng(devices=[]):
        parts = make_agent(state["agent"], device=device)
    parts.loss.load_state_dict(state["loss"])
    optimizer = build_optimizer(task_cfg, parts)
    optimizer.load_state_dict(state["optimizer"])
    return parts, optimizer


def save_boundary(folder: Path, *, results, order, picks, pick, generator, parts, optimizer, errors=(),
                  masks=(), branch=None) -> None:
    """``<folder>/sequence.pt``, atomically: the results so far, the order, the picks and the next one, the
    curriculum's and the global random streams, the last trained agent (spec, weights, optimizer state), the
    world-model errors, each task's mask so far and (``sequence.branch``, once a target was entered) the agent the
    sources left."""
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / (SEQUENCE_STATE + ".tmp")
    torch.save({"results": results, "order": order, "picks": picks, "pick": pick, "generator": generator.get_state(),
                "rng": rng_state(), "agent": parts.spec, "loss": parts.loss.state_dict(),
                "optimizer": optimizer.state_dict(), "errors": list(errors), "masks": list(masks),
                "branch": branch}, tmp)
    tmp.replace(folder / SEQUENCE_STATE)


def write_sequence_result(cfg: DictConfig, run_dir: Path, results: list, picks: list, errors: list = (), *,
                          final: bool = True) -> dict:
    """The sequence's result (``<run_dir>/sequence.json`` after every task; ``eval.out`` once the last task is done,
    ``final``, so that a file there means a finished sequence, as it does for one task): the switches, ``tasks`` in
    training order, ``curriculum``, ``world_model_error`` (after each task, every task's; empty with
    ``sequence.error_steps=0``); and ``sequence.png`` (each task's eval curve, the world-model errors, and the
    curriculum's scores at each pick)."""
    from mist_torchrl.evaluation.transfer import plot_sequence

    result = {"sequence": OmegaConf.to_container(cfg.sequence, resolve=True), "seed": cfg.seed,
              "tasks": results, "curriculum": {"mode": cfg.sequence.curriculum, "picks": picks},
              "world_model_error": list(errors),
              "wall_time_s": round(sum(r.get("wall_time_s", 0.0) for r in results), 2)}
    if cfg.eval.out and final:
        write_json(cfg.eval.out, result)
    write_json(run_dir / "sequence.json", result)
    plot_sequence(run_dir / "sequence.png", result)
    return result
