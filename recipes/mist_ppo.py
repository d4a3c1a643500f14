"""PPO (TorchRL's ``ClipPPOLoss`` and ``GAE``) on the MIST states of a trained MIST-WM world model.

    python recipes/mist_dreamer.py checkpoint.every=40000            # 1. a world model (its checkpoints)
    python recipes/mist_ppo.py policy.world_model=runs/<date>/<time>/checkpoints   # 2. PPO on its MIST states
    python recipes/mist_ppo.py policy.world_model=... policy.input=latent          # ... on the whole latent
    python recipes/mist_ppo.py policy.input=observation                            # ... on raw observations
    python recipes/mist_ppo.py preset=debug policy.input=observation               # seconds

The paper trains its reported DMC and Kitchen policies this way ("all methods use PPO"), with
the hyperparameters of its PPO table as this recipe's defaults. The loop: a TorchRL
``Collector`` runs the actor in the batched env, where :class:`~mist_torchrl.mist_state.MistStateTransform`
filters the frozen world model online and writes the MIST states; ``VecNorm`` normalises the
policy input and the reward; each batch gets GAE advantages and ``ppo.epochs`` passes of
``ClipPPOLoss`` in minibatches. Evaluation runs the deterministic actor on fixed episodes next to
a random and (factored env) an oracle policy, as ``mist_dreamer.py`` does, and writes the same
result JSON.
"""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from mist_dreamer_utils import (
    CONFIG_DIR,
    ConfigError,
    build_env,
    build_logger,
    check_writable_file,
    need,
    number,
    positive_int,
    resolve_device,
    run_cli,
    validate_env,
)
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import RenameTransform, VecNorm
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from mist_torchrl import keys
from mist_torchrl.agent import load_agent
from mist_torchrl.checkpoint import resolve_checkpoint
from mist_torchrl.evaluation import OraclePolicy, average_return, evaluate_episodes
from mist_torchrl.mist_state import MIST_OBS, MistStateTransform
from mist_torchrl.report import plot_curve
from mist_torchrl.training import closing_env, seed_everything, write_json

PPO_CONFIG_DIR = CONFIG_DIR / "ppo"
INPUTS = ("mist", "latent", "observation")
POLICY_OBS = "policy_obs"  # the (normalised) input of the actor and the critic
EVAL_SEED_OFFSET = 10_000


def validate_ppo_config(cfg: DictConfig) -> None:
    """Check every value the PPO recipe reads; raise :class:`ConfigError` on the first bad one."""
    validate_env(cfg)
    p = cfg.policy
    need(p.input in INPUTS, "policy.input", p.input, f"valid choices: {', '.join(INPUTS)}")
    if p.input != "observation":
        if p.world_model is None:
            raise ConfigError(f"policy.input={p.input} reads a trained world model: set policy.world_model=<a "
                              "checkpoint folder of mist_dreamer.py (checkpoint.every=...)>, or use "
                              "policy.input=observation")
        try:
            resolve_checkpoint(str(p.world_model))
        except FileNotFoundError as err:
            raise ConfigError(f"policy.world_model: {err}") from None
    pixels = cfg.env.get("from_pixels") or (cfg.env.name == "factored" and cfg.env.spec is None
                                             and cfg.env.task == "pixels")
    if p.input == "observation" and pixels:
        raise ConfigError("policy.input=observation reads the observation with an MLP; pixel observations need "
                          "policy.input=mist or latent (a world model encodes them)")
    for key in ("policy.sample_latent", "policy.normalize_observation", "policy.normalize_reward",
                "ppo.normalize_advantage", "logger.progress"):
        value = OmegaConf.select(cfg, key)
        need(isinstance(value, bool), key, value, "valid choices: true, false")
    for key in ("policy.num_cells", "policy.depth", "collector.total_frames", "collector.num_envs",
                "collector.frames_per_batch", "ppo.epochs", "ppo.minibatch_size", "eval.episodes"):
        positive_int(cfg, key)
    positive_int(cfg, "eval.every", minimum=0)
    c = cfg.collector
    need(c.frames_per_batch % c.num_envs == 0, "collector.frames_per_batch", c.frames_per_batch,
         f"must be a multiple of collector.num_envs={c.num_envs}")
    need(cfg.ppo.minibatch_size <= c.frames_per_batch, "ppo.minibatch_size", cfg.ppo.minibatch_size,
         f"must be at most collector.frames_per_batch={c.frames_per_batch}")
    number(cfg, "policy.reward_clip", 0.0, open_low=True)
    number(cfg, "ppo.clip_epsilon", 0.0, 1.0, open_low=True)
    for key in ("ppo.entropy_coef", "ppo.critic_coef"):
        number(cfg, key, 0.0)
    number(cfg, "ppo.gamma", 0.0, 1.0, open_low=True)
    number(cfg, "ppo.gae_lambda", 0.0, 1.0)
    number(cfg, "ppo.lr", 0.0, 1.0, open_low=True)
    number(cfg, "ppo.adam_eps", 0.0, 1.0, open_low=True)
    number(cfg, "ppo.max_grad_norm", 0.0, open_low=True)
    backends = ("wandb", "tensorboard", "csv", "none")
    need(cfg.logger.backend in backends, "logger.backend", cfg.logger.backend, f"valid choices: {', '.join(backends)}")
    if cfg.eval.out is not None:
        check_writable_file(str(cfg.eval.out))


@hydra.main(version_base="1.3", config_path="config/ppo", config_name="config")
def main(cfg: DictConfig) -> None:
    try:
        validate_ppo_config(cfg)
        train(cfg)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


def policy_env(cfg: DictConfig, *, num_envs: int, seed: int, parts, normalize: bool):
    """The suite's env with the MIST-state transform (``policy.input=mist|latent``); the policy input is
    written at :data:`POLICY_OBS`, through a running ``VecNorm`` when ``normalize``.

    Returns ``(env, source key of the policy input, the VecNorm or None)``.
    """
    env = build_env(cfg, num_envs=num_envs, seed=seed)
    source = env.suite_info.obs_key
    if parts is not None:
        env.append_transform(MistStateTransform(parts, features=cfg.policy.input, sample=cfg.policy.sample_latent))
        source = MIST_OBS
    norm = None
    if normalize:
        norm = VecNorm(in_keys=[source], out_keys=[POLICY_OBS], new_api=True, decay=0.9999)
        env.append_transform(norm)
    else:
        env.append_transform(RenameTransform([source], [POLICY_OBS], create_copy=True))
    return env, source, norm


class FrozenNormPolicy(TensorDictModuleBase):
    """``policy`` reading its input through the training env's ``VecNorm`` statistics of now, frozen
    (an ``ObservationNorm``), from an env that writes the raw input."""

    def __init__(self, norm: VecNorm, policy):
        super().__init__()
        self.norm, self.policy = norm.to_observation_norm(), policy
        self.in_keys, self.out_keys = list(self.norm.in_keys), list(policy.out_keys)

    def forward(self, tensordict):
        return self.policy(self.norm(tensordict))


def build_actor_critic(cfg: DictConfig, env, device: torch.device):
    in_dim = int(env.observation_spec[POLICY_OBS].shape[-1])
    action_spec = env.action_spec
    action_dim = int(action_spec.shape[-1])
    low, high = (b.reshape(-1, action_dim)[0].to(device) for b in (action_spec.space.low, action_spec.space.high))
    p = cfg.policy
    mlp = {"num_cells": [p.num_cells] * p.depth, "activation_class": nn.ReLU, "device": device}
    actor = ProbabilisticActor(
        TensorDictModule(nn.Sequential(MLP(in_features=in_dim, out_features=2 * action_dim, **mlp),
                                       NormalParamExtractor()), in_keys=[POLICY_OBS], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec.to(device),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,
    )
    critic = ValueOperator(MLP(in_features=in_dim, out_features=1, **mlp), in_keys=[POLICY_OBS])
    return actor, critic


def train(cfg: DictConfig, run_dir: Path | None = None) -> dict:
    """One PPO run; every env it builds is closed on the way out."""
    run_dir = Path(run_dir) if run_dir is not None else Path(HydraConfig.get().runtime.output_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as envs:
        return _train(cfg, envs, run_dir)


def _train(cfg: DictConfig, envs: contextlib.ExitStack, run_dir: Path) -> dict:
    start = time.perf_counter()
    device = resolve_device(cfg)
    seed_everything(cfg.seed)
    parts = None
    if cfg.policy.input != "observation":
        parts, _ = load_agent(cfg.policy.world_model, device=device)
        parts.loss.requires_grad_(False)  # frozen: PPO trains the actor and the critic only
    c, p, o = cfg.collector, cfg.policy, cfg.ppo
    eval_seed = cfg.seed + EVAL_SEED_OFFSET

    train_env, _, obs_norm = policy_env(cfg, num_envs=c.num_envs, seed=cfg.seed, parts=parts,
                                             normalize=p.normalize_observation)
    envs.enter_context(closing_env(train_env))
    if p.normalize_reward:
        train_env.append_transform(VecNorm(in_keys=[keys.REWARD], out_keys=["reward_norm"], new_api=True,
                                           decay=0.9999))
    # The eval env writes the raw input: the actor reads it through a frozen copy of the training statistics.
    eval_env, _, _ = policy_env(cfg, num_envs=cfg.eval.episodes, seed=eval_seed, parts=parts, normalize=False)
    envs.enter_context(closing_env(eval_env))
    info = train_env.suite_info
    episode_length = info.episode_length

    actor, critic = build_actor_critic(cfg, train_env, device)
    with torch.no_grad():  # check the input once
        probe_td = train_env.fake_tensordict().to(device)
        actor(probe_td)
        critic(probe_td)
    advantage = GAE(gamma=o.gamma, lmbda=o.gae_lambda, value_network=critic, average_gae=False)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=o.clip_epsilon, entropy_coeff=o.entropy_coef,
                       critic_coeff=o.critic_coef, normalize_advantage=o.normalize_advantage, loss_critic_type="l2")
    if p.normalize_reward:
        advantage.set_keys(reward="reward_norm")
        loss.set_keys(reward="reward_norm")
    optimizer = torch.optim.Adam(loss.parameters(), lr=o.lr, eps=o.adam_eps)
    buffer = ReplayBuffer(storage=LazyTensorStorage(c.frames_per_batch, device=device),
                          sampler=SamplerWithoutReplacement(), batch_size=o.minibatch_size)
    logger = build_logger(cfg, run_dir)

    def evaluate(policy) -> dict:
        if policy is not None and obs_norm is not None:  # the statistics the actor trains on, frozen
            policy = FrozenNormPolicy(obs_norm, policy)
        return evaluate_episodes(eval_env, policy, max_steps=episode_length, seed=eval_seed)

    random_eval = evaluate(None)
    oracle = (average_return(eval_env, OraclePolicy(eval_env.base_env), max_steps=episode_length, seed=eval_seed)
              if info.suite == "factored" else None)
    history = {"frames": [], "eval_return": [], "eval_success_rate": []}
    frames, updates = 0, 0
    eval_every = cfg.eval.every or c.total_frames
    next_eval = eval_every
    collector = Collector(train_env, actor, frames_per_batch=c.frames_per_batch, total_frames=c.total_frames,
                          policy_device=device, env_device="cpu", storing_device=device)
    pbar = tqdm(total=c.total_frames, unit="frame", disable=not cfg.logger.progress, dynamic_ncols=True)
    metrics = {}

    def record(result):
        history["frames"].append(frames)
        history["eval_return"].append(result["return"])
        history["eval_success_rate"].append(result["success_rate"])
        if logger is not None:
            logger.log_scalar("eval/return", result["return"], step=frames)

    try:
        for data in collector:
            frames += data.numel()
            if p.normalize_reward:
                data["next", "reward_norm"] = data["next", "reward_norm"].clamp(-p.reward_clip, p.reward_clip)
            for _ in range(o.epochs):
                with torch.no_grad():
                    advantage(data)
                buffer.extend(data.reshape(-1))
                for _ in range(c.frames_per_batch // o.minibatch_size):
                    batch = buffer.sample()
                    terms = loss(batch)
                    total = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
                    total.backward()
                    torch.nn.utils.clip_grad_norm_(loss.parameters(), o.max_grad_norm)
                    optimizer.step()
                    optimizer.zero_grad(set_to_none=True)
                    updates += 1
            collector.update_policy_weights_()
            metrics = {k: v.item() for k, v in terms.items() if k.startswith("loss_") or k == "entropy"}
            if logger is not None:
                logger.log_scalar("train/reward", data["next", keys.REWARD].mean().item(), step=frames)
                for k, v in metrics.items():
                    logger.log_scalar(f"train/{k}", v, step=frames)
            if frames >= next_eval or frames >= c.total_frames:
                record(evaluate(actor))
                next_eval += eval_every
            pbar.set_postfix({"upd": updates, "reward": f"{data['next', keys.REWARD].mean().item():.3f}",
                              **({"eval": f"{history['eval_return'][-1]:.1f}"} if history["eval_return"] else {})},
                             refresh=False)
            pbar.update(data.numel())
    finally:
        collector.shutdown()
        pbar.close()
    if not history["frames"] or history["frames"][-1] != frames:
        record(evaluate(actor))
    wall = time.perf_counter() - start

    eval_return, random_return = history["eval_return"][-1], random_eval["return"]
    span = oracle - random_return if oracle is not None else None
    result = {
        "recipe": "mist_ppo",
        "env": cfg.env.name,
        "task": cfg.env.task if cfg.env.get("spec") is None else str(cfg.env.spec),
        "seed": cfg.seed,
        "policy_input": p.input,
        "world_model": str(resolve_checkpoint(str(p.world_model))) if parts is not None else None,
        "frames": frames,
        "updates": updates,
        "eval_return": eval_return,
        "random_return": random_return,
        "oracle_return": oracle,
        "normalized_return": (eval_return - random_return) / span if span else None,
        "oracle_note": None if oracle is not None else f"no oracle policy for suite {info.suite!r}",
        "success_rate": history["eval_success_rate"][-1],
        "random_success_rate": random_eval["success_rate"],
        "wall_time_s": round(wall, 2),
        "final_losses": metrics,
        "eval_curve": {"frames": history["frames"], "eval_return": history["eval_return"]},
    }
    plot_curve(run_dir / "eval_return.png", history, {"random": random_return, "oracle": oracle},
               label=f"PPO on {p.input}")
    if cfg.eval.out:
        write_json(cfg.eval.out, result)

    def fmt(value) -> str:
        return f"{value:9.2f}" if value is not None else "      n/a"

    print(
        f"\nPPO on {p.input}  {cfg.env.name}/{result['task']}  seed {cfg.seed}  {frames} frames  {updates} updates  "
        f"{wall:.0f} s\n"
        f"  eval return    {fmt(eval_return)}\n"
        f"  random policy  {fmt(random_return)}\n"
        f"  oracle policy  {fmt(oracle)}\n"
        f"  normalized     {fmt(result['normalized_return'])}   (0 = random, 1 = oracle)\n"
        + (f"  success rate   {fmt(result['success_rate'])}\n" if result["success_rate"] is not None else "")
        + f"  run folder     {run_dir}"
    )
    return result


if __name__ == "__main__":
    run_cli(sys.argv[1:], config_dir=PPO_CONFIG_DIR, validate=validate_ppo_config)
    main()
