"""One policy run on a world model's MIST states (or its whole latent, or the raw observation): the training and
evaluation envs with the MIST-state transform and the input normalisation, the random and oracle references, the
evaluation curve, optional world-model adaptation, and the result. PPO and SAC share it."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path

from torchrl.envs import RenameTransform, VecNorm

from mist_torchrl import keys
from mist_torchrl.evaluation.episodes import OraclePolicy, average_return, evaluate_episodes
from mist_torchrl.evaluation.report import plot_curve
from mist_torchrl.evaluation.results import format_summary, normalized_return, write_json
from mist_torchrl.policies.adaptation import WorldModelAdapter
from mist_torchrl.policies.mist_state import MistStateTransform
from mist_torchrl.policies.networks import FrozenNormPolicy
from mist_torchrl.training.stepper import closing_env

__all__ = ["INPUTS", "PolicyRun", "policy_env"]

#: What a policy reads: the MIST states, the whole latent (both of a frozen world model), or the raw observation.
INPUTS = ("mist", "latent", "observation")


def policy_env(env, *, parts, features: str, sample: bool, normalize: bool):
    """``env`` with the MIST-state transform of ``parts`` (``features``: ``mist`` or ``latent``; ``parts=None``: the
    observation) and the policy input written at ``keys.POLICY_OBS``, through a running ``VecNorm`` when
    ``normalize``. Returns ``(env, the VecNorm or None)``."""
    if features not in INPUTS:
        raise ValueError(f"features={features!r}; valid: {', '.join(INPUTS)}")
    source = env.suite_info.obs_key
    if parts is not None:
        env.append_transform(MistStateTransform(parts, features=features, sample=sample))
        source = keys.MIST_OBS
    norm = None
    if normalize:
        # One set of statistics over all envs (reduce_batch_dims): the eval env, of another size, reads them too.
        norm = VecNorm(in_keys=[source], out_keys=[keys.POLICY_OBS], new_api=True, decay=0.9999,
                       reduce_batch_dims=True)
        env.append_transform(norm)
    else:
        env.append_transform(RenameTransform([source], [keys.POLICY_OBS], create_copy=True))
    return env, norm


class PolicyRun:
    """The envs, references and evaluation of one policy run (training env, eval env, random / oracle).

    ``evaluate(actor)`` runs the deterministic actor on the fixed evaluation episodes (reading its input through the
    training env's normalisation, frozen) and records the curve.

    Keyword Args:
        make_env: ``make_env(num_envs, seed)`` builds the suite's env (e.g. an :class:`~mist_torchrl.envs.EnvFactory`).
        envs: every env built is entered into it (closed with it).
        parts: the frozen world model (``None`` for ``features="observation"``).
        features, sample_latent, normalize: the policy input (:func:`policy_env`).
        num_envs, eval_episodes, seed, eval_seed: training envs, evaluation episodes and their seeds.
        total_frames, eval_every: the run's env steps and the evaluation interval (0: at the end only).
        adapt: :class:`~mist_torchrl.policies.WorldModelAdapter` keyword arguments (``batch_size``, ``seq_len``,
            ``size``, ``model_lr``, ``structure_lr``) plus ``updates_per_batch``; ``None``: the world model stays frozen.
    """

    def __init__(self, *, make_env: Callable, envs: contextlib.ExitStack, parts, features: str, sample_latent: bool,
                 normalize: bool, num_envs: int, eval_episodes: int, seed: int, eval_seed: int, total_frames: int,
                 eval_every: int, adapt: dict | None = None):
        self.adapter, self.adapt_updates_per_batch = None, 0
        if adapt is not None:
            adapt = dict(adapt)
            self.adapt_updates_per_batch = adapt.pop("updates_per_batch")
            self.adapter = WorldModelAdapter(parts, **adapt, device=next(parts.loss.parameters()).device)
        self.eval_seed, self.total_frames = eval_seed, total_frames
        self.train_env, self.obs_norm = policy_env(make_env(num_envs=num_envs, seed=seed), parts=parts,
                                                   features=features, sample=sample_latent, normalize=normalize)
        envs.enter_context(closing_env(self.train_env))
        self.eval_env, _ = policy_env(make_env(num_envs=eval_episodes, seed=eval_seed), parts=parts,
                                      features=features, sample=sample_latent, normalize=False)
        envs.enter_context(closing_env(self.eval_env))
        self.info = self.train_env.suite_info
        if adapt is not None and adapt["seq_len"] > self.info.episode_length:  # sequences stay within an episode
            raise ValueError(f"seq_len={adapt['seq_len']} (adapt) is longer than an episode of {self.info.suite}/"
                             f"{self.info.task} ({self.info.episode_length} steps); valid: 1..{self.info.episode_length}")
        self.in_dim = int(self.train_env.observation_spec[keys.POLICY_OBS].shape[-1])
        self.random = self._run(None)
        self.oracle = (average_return(self.eval_env, OraclePolicy(self.eval_env.base_env),
                                      max_steps=self.info.episode_length, seed=self.eval_seed)
                       if self.info.suite == "factored" else None)
        self.history = {"frames": [], "eval_return": [], "eval_success_rate": []}
        self.eval_every = eval_every or total_frames
        self.next_eval = self.eval_every

    def adapt(self, data) -> dict:
        """With adaptation: store the collected batch and take the world-model updates it pays for; returns their last
        loss terms (prefixed ``adapt_``), ``{}`` otherwise."""
        if self.adapter is None:
            return {}
        self.adapter.extend(data)
        terms = self.adapter.update(self.adapt_updates_per_batch)
        return {f"adapt_{k}": v for k, v in terms.items()}

    def _run(self, policy) -> dict:
        return evaluate_episodes(self.eval_env, policy, max_steps=self.info.episode_length, seed=self.eval_seed)

    def evaluate(self, actor, frames: int, logger=None) -> dict:
        policy = FrozenNormPolicy(self.obs_norm, actor) if self.obs_norm is not None else actor
        result = self._run(policy)
        self.history["frames"].append(frames)
        self.history["eval_return"].append(result["return"])
        self.history["eval_success_rate"].append(result["success_rate"])
        if logger is not None:
            logger.log_scalar("eval/return", result["return"], step=frames)
            if result["success_rate"] is not None:
                logger.log_scalar("eval/success_rate", result["success_rate"], step=frames)
        return result

    def after_batch(self, data, *, frames: int, updates: int, metrics: dict, actor, logger, pbar) -> None:
        """Log the batch's reward and the latest loss terms, evaluate when due, move the progress bar."""
        reward = data["next", keys.REWARD].mean().item()
        if logger is not None:
            logger.log_scalar("train/reward", reward, step=frames)
            for k, v in metrics.items():
                logger.log_scalar(f"train/{k}", v, step=frames)
        if frames >= self.next_eval or frames >= self.total_frames:
            self.evaluate(actor, frames, logger)
            self.next_eval += self.eval_every
        history = self.history["eval_return"]
        pbar.set_postfix({"upd": updates, "reward": f"{reward:.3f}",
                          **({"eval": f"{history[-1]:.1f}"} if history else {})}, refresh=False)
        pbar.update(data.numel())

    def final_eval(self, actor, frames: int, logger=None) -> None:
        """Evaluate at ``frames`` unless the last batch already did."""
        if not self.history["frames"] or self.history["frames"][-1] != frames:
            self.evaluate(actor, frames, logger)

    def finish(self, *, header: dict, label: str, run_dir: Path, out: str | None, frames: int, updates: int,
               wall: float, metrics: dict) -> dict:
        """Write the result JSON (``out``, unless ``None``) and the curve, print the summary; return the result.
        ``header``: the result's first keys (recipe, env, task, seed, input, world model); ``label`` names the
        policy in the plot and the summary."""
        eval_return, random_return, oracle = self.history["eval_return"][-1], self.random["return"], self.oracle
        result = {
            **header,
            "adapted_world_model": self.adapter is not None,
            "adapt_updates": self.adapter.updates if self.adapter is not None else 0,
            "frames": frames,
            "updates": updates,
            "eval_return": eval_return,
            "random_return": random_return,
            "oracle_return": oracle,
            "normalized_return": normalized_return(eval_return, random_return, oracle),
            "oracle_note": None if oracle is not None else f"no oracle policy for suite {self.info.suite!r}",
            "success_rate": self.history["eval_success_rate"][-1],
            "random_success_rate": self.random["success_rate"],
            "wall_time_s": round(wall, 2),
            "final_losses": metrics,
            "eval_curve": {"frames": self.history["frames"], "eval_return": self.history["eval_return"],
                           "success_rate": self.history["eval_success_rate"]},
        }
        plot_curve(run_dir / "eval_return.png", self.history, {"random": random_return, "oracle": oracle}, label=label)
        if out:
            write_json(out, result)
        title = (f"{label}  {header.get('env')}/{header.get('task')}  seed {header.get('seed')}  {frames} frames  "
                 f"{updates} updates  {wall:.0f} s")
        print(format_summary(title, result, extra=f"  run folder     {run_dir}"))
        return result
