"""MIST structure objectives: sufficiency (Eq. 2) and minimality (Eq. 3) over a gated mask.

Paper symbols -> code:

============================  ===========================================================
``m (.) s_t``                 :class:`~mist_torchrl.structure.mask.GatedMask` on ``[state, belief]``
``log p(r_t | m (.) s_t, a_t)``  masked reward head (two-hot, as DreamerV3's reward head)
``MI(m (.) s_{1:T}, g)``        :class:`~mist_torchrl.structure.mine.MINE`; ``g`` = task
                              descriptor, or the reward when the task has none (paper's fallback)
``lambda_M ||m||_1``           relaxed gate L1, as a fraction of the masked coordinates
``alpha_MI(t)``               cosine schedule from ``schedule_start`` to ``schedule_end`` of training
============================  ===========================================================

Gradient flow (paper Table "gradient flow"): the structure losses read the
posterior *detached* from the encoder and RSSM, and train only the mask, the
masked reward head and MINE. MINE's statistics network maximises the DV bound
at full weight from the first update (a max over ``T`` that points the same way
as the mask's maximisation of MI, so one backward suffices), while the mask gets
the MI gradient of the same pass scaled by ``alpha_MI(t)`` (a gradient scale on
the masked latent).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import DreamerV3Loss, LossModule, symlog

from mist_torchrl import keys
from mist_torchrl.structure.dropin import DropInWarning, OptimizerWatch
from mist_torchrl.structure.networks import MistStructure

__all__ = ["MistDreamerV3Loss", "MistStructureLoss", "cosine_schedule"]


def cosine_schedule(progress: float | torch.Tensor, start: float, end: float, *, delay: float = 0.0,
                    until: float = 1.0) -> float | torch.Tensor:
    """Paper Eq. (mi-schedule): cosine from ``start`` to ``end`` over ``progress in [0, 1]``,
    held at ``start`` for the first ``delay`` of training and at ``end`` after ``until``. A float ``progress``
    gives a float; a tensor gives a tensor of its dtype, computed without reading it on the host."""
    if isinstance(progress, torch.Tensor):
        if delay >= until:
            return torch.where(progress < delay, torch.full_like(progress, start), torch.full_like(progress, end))
        t = ((progress - delay) / (until - delay)).clamp(0.0, 1.0)
        cos = torch.cos(math.pi * t)
    else:
        if delay >= until:
            return start if progress < delay else end
        t = min(max((progress - delay) / (until - delay), 0.0), 1.0)
        cos = math.cos(math.pi * t)
    if end > start:
        return start + 0.5 * (end - start) * (1.0 - cos)
    return end + 0.5 * (start - end) * (1.0 + cos)


def _scale_grad(x: torch.Tensor, scale: float | torch.Tensor) -> torch.Tensor:
    """``x`` in the forward pass; its gradient multiplied by ``scale`` in the backward pass."""
    detached = x.detach()
    return detached + scale * (x - detached)


class MistStructureLoss(LossModule):
    """Sufficiency + minimality over a :class:`MistStructure`, on detached posterior latents.

    Args:
        structure: the networks.

    Keyword Args:
        lambda_sufficiency: weight of the masked reward NLL (0: "w/o sufficiency").
        sufficiency_horizon: rewards predicted from the masked latent of each step: 1 is Eq. (2)
            (the reward of the same step); ``H > 1`` also predicts the next ``H - 1`` rewards under
            the actions taken, through the structure's masked dynamics (one-step reward can be met
            by a coordinate that encodes the reward itself; rewards further ahead need the factors
            that move it). The NLL is averaged over every (start, lead) pair.
        mi_weight_start, mi_weight_end: cosine-scheduled weight of ``-MI`` on the mask (0: "w/o MI").
        sparsity_start, sparsity_end: cosine-scheduled weight of the gate L1 (fraction of coordinates).
        schedule_start: fraction of training before the schedules move (paper: 0.1).
        schedule_end: fraction of training at which they reach their final values (paper: 1.0, the
            whole run); earlier leaves the actor and value time on a mask that has stopped moving.
        use_task: read the task descriptor ``g`` from the ``task`` key (rename it with ``set_keys``);
            ``False`` uses the symlog reward, the paper's fallback when a task has no instruction.
        total_steps: the number of training updates: optimizer steps that update the structure's
            parameters, not environment frames. Given, each such step advances the schedules by
            ``1 / total_steps`` (no :meth:`set_progress` calls needed); a forward call that no optimizer
            step follows advances nothing (see :class:`~mist_torchrl.structure.dropin.OptimizerWatch`). A
            run that ends with the progress below ``schedule_start`` (a frame count passed here) is named
            by a :class:`~mist_torchrl.structure.dropin.DropInWarning` when the loss is collected. Without
            ``total_steps`` and without a :meth:`set_progress` call before the first training-mode call,
            the MI and sparsity weights stay at their start values (0 by default): a warning says so at
            that first call.
        adversary_weight: weight of the reward adversary on the rest of the latent (after TIA, Fu et al. 2021;
            0, the default: off, the paper's path). A head on the coordinates the gate closes (the structure's
            ``adversary_head``: build it with ``reward_adversary=True``) fits the reward, and the world model is
            trained to make it fail: :meth:`adversary_terms` scales the gradient reaching the *live* posterior by
            ``-adversary_weight``. This departs from the paper's gradient-flow table (a structure term reaches the
            encoder and the RSSM); :class:`MistDreamerV3Loss` wires it.

    ``forward(td)`` reads ``state``, ``belief`` (``[B, T, .]``), ``action`` and ``reward`` and returns
    ``loss_mist_sufficiency``, ``loss_mist_mi`` (statistics network + mask), ``loss_mist_sparsity``
    and detached diagnostics ``mist_mi_estimate``, ``mist_active_fraction``, ``mist_mi_weight``,
    ``mist_sparsity_weight``. Call :meth:`set_progress` with the fraction of training done.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss.

        Attributes:
            state (NestedKey): posterior stochastic latent z. Default ``("next", "state")``.
            belief (NestedKey): posterior deterministic latent h. Default ``("next", "belief")``.
            action (NestedKey): action a_t. Default ``"action"``.
            reward (NestedKey): true reward r. Default ``("next", "true_reward")``: where TorchRL's
                ``DreamerV3ModelLoss`` moves the sample's reward (its output's ``("next", "reward")`` is
                the world model's *prediction*, which the structure must not fit).
            raw_reward (NestedKey): read when ``reward`` is absent: the reward key of a replay sample
                that no model loss has seen. Default ``("next", "reward")``.
            task (NestedKey): task descriptor g (read when ``use_task``). Default ``"task"``.
        """

        state: NestedKey = ("next", keys.STATE)
        belief: NestedKey = ("next", keys.BELIEF)
        action: NestedKey = keys.ACTION
        reward: NestedKey = ("next", "true_reward")
        raw_reward: NestedKey = ("next", keys.REWARD)
        task: NestedKey = "task"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self, structure: MistStructure, *, lambda_sufficiency: float = 1.0, mi_weight_start: float = 0.0,
        mi_weight_end: float = 0.1, sparsity_start: float = 0.0, sparsity_end: float = 1.0,
        schedule_start: float = 0.1, schedule_end: float = 1.0, use_task: bool = False, sufficiency_horizon: int = 1,
        total_steps: int | None = None, adversary_weight: float = 0.0,
    ):
        super().__init__()
        if total_steps is not None and (isinstance(total_steps, bool) or not isinstance(total_steps, int)
                                        or total_steps < 1):
            raise ValueError(f"total_steps must be a positive integer or None, got {total_steps!r}")
        for name, value in (("lambda_sufficiency", lambda_sufficiency), ("mi_weight_start", mi_weight_start),
                            ("mi_weight_end", mi_weight_end), ("sparsity_start", sparsity_start),
                            ("sparsity_end", sparsity_end), ("adversary_weight", adversary_weight)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if isinstance(sufficiency_horizon, bool) or not isinstance(sufficiency_horizon, int) or sufficiency_horizon < 1:
            raise ValueError(f"sufficiency_horizon must be an integer >= 1, got {sufficiency_horizon!r}")
        if sufficiency_horizon > 1 and structure.dynamics is None:
            raise ValueError(f"sufficiency_horizon={sufficiency_horizon} needs MistStructure(masked_dynamics=True)")
        if not 0.0 <= schedule_start < 1.0:
            raise ValueError(f"schedule_start must be in [0, 1), got {schedule_start!r}")
        if not schedule_start < schedule_end <= 1.0:
            raise ValueError(f"schedule_end must be in (schedule_start={schedule_start}, 1], got {schedule_end!r}")
        if adversary_weight > 0 and structure.adversary_head is None:
            raise ValueError(f"adversary_weight={adversary_weight} needs MistStructure(reward_adversary=True)")
        if adversary_weight > 0 and not structure.use_mask:
            raise ValueError(f"adversary_weight={adversary_weight} reads the coordinates the gate closes; with "
                             "use_mask=False the gate is open everywhere and nothing is left for the adversary")
        if use_task and structure.task_dim < 1:
            raise ValueError("use_task=True needs a MistStructure built with task_dim >= 1 (the descriptor's size)")
        if not use_task and structure.task_dim:
            raise ValueError(f"the structure was built for a task descriptor (task_dim={structure.task_dim}); "
                             f"pass use_task=True, or build it with task_dim=0")
        self.structure = structure
        self.lambda_sufficiency = lambda_sufficiency
        self.mi_weights = (mi_weight_start, mi_weight_end)
        self.sparsity_weights = (sparsity_start, sparsity_end)
        self.schedule_start, self.schedule_end = schedule_start, schedule_end
        self.use_task = use_task
        self.sufficiency_horizon = sufficiency_horizon
        self.adversary_weight = float(adversary_weight)
        self.register_buffer("progress", torch.zeros(()))
        self.total_steps = total_steps
        self._checked_descriptor = False
        self._steps = None  # updates done with total_steps, read once from ``progress`` (which a checkpoint restores)
        self._progress_set = False  # set_progress was called: the caller drives the schedules
        self._progress_value = None  # the last fraction set_progress wrote
        self._model_keys = None  # the tensor keys of the DreamerV3ModelLoss this loss reads (from_model_loss)
        self._first_call_checked = False
        self._watch = None  # the optimizer watch (dropin.py): at construction with total_steps, else at the first call
        if total_steps is not None:
            self._watch = OptimizerWatch(self)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def param_groups(self, lr: float = 1e-3, **options) -> list[dict]:
        """The structure's parameters as one optimizer group (``{"params", "lr", **options}``). They belong to no
        TorchRL DreamerV3 loss: an optimizer built from the model, actor and value losses alone never trains the
        mask, the masked reward head or MINE; a warning names the parts that no optimizer stepped in the first
        update. ``options`` are further group keys, e.g. ``warmup_steps=0`` under TorchRL's ``DreamerV3Optimizer``,
        whose default warm-up (1,000 updates) would otherwise hold the structure's rate down too (also warned)."""
        if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
            raise ValueError(f"lr must be a finite number > 0, got {lr!r}")
        return [{"params": list(self.structure.parameters()), "lr": lr, **options}]

    def set_progress(self, fraction: float) -> None:
        value = min(max(float(fraction), 0.0), 1.0)
        self.progress.fill_(value)
        self._steps = None
        self._progress_set = True
        self._progress_value = value  # what the watch reads (a float: no device read per update)

    def _load_from_state_dict(self, *args, **kwargs):
        super()._load_from_state_dict(*args, **kwargs)
        self._steps = None  # re-read from the loaded progress

    def __getstate__(self):
        state = super().__getstate__()
        state["_watch"] = None  # a process-wide optimizer hook: a copy starts without one (its first call adds it)
        return state

    def _count_update(self) -> None:
        """One optimizer update of the structure (called by the watch): moves the progress with ``total_steps``."""
        if self.total_steps is None:
            return
        if self._steps is None:  # counted in whole updates: no drift from float sums, one device read per resume
            self._steps = round(float(self.progress) * self.total_steps)
        self._steps = min(self._steps + 1, self.total_steps)
        self.progress.fill_(self._steps / self.total_steps)

    def _training_call(self) -> None:
        """The drop-in checks of a training-mode call (eager only: inside ``torch.compile`` they are skipped)."""
        if not self.training or torch.compiler.is_compiling():
            return
        if self._watch is None:
            self._watch = OptimizerWatch(self)
        if not self._first_call_checked:
            self._first_call_checked = True
            if self.total_steps is None and not self._progress_set and float(self.progress) == 0.0:
                warnings.warn("MistStructureLoss: no total_steps and no set_progress call, so the MI and sparsity "
                              "weights stay at their start values for the whole run; build the loss with "
                              "total_steps=<number of updates>, or call set_progress(fraction_done) before each "
                              "update", DropInWarning, stacklevel=3)
            if not self.structure.__dict__.get("_masked_readers", 0):
                warnings.warn("MistStructureLoss: no masked-features module was built over this structure, so no "
                              "actor or value reads the MIST states; put masked_features_module(structure) first in "
                              "the actor and value networks and have them read mist_state / mist_belief",
                              DropInWarning, stacklevel=3)
        self._watch.on_forward()

    def _true_reward_key(self) -> NestedKey:
        """The reward key, following the model loss's ``true_reward`` key when built by :meth:`from_model_loss`
        (``model_loss.set_keys(true_reward=...)`` after it is seen) unless ``set_keys(reward=...)`` renamed it."""
        linked = self._model_keys
        if linked is not None and self.tensor_keys.reward == linked[1]:
            return ("next", linked[0].true_reward)
        return self.tensor_keys.reward

    def _looks_predicted(self, tensordict: TensorDictBase, value: torch.Tensor) -> bool:
        """Whether ``tensordict`` is a world-model output, whose ``("next", "reward")`` is the prediction: it carries
        the reward head's logits, or the reward has a gradient history (a replay sample's reward never does)."""
        logits = "reward_logits" if self._model_keys is None else self._model_keys[0].reward_logits
        return value.requires_grad or tensordict.get(("next", logits), None) is not None

    def _read(self, tensordict: TensorDictBase, key: NestedKey, *, fallback: NestedKey | None = None) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None and fallback is not None:
            value = tensordict.get(fallback, None)
            if value is not None and self._looks_predicted(tensordict, value):
                raise KeyError(f"MistStructureLoss reads the true reward from {key!r}, which the input does not have; "
                               f"its {fallback!r} is the world model's prediction (the input is a model loss's "
                               f"output), not the reward. Build the loss with MistStructureLoss.from_model_loss("
                               f"model_loss, ...) (it follows model_loss.set_keys(true_reward=...)), or name the key "
                               f"with set_keys(reward=('next', <the model loss's true_reward key>))")
        if value is None:
            tried = f"{key!r}" + (f" or {fallback!r}" if fallback is not None else "")
            raise KeyError(f"MistStructureLoss reads {tried}, which the input does not have (keys: "
                           f"{sorted(map(str, tensordict.keys(True, True)))}); rename with set_keys(...)")
        return value.detach()

    def weights(self) -> tuple[float, float] | tuple[torch.Tensor, torch.Tensor]:
        """The MI and sparsity weights at the current progress: floats, or 0-dim tensors inside a compiled step.
        A float read of the progress there would be a constant of the compiled graph, guarded, so every update
        (the recipe moves the progress each one) would recompile until dynamo's recompile limit."""
        p = self.progress if torch.compiler.is_compiling() else float(self.progress)
        window = dict(delay=self.schedule_start, until=self.schedule_end)
        return cosine_schedule(p, *self.mi_weights, **window), cosine_schedule(p, *self.sparsity_weights, **window)

    def _sufficiency(self, masked: torch.Tensor, action: torch.Tensor, reward: torch.Tensor) -> torch.Tensor:
        """Masked reward NLL; ``[B, T, .]`` inputs, leads ``0 .. H - 1`` within each sequence."""
        s = self.structure
        nll = s.two_hot.loss(s.reward_logits(masked, action), reward).reshape(-1)
        horizon = min(self.sufficiency_horizon, masked.shape[-2]) if masked.ndim >= 3 else 1
        terms, total = [nll.sum()], nll.numel()
        x = masked
        for lead in range(1, horizon):
            # x[..., t, :] predicts the masked latent after step t + lead, from step t's.
            x = s.step_masked(x[..., :-1, :], action[..., lead:, :])
            step = s.two_hot.loss(s.reward_logits(x, action[..., lead:, :]), reward[..., lead:, :]).reshape(-1)
            terms.append(step.sum())
            total += step.numel()
        return torch.stack(terms).sum() / total

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        s = self.structure
        k = self.tensor_keys
        state, belief = self._read(tensordict, k.state), self._read(tensordict, k.belief)
        action = self._read(tensordict, k.action)
        if self._model_keys is None:
            reward = self._read(tensordict, k.reward, fallback=k.raw_reward)
        else:  # a model loss's output: its true reward is there, and its ("next", "reward") is the prediction
            reward = self._read(tensordict, self._true_reward_key())
        s.check_sizes(state, belief, action)
        self._training_call()
        mi_weight, sparsity_weight = self.weights()
        masked, gate = s.masked(state, belief)
        out = {}
        sufficiency = self._sufficiency(masked, action, reward)
        out["loss_mist_sufficiency"] = self.lambda_sufficiency * sufficiency
        x = masked.reshape(-1, masked.shape[-1])
        y = symlog(reward).reshape(x.shape[0], -1).to(x.dtype)
        if self.use_task:
            task = tensordict.get(self.tensor_keys.task, None)
            if task is None:
                raise KeyError(f"use_task=True: the structure loss reads the task descriptor from "
                               f"{self.tensor_keys.task!r}, which the input does not have (keys: "
                               f"{sorted(map(str, tensordict.keys(True, True)))})")
            task = task.detach().reshape(x.shape[0], -1).to(x.dtype)
            if not self._checked_descriptor:  # once: a per-update check would sync with the device every step
                self._checked_descriptor = True
                if bool((task == task[:1]).all()):
                        warnings.warn("the task descriptor is the same in every sample of the first batch (one task per "
                                  "run): I(m.s; task) is then 0 by construction, so the MI term measures what the "
                                  "masked latent carries about the reward, the part of g = [task, reward] that "
                                  "varies", stacklevel=2)
            y = torch.cat([task, y], -1)
        # One MINE pass: the statistics network gets the full gradient of the DV surrogate (its
        # max over T), the mask gets it scaled by alpha_MI(t) (zero: no MI gradient on the mask).
        if not s.use_mask:
            x_in = x.detach()
        elif isinstance(mi_weight, torch.Tensor):  # compiled: no branch on the weight's value (a zero scales to 0)
            x_in = _scale_grad(x, mi_weight)
        else:
            x_in = _scale_grad(x, mi_weight) if mi_weight > 0 else x.detach()
        surrogate, estimate = s.mine(x_in, y)
        loss_mi = -surrogate
        out["loss_mist_mi"] = loss_mi
        out["loss_mist_sparsity"] = sparsity_weight * s.mask.sparsity(torch.cat([state, belief], -1)) / max(
            int(s.mask.active.sum()), 1)
        active = gate[..., s.mask.active]
        out.update(
            mist_mi_estimate=estimate,
            mist_sufficiency=sufficiency.detach(),
            mist_active_fraction=active.mean().detach() if active.numel() else gate.new_ones(()),
            mist_mi_weight=torch.as_tensor(mi_weight, dtype=masked.dtype, device=masked.device).detach(),
            mist_sparsity_weight=torch.as_tensor(sparsity_weight, dtype=masked.dtype, device=masked.device).detach(),
        )
        return TensorDict(out, [])

    def adversary_terms(self, state: torch.Tensor, belief: torch.Tensor, reward: torch.Tensor) -> TensorDict:
        """The reward adversary on the rest of the latent: ``loss_mist_adversary``, the two-hot reward NLL of the
        structure's ``adversary_head`` reading ``[state, belief]`` with the coordinates the gate opens zeroed (the
        gate read detached), and ``mist_adversary_nll`` (the same, detached).

        ``state`` / ``belief`` are the *live* posterior (with its graph to the encoder and the RSSM). One backward
        trains the head to fit the reward and, through a gradient scaled by ``-adversary_weight``, the world model
        to make the head fail (a gradient reversal, as in domain-adversarial training; TIA alternates the two).
        ``reward`` is the true reward ``[.., 1]``.
        """
        s = self.structure
        if self.adversary_weight <= 0:
            raise RuntimeError("adversary_terms needs adversary_weight > 0")
        s.check_sizes(state, belief)
        with torch.no_grad():
            _, gate = s.masked(state.detach(), belief.detach(), frozen=True)
        rest = torch.cat([state, belief], -1) * (1.0 - gate)
        logits = s.adversary_logits(_scale_grad(rest, -self.adversary_weight))
        nll = s.two_hot.loss(logits, reward.detach()).mean()
        return TensorDict({"loss_mist_adversary": nll, "mist_adversary_nll": nll.detach()}, [])


def _from_model_loss(cls, model_loss, structure: MistStructure, **kwargs) -> MistStructureLoss:
    """A structure loss that reads the output of ``model_loss`` (TorchRL's ``DreamerV3ModelLoss``): the
    true reward under the key the model loss moves it to (its ``true_reward`` key), the posterior
    under ``("next", "state")`` / ``("next", "belief")``. ``kwargs`` go to the constructor.

    Examples:
        >>> mist_loss = MistStructureLoss.from_model_loss(model_loss, structure, total_steps=10_000)
        >>> model_terms, posterior = model_loss(sample)
        >>> mist_terms = mist_loss(posterior)
    """
    loss = cls(structure, **kwargs)
    k = model_loss.tensor_keys
    loss.set_keys(reward=("next", k.true_reward), raw_reward=("next", k.reward))
    # The model loss's keys object itself (set_keys changes it in place): a later
    # model_loss.set_keys(true_reward=...) is followed, and the prediction is never read in its place.
    loss._model_keys = (k, loss.tensor_keys.reward)
    return loss


# Set after the class exists: TorchRL's loss metaclass wraps every public method whose name ends in
# "loss" as a forward pass (exploration and recurrent modes), which a classmethod does not survive.
MistStructureLoss.from_model_loss = classmethod(_from_model_loss)


class MistDreamerV3Loss(DreamerV3Loss):
    """:class:`~torchrl.objectives.DreamerV3Loss` plus the MIST structure terms, in one objective.

    The structure loss reads the detached posterior that ``DreamerV3Loss`` already returns
    under ``replay_context``, with the sample's actions and rewards, so the world model runs
    once and ``DreamerV3OptimizationStepper`` still does one backward over every ``loss_*``. With the structure
    loss's ``adversary_weight > 0`` the reward adversary (:meth:`MistStructureLoss.adversary_terms`) reads the model
    loss's live posterior, through the same view, and adds ``loss_mist_adversary``.
    """

    def __init__(self, model_loss, actor_loss, value_loss, structure_loss: MistStructureLoss, *,
                 latent_view: Callable | None = None, **kwargs):
        """``latent_view``: ``(state, belief) -> (state, belief)``, the part of the posterior the structure reads
        (``latent="denoised"``: the parts the actor reads); ``None`` (the paper's path): all of it."""
        super().__init__(model_loss, actor_loss, value_loss, **kwargs)
        self.structure_loss = structure_loss
        self.latent_view = latent_view

    @property
    def in_keys(self) -> list[NestedKey]:
        """DreamerV3's inputs, plus the structure loss's action and (with ``use_task``) task keys.

        ``DreamerV3OptimizationStepper`` keeps only these keys of a replay sample.
        """
        keys_ = self.structure_loss.tensor_keys
        extra = [keys_.action] + ([keys_.task] if self.structure_loss.use_task else [])
        return list(dict.fromkeys([*super().in_keys, *extra]))

    def forward(self, sample: TensorDictBase) -> TensorDictBase:
        # The reward adversary reads the live posterior, which DreamerV3Loss returns only detached: the model loss's
        # own output (built with detach_output=False, see make_losses) is kept for this one call.
        kept = []
        handle = (self.model_loss.register_forward_hook(lambda _module, _args, out: kept.append(out[1]))
                  if self.structure_loss.adversary_weight else None)
        try:
            result = super().forward(sample)
        finally:
            if handle is not None:
                handle.remove()
        result.update(self.structure_loss(self.structure_inputs(sample, result.get(self.tensor_keys.replay_context))))
        if kept:
            result.update(self._adversary(sample, kept[-1].get("next")))
        return result

    def _adversary(self, sample: TensorDictBase, posterior: TensorDictBase) -> TensorDict:
        state, belief = posterior.get(self.tensor_keys.state), posterior.get(self.tensor_keys.belief)
        if not (state.requires_grad or belief.requires_grad) and torch.is_grad_enabled():
            raise RuntimeError("the reward adversary needs the model loss's live posterior; build the model loss with "
                               "detach_output=False (make_losses does when the structure loss has adversary_weight > 0)")
        if self.latent_view is not None:
            state, belief = self.latent_view(state, belief)
        k = self.structure_loss.tensor_keys
        reward = self.structure_loss._read(sample, k.reward, fallback=k.raw_reward)
        return self.structure_loss.adversary_terms(state, belief, reward)

    def structure_inputs(self, sample: TensorDictBase, context: TensorDictBase) -> TensorDict:
        """What the structure loss reads: the detached posterior ``context`` (``state``, ``belief``) with the
        sample's actions, rewards and (``use_task``) task descriptor."""
        keys_ = self.structure_loss.tensor_keys
        state, belief = context.get(self.tensor_keys.state), context.get(self.tensor_keys.belief)
        if self.latent_view is not None:
            state, belief = self.latent_view(state, belief)
        inputs = TensorDict(
            {
                keys_.state: state,
                keys_.belief: belief,
                keys_.action: sample.get(keys_.action),
                keys_.reward: self.structure_loss._read(sample, keys_.reward, fallback=keys_.raw_reward),
            },
            sample.batch_size,
        )
        if self.structure_loss.use_task:
            task = sample.get(keys_.task, None)
            if task is None:
                raise KeyError(f"the structure loss reads the task descriptor from {keys_.task!r} (use_task=True), "
                               f"but the sample has no such key")
            inputs.set(keys_.task, task)
        return inputs
