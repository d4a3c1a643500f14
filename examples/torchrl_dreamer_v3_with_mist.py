"""MIST-WM's structure loss dropped into a TorchRL DreamerV3 pipeline.

A TorchRL user with a DreamerV3 world model (``DreamerV3ModelLoss`` over an RSSM) adds four
things: the structure networks, their loss (reading the model loss's output), an optimizer group
for the structure's parameters, and the mask in front of the actor. The world model here is built
by :func:`mist_torchrl.world_model.make_dreamer_v3` from TorchRL's modules; any
``DreamerV3ModelLoss`` works the same way.

    python examples/torchrl_dreamer_v3_with_mist.py [--updates 200]
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3Optimizer

from mist_torchrl.envs import add_recurrent_primer, make_env
from mist_torchrl.structure import MASKED_BELIEF, MASKED_STATE, MistStructure, MistStructureLoss, masked_features_module
from mist_torchrl.world_model import make_dreamer_v3

SIZES = dict(hidden_dim=32, rnn_hidden_dim=32, num_categoricals=4, num_classes=4, obs_embed_dim=32, mlp_layers=1,
             num_blocks=4)


def main(updates: int = 200, batch: int = 8, seq_len: int = 16, seed: int = 0) -> dict:
    torch.manual_seed(seed)
    env = make_env("factored", task="default", num_envs=batch, seed=seed)
    obs_key = env.suite_info.obs_key
    parts = make_dreamer_v3(obs_key=obs_key, obs_shape=tuple(env.observation_spec[obs_key].shape[1:]),
                            action_spec=env.action_spec, **SIZES)
    model_loss = parts.loss.model_loss  # TorchRL's DreamerV3ModelLoss
    add_recurrent_primer(env, state_dim=parts.state_dim, belief_dim=parts.belief_dim)

    # 1. The structure: gated mask over [state, belief], masked reward head, MINE. Sizes: state_dim is
    #    num_categoricals * num_classes, belief_dim the RSSM's hidden size (a mismatch is named at the first call).
    structure = MistStructure(state_dim=parts.state_dim, belief_dim=parts.belief_dim,
                              action_dim=int(env.action_spec.shape[-1]), hidden_dim=32, mine_hidden=32)
    # 2. Its loss reads the model loss's output: the true reward where DreamerV3ModelLoss moves it, the
    #    posterior it returns (detached inside: the structure never trains the encoder or the RSSM).
    #    total_steps advances the MI and sparsity schedules by itself (or call set_progress each update).
    mist_loss = MistStructureLoss.from_model_loss(model_loss, structure, total_steps=updates, schedule_start=0.0)
    # 3. The structure's parameters are in no DreamerV3 loss: give the optimizer their group.
    optimizer = DreamerV3Optimizer([{"params": list(model_loss.parameters()), "lr": 3e-3},
                                    *mist_loss.param_groups(lr=3e-3)], warmup_steps=0)
    # 4. The actor reads the MIST states: this module writes mist_state / mist_belief from state / belief
    #    (register=True: the mask's weights are the actor's, so TorchRL's weight syncs carry them).
    mask_in_front = masked_features_module(structure)

    data = env.rollout(seq_len * 4, break_when_any_done=False)  # random actions, [batch, time]
    history = {"sufficiency": [], "model": []}
    for _ in range(updates):
        start = int(torch.randint(0, data.shape[1] - seq_len + 1, ()))
        sample = data[:, start:start + seq_len].clone()
        sample.update(parts.sample_template(batch, seq_len))
        model_terms, posterior = model_loss(sample)
        mist_terms = mist_loss(posterior)
        terms = [*model_terms.items(), *mist_terms.items()]
        total = sum(v for k, v in terms if isinstance(k, str) and k.startswith("loss_"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        history["sufficiency"].append(mist_terms["mist_sufficiency"].item())
        history["model"].append(sum(v.detach() for k, v in model_terms.items() if k.startswith("loss_")).item())

    latent = TensorDict({"state": posterior["next", "state"].detach(), "belief": posterior["next", "belief"].detach()},
                        posterior.batch_size)
    masked = mask_in_front(latent)
    return {
        "sufficiency_first": sum(history["sufficiency"][:10]) / 10,
        "sufficiency_last": sum(history["sufficiency"][-10:]) / 10,
        "model_first": sum(history["model"][:10]) / 10,
        "model_last": sum(history["model"][-10:]) / 10,
        "progress": float(mist_loss.progress),
        "open_fraction": float(mist_terms["mist_active_fraction"]),
        "mist_state_shape": tuple(masked[MASKED_STATE].shape),
        "mist_belief_shape": tuple(masked[MASKED_BELIEF].shape),
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for key, value in main(updates=args.updates, seed=args.seed).items():
        print(f"{key:>20}: {value}")
