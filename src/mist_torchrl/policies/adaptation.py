"""Keep training a world model on the data a downstream policy collects (the paper's "Adaptation" rows).

A policy that reads MIST states through :class:`~mist_torchrl.policies.mist_state.MistStateTransform` sees a
frozen world model by default. :class:`WorldModelAdapter` instead stores every collected batch in a
sequence replay buffer and takes world-model updates on it: DreamerV3's model loss (reconstruction,
reward, continuation, KL) and, for a MIST-WM agent, the structure terms (sufficiency, minimality)
that move the mask. The transform holds the same modules, so the policy reads the adapted MIST
states from the next step on. Dreamer's own actor and value are not trained (the downstream policy
replaces them).

Example (in a collector loop)::

    parts, _ = load_agent("checkpoints")
    env.append_transform(MistStateTransform(parts))
    adapter = WorldModelAdapter(parts, batch_size=16, seq_len=16, size=100_000)
    for data in collector:                      # [num_envs, time]
        adapter.extend(data)
        metrics = adapter.update(updates=8)     # after the first full sequences exist
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3Optimizer

from mist_torchrl.training import check_finite
from mist_torchrl.training.replay import replay_keys, sequence_replay_buffer

__all__ = ["WorldModelAdaptationLoss", "WorldModelAdapter"]


class WorldModelAdaptationLoss(LossModule):
    """The world-model part of a (MIST-)DreamerV3 objective: ``loss.model_loss`` plus, when ``loss`` has a
    ``structure_loss`` (:class:`~mist_torchrl.structure.loss.MistDreamerV3Loss`), the structure terms on the
    detached posterior, as the full loss computes them; no actor or value terms (no imagination).

    Args:
        loss: the agent's ``DreamerV3Loss`` / ``MistDreamerV3Loss`` (its modules are shared, not copied).
    """

    def __init__(self, loss):
        super().__init__()
        self.model_loss = loss.model_loss
        self.structure_loss = getattr(loss, "structure_loss", None)
        self._full = [loss]  # a list: not registered twice as a submodule
        self._replay_keys = replay_keys(loss)

    @property
    def in_keys(self):
        return self._replay_keys

    def forward(self, sample: TensorDictBase) -> TensorDictBase:
        model_losses, posterior = self.model_loss(sample)
        result = model_losses.apply(torch.squeeze)
        if self.structure_loss is not None:
            full = self._full[0]
            context = posterior.get("next").select(full.tensor_keys.state, full.tensor_keys.belief).detach()
            result.update(self.structure_loss(full.structure_inputs(sample, context)))
        return result


class WorldModelAdapter:
    """Sequence replay of collected data and world-model (+ structure) updates on it.

    Args:
        parts: the agent (:class:`~mist_torchrl.world_model.DreamerV3Parts`, e.g. from
            :func:`~mist_torchrl.agent.load_agent`); its world model and structure are trained in place.

    Keyword Args:
        batch_size, seq_len: sequences per update and steps per sequence.
        size: transitions the buffer keeps.
        model_lr: learning rate of the world model (encoder, RSSM, decoder, reward and continuation heads).
        structure_lr: learning rate of the structure (mask, masked reward head, MINE).
        agc: adaptive gradient clip of TorchRL's ``DreamerV3Optimizer``.
        device: where updates run (the agent's device).

    ``update`` uses a plain forward / backward / ``DreamerV3Optimizer`` step rather than TorchRL's
    ``DreamerV3OptimizationStepper``: the stepper drives a whole ``DreamerV3Loss`` (it writes the replay
    context the actor's imagination starts from); adaptation has no actor or value terms.
    """

    def __init__(self, parts, *, batch_size: int = 16, seq_len: int = 16, size: int = 100_000,
                 model_lr: float = 3e-4, structure_lr: float = 1e-3, agc: float = 0.3,
                 device: torch.device | str = "cpu"):
        for name, value in (("model_lr", model_lr), ("structure_lr", structure_lr), ("agc", agc)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        self.parts, self.batch_size, self.seq_len, self.device = parts, batch_size, seq_len, torch.device(device)
        self.loss = WorldModelAdaptationLoss(parts.loss)
        self.loss.requires_grad_(True)
        self.buffer = sequence_replay_buffer(size=size, batch_size=batch_size, seq_len=seq_len)
        groups = [{"params": list(self.loss.model_loss.parameters()), "lr": model_lr}]
        if self.loss.structure_loss is not None:
            groups.append({"params": list(parts.structure.parameters()), "lr": structure_lr})
        self.optimizer = DreamerV3Optimizer(groups, lr=model_lr, agc=agc, warmup_steps=0)
        self.updates = 0
        self.steps_stored = 0  # time steps written per env row

    def extend(self, data: TensorDictBase) -> None:
        """Store a collector batch ``[num_envs, time]`` (only the keys the world-model loss reads)."""
        if data.ndim != 2:
            raise ValueError(f"expected a collector batch [num_envs, time], got batch size {tuple(data.shape)}")
        self.buffer.extend(data.select(*self.loss.in_keys).to("cpu"))
        self.steps_stored += data.shape[-1]

    def ready(self) -> bool:
        """Whether every env row holds ``seq_len`` steps yet (the sampler needs a sequence that long)."""
        return self.steps_stored >= self.seq_len

    def update(self, updates: int) -> dict[str, float]:
        """``updates`` world-model steps; returns the last step's loss terms (empty before :meth:`ready`).

        Raises:
            NonFiniteLossError: a loss term is NaN or infinite (checked before the step).
        """
        if updates < 0:
            raise ValueError(f"updates must be >= 0, got {updates!r}")
        if not self.ready():
            return {}
        self.loss.train()
        terms = None
        for _ in range(updates):
            sample = self.buffer.sample().reshape(self.batch_size, self.seq_len).to(self.device)
            sample.update(self.parts.sample_template(self.batch_size, self.seq_len, self.device))
            terms = self.loss(sample)
            total = sum(v for k, v in terms.items() if isinstance(k, str) and k.startswith("loss_"))
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            check_finite(terms, update=self.updates + 1)
            self.optimizer.step()
            self.updates += 1
        self.loss.eval()
        if terms is None:
            return {}
        return {k: v.detach().float().mean().item() for k, v in terms.items()
                if isinstance(k, str) and k.startswith("loss_")}
