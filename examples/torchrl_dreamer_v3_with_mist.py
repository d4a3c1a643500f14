"""MIST-WM's structure loss dropped into the update loop of TorchRL's DreamerV3 script.

The loop is the one of TorchRL's ``sota-implementations/dreamer_v3/dreamer_v3.py``: a world-model
update (``DreamerV3ModelLoss``), then the actor and the value in imagination from the posterior
(``DreamerV3ActorLoss``, ``DreamerV3ValueLoss``), each with its Adam optimizer under a ``LinearLR``
warm-up. A TorchRL user adds four things, marked 1-4 below: the structure networks, their loss on the
model loss's output, an optimizer of their own for the structure's parameter groups (outside the
warm-up), and the mask in front of the actor and the value, which then read ``mist_state`` /
``mist_belief``. The world model is built by :func:`mist_torchrl.world_model.make_dreamer_v3` from
TorchRL's modules; any ``DreamerV3ModelLoss`` works the same way. Wired so, none of the drop-in checks
(:mod:`mist_torchrl.structure.dropin`) speaks.

    python examples/torchrl_dreamer_v3_with_mist.py [--updates 200]
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictSequential,
)
from torchrl.modules import DreamerV3MLP, SymExpTwoHot
from torchrl.modules.distributions.continuous import TanhNormal
from torchrl.objectives import DreamerV3ActorLoss, DreamerV3ValueLoss
from torchrl.objectives.utils import SoftUpdate, ValueEstimators

from mist_torchrl.envs import add_recurrent_primer, make_env
from mist_torchrl.structure import MASKED_BELIEF, MASKED_STATE, MistStructure, MistStructureLoss, masked_features_module
from mist_torchrl.world_model import make_dreamer_v3

SIZES = dict(hidden_dim=32, rnn_hidden_dim=32, num_categoricals=4, num_classes=4, obs_embed_dim=32, mlp_layers=1,
             num_blocks=4)
VALUE_BINS = 255


class _Actor(torch.nn.Module):
    """TorchRL's script's actor head: ``(state, belief) -> (loc, scale)``; here it reads the masked pair."""

    def __init__(self, in_features: int, action_dim: int):
        super().__init__()
        self.backbone = DreamerV3MLP(in_features, 2 * action_dim, depth=1, num_cells=32, outscale=0.01)
        self.action_dim = action_dim

    def forward(self, state: torch.Tensor, belief: torch.Tensor):
        mean, std = self.backbone(state, belief).split(self.action_dim, -1)
        return mean, 0.9 * torch.sigmoid(std + 2) + 0.1


def main(updates: int = 200, batch: int = 8, seq_len: int = 16, seed: int = 0, warmup_steps: int = 1000) -> dict:
    torch.manual_seed(seed)
    env = make_env("factored", task="default", num_envs=batch, seed=seed)
    obs_key = env.suite_info.obs_key
    parts = make_dreamer_v3(obs_key=obs_key, obs_shape=tuple(env.observation_spec[obs_key].shape[1:]),
                            action_spec=env.action_spec, **SIZES)
    model_loss = parts.loss.model_loss  # TorchRL's DreamerV3ModelLoss
    add_recurrent_primer(env, state_dim=parts.state_dim, belief_dim=parts.belief_dim)
    state_dim, belief_dim, action_dim = parts.state_dim, parts.belief_dim, int(env.action_spec.shape[-1])

    # 1. The structure: gated mask over [state, belief], masked reward head, MINE. state_dim is
    #    num_categoricals * num_classes, belief_dim the RSSM's hidden size (a mismatch is named at the first call).
    structure = MistStructure(state_dim=state_dim, belief_dim=belief_dim, action_dim=action_dim, hidden_dim=32,
                              mine_hidden=32)
    # 2. Its loss reads the model loss's output: the true reward where DreamerV3ModelLoss moves it (it follows
    #    model_loss.set_keys(true_reward=...)), the posterior it returns (detached inside). total_steps counts
    #    optimizer updates of the structure, not frames, and moves the MI and sparsity schedules by itself.
    mist_loss = MistStructureLoss.from_model_loss(model_loss, structure, total_steps=updates, schedule_start=0.0)

    # 4. The mask in front of the actor and the value; both read mist_state / mist_belief. The actor registers
    #    the mask (TorchRL's weight syncs carry it), the value reads it by reference (its slow copy holds none).
    actor = ProbabilisticTensorDictSequential(
        masked_features_module(structure),
        TensorDictModule(_Actor(state_dim + belief_dim, action_dim), in_keys=[MASKED_STATE, MASKED_BELIEF],
                         out_keys=["loc", "scale"]),
        ProbabilisticTensorDictModule(in_keys=["loc", "scale"], out_keys=["action"], distribution_class=TanhNormal,
                                      default_interaction_type=InteractionType.RANDOM, return_log_prob=True,
                                      log_prob_key="action_log_prob"),
    )
    value = TensorDictSequential(
        masked_features_module(structure, register=False),
        TensorDictModule(DreamerV3MLP(state_dim + belief_dim, VALUE_BINS, depth=1, num_cells=32, outscale=0.0),
                         in_keys=[MASKED_STATE, MASKED_BELIEF], out_keys=["state_value_logits"]),
        TensorDictModule(SymExpTwoHot(VALUE_BINS), in_keys=["state_value_logits"], out_keys=["state_value"]),
    )
    with torch.no_grad():  # the script's dummy forwards
        dummy = TensorDict({"state": torch.randn(1, 2, state_dim), "belief": torch.randn(1, 2, belief_dim)}, [1])
        actor(dummy.clone())
        value(dummy.clone())
    actor_loss = DreamerV3ActorLoss(actor, value, parts.imagination_env, imagination_horizon=5)
    actor_loss.make_value_estimator(ValueEstimators.TDLambda, gamma=0.99, lmbda=0.95)
    value_loss = DreamerV3ValueLoss(value, value_loss="two_hot", num_value_bins=VALUE_BINS, actor_loss=actor_loss,
                                    slow_critic_regularization=1.0)
    value_target = SoftUpdate(value_loss, tau=0.02)

    opt_model = torch.optim.Adam(model_loss.parameters(), lr=3e-3)
    opt_actor = torch.optim.Adam(actor.parameters(), lr=3e-4)
    opt_value = torch.optim.Adam(value_loss.parameters(), lr=3e-4)
    schedulers = [torch.optim.lr_scheduler.LinearLR(opt, start_factor=1 / warmup_steps, total_iters=warmup_steps)
                  for opt in (opt_model, opt_actor, opt_value)]
    # 3. The structure's parameters are in no DreamerV3 loss: their groups get an optimizer of their own, which
    #    no warm-up scheduler steps (under the script's 1,000-update warm-up they would barely move).
    opt_mist = torch.optim.Adam(mist_loss.param_groups(lr=3e-3))

    data = env.rollout(seq_len * 4, break_when_any_done=False)  # random actions, [batch, time]
    history = {"sufficiency": [], "model": []}
    for _ in range(updates):
        start = int(torch.randint(0, data.shape[1] - seq_len + 1, ()))
        sample = data[:, start:start + seq_len].clone()
        sample.update(parts.sample_template(batch, seq_len))
        model_terms, posterior = model_loss(sample)
        mist_terms = mist_loss(posterior)
        total = sum(v for k, v in [*model_terms.items(), *mist_terms.items()] if k.startswith("loss_"))
        opt_model.zero_grad(set_to_none=True)
        opt_mist.zero_grad(set_to_none=True)
        total.backward()
        opt_model.step()
        opt_mist.step()
        schedulers[0].step()

        latent = TensorDict({"state": posterior["next", "state"].detach().reshape(-1, state_dim),
                             "belief": posterior["next", "belief"].detach().reshape(-1, belief_dim)},
                            [batch * seq_len])
        actor_terms, imagined = actor_loss(latent)
        opt_actor.zero_grad(set_to_none=True)
        actor_terms["loss_actor"].backward()
        opt_actor.step()
        schedulers[1].step()
        value_terms, _ = value_loss(imagined.detach())
        opt_value.zero_grad(set_to_none=True)
        value_terms["loss_value"].backward()
        opt_value.step()
        schedulers[2].step()
        value_target.step()

        history["sufficiency"].append(mist_terms["mist_sufficiency"].item())
        history["model"].append(sum(v.detach() for k, v in model_terms.items() if k.startswith("loss_")).item())

    masked = actor[0](latent.reshape(batch, seq_len).clone())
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
