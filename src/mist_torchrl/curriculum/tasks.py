"""What a task sequence needs between its tasks: Eq. 6's proxy per environment-task pair, and the agent carried on.

* :class:`TaskScorer`: ``M`` one-step latent predictors ``f_m([z_t, h_t], a_{t+1}) -> p(z_{t+1})`` (an
  :class:`~mist_torchrl.exploration.EnsembleMLP`), fitted on a world model's latent transitions
  (:func:`latent_transitions`), and the proxy ``Delta_T = E_{B_T}[Tr Cov_m f_m(s, a)]`` on a pair's batch
  (:func:`~mist_torchrl.curriculum.ensemble_disagreement`). The score of Eq. 6 adds the world model's reward
  loss on that batch.
* :func:`carry_agent`: the agent the next task starts from: :func:`~mist_torchrl.world_model.grow_latent` of the
  trained one, optionally with the task's own heads (mask, MINE, masked reward head, actor, value) fresh.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from mist_torchrl.curriculum.scheduler import ensemble_disagreement
from mist_torchrl.exploration.ensemble import EnsembleMLP

__all__ = ["CARRY", "TaskScorer", "carry_agent", "latent_transitions", "score_candidates", "world_model_error"]

#: What :func:`carry_agent` keeps of the trained agent: ``all`` (every weight, widened: the paper's appendix
#: widens decoders, reward, continuation, MINE and mask heads with their old weights), ``world_model`` (the task's
#: own mask, MINE, masked reward head, actor and value start fresh; encoder, RSSM, decoder, reward and continuation
#: heads are kept).
CARRY = ("all", "world_model")

# Prefixes of DreamerV3Loss's state dict that belong to one task's heads rather than to the world model.
_TASK_HEADS = ("actor_loss.actor_model.", "actor_loss.retnorm", "value_loss.", "structure_loss.")


def _model_loss(parts, sample: TensorDictBase):
    """``(td, (losses, posterior))``: the world model's loss on a copy ``td`` of a ``[B, T]`` sample, its recurrent
    state zeroed as every replayed slice starts."""
    B, T = sample.shape
    td = sample.clone()
    td.update(parts.sample_template(B, T, sample.device))
    return td, parts.loss.model_loss(td)


@torch.no_grad()
def latent_transitions(parts, sample: TensorDictBase) -> dict[str, torch.Tensor]:
    """The world model's latent transitions on a replayed ``[B, T]`` ``sample`` (the keys the loss reads).

    Returns ``x`` ``[B * (T-1), state_dim + belief_dim]`` (posterior sample ``z_t`` and belief ``h_t``), ``action``
    (``a_{t+1}``, the action taken from there), ``target`` (the posterior class probabilities of ``z_{t+1}``) and
    ``reward_loss`` (the world model's reward loss on ``sample``, a scalar: the second term of Eq. 6).
    """
    B, T = sample.shape
    td, (losses, out) = _model_loss(parts, sample)
    state, belief = out.get(("next", "state")), out.get(("next", "belief"))
    probs = torch.softmax(out.get(("next", "posterior_logits")).float(), -1).flatten(-2)
    x = torch.cat([state, belief], -1)[:, :-1]
    return {"x": x.reshape(-1, x.shape[-1]), "action": td.get("action")[:, 1:].reshape(B * (T - 1), -1),
            "target": probs[:, 1:].reshape(B * (T - 1), -1),
            "reward_loss": losses.get("loss_model_reward").detach().float().mean()}


@torch.no_grad()
def world_model_error(parts, batch: TensorDictBase) -> dict[str, float]:
    """The world model's loss terms on a ``[B, T]`` ``batch`` of one task's steps (the keys the loss reads): each
    ``loss_model_*`` term of the model loss (batch mean, the weights of training), and ``total``, their sum (the
    world-model error of the paper's min-max curriculum target). No gradient, no update: the model is unchanged."""
    _, (losses, _) = _model_loss(parts, batch)
    terms = {k: float(losses.get(k).float().mean()) for k in sorted(losses.keys()) if k.startswith("loss_model_")}
    return {**terms, "total": sum(terms.values())}


class TaskScorer:
    """Eq. 6's proxy: an ensemble of ``members`` one-step latent predictors fitted on one world model's transitions.

    Keyword Args:
        x_dim: ``state_dim + belief_dim`` of the world model it reads. action_dim, target_dim (``state_dim``).
        members: ``M`` (the paper's curriculum table: 5). hidden, depth: each member's MLP.
        lr: Adam's step size. seed: the members' initialisation (under a forked RNG; ``None``: the global RNG).

    Examples:
        >>> scorer = TaskScorer(x_dim=4, action_dim=1, target_dim=2, members=3, hidden=16, seed=0)
        >>> x, a = torch.rand(256, 4), torch.rand(256, 1)
        >>> loss = scorer.fit(x, a, x[:, :2], updates=50)
        >>> far = scorer.disagreement(x + 5, a) > scorer.disagreement(x, a)
        >>> bool(far)
        True
    """

    def __init__(self, *, x_dim: int, action_dim: int, target_dim: int, members: int = 5, hidden: int = 64,
                 depth: int = 2, lr: float = 1e-3, seed: int | None = None, device: torch.device | str = "cpu"):
        if isinstance(members, bool) or not isinstance(members, int) or members < 2:
            raise ValueError(f"members={members!r} is out of range: the disagreement needs at least 2 members")
        if not lr > 0:
            raise ValueError(f"lr={lr!r} is out of range: valid: > 0")
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(seed)
            self.ensemble = EnsembleMLP(in_dim=x_dim + action_dim, out_dim=target_dim, members=members,
                                        hidden=hidden, depth=depth).to(device)
        self.optimizer = torch.optim.Adam(self.ensemble.parameters(), lr=lr)
        self.x_dim, self.action_dim = x_dim, action_dim

    def _inputs(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.x_dim or action.shape[-1] != self.action_dim:
            raise ValueError(f"expected x [..., {self.x_dim}] and action [..., {self.action_dim}], got "
                             f"{tuple(x.shape)} and {tuple(action.shape)}")
        return torch.cat([x, action.to(x.dtype)], -1)

    def fit(self, x: torch.Tensor, action: torch.Tensor, target: torch.Tensor, *, updates: int,
            batch_size: int = 256, generator: torch.Generator | None = None) -> float:
        """``updates`` Adam steps of every member's squared error on minibatches of ``(x, action) -> target``
        (every member the same minibatch, as Plan2Explore); the last minibatch's mean loss."""
        inputs, loss = self._inputs(x, action), torch.zeros(())
        for _ in range(updates):
            idx = torch.randint(inputs.shape[0], (min(batch_size, inputs.shape[0]),), generator=generator)
            loss = (self.ensemble(inputs[idx]) - target[idx]).pow(2).sum(-1).mean()
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
        return float(loss.detach())

    @torch.no_grad()
    def disagreement(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``Delta = E[Tr Cov_m f_m(x, a)]`` over the rows of ``x`` (a scalar)."""
        return ensemble_disagreement(self.ensemble(self._inputs(x, action)))


def score_candidates(parts, fit_samples, candidate_batches, *, members: int = 5, updates: int = 200, hidden: int = 64,
                     seed: int = 0) -> dict[str, list[float]]:
    """Eq. 6's score of each candidate pair: a :class:`TaskScorer` fitted (``updates`` steps) on the latent
    transitions of ``fit_samples`` (replayed ``[B, T]`` samples of the data the world model was trained on), then
    each of ``candidate_batches`` (a ``[B, T]`` batch of that pair's steps) scored by the ensemble's disagreement
    ``Delta_T`` plus the world model's reward loss there. Returns ``disagreement``, ``reward_loss`` and their sum
    ``score``, one entry per candidate."""
    fit = [latent_transitions(parts, sample) for sample in fit_samples]
    x, a, y = (torch.cat([f[k] for f in fit]) for k in ("x", "action", "target"))
    scorer = TaskScorer(x_dim=x.shape[-1], action_dim=a.shape[-1], target_dim=y.shape[-1], members=members,
                        hidden=hidden, seed=seed, device=x.device)
    scorer.fit(x, a, y, updates=updates, generator=torch.Generator(device=x.device).manual_seed(seed))
    delta, reward = [], []
    for batch in candidate_batches:
        t = latent_transitions(parts, batch)
        delta.append(float(scorer.disagreement(t["x"], t["action"])))
        reward.append(float(t["reward_loss"]))
    return {"disagreement": delta, "reward_loss": reward, "score": [d + r for d, r in zip(delta, reward)]}


def _task_head_keys(state: dict) -> set[str]:
    """The state-dict keys of the task's heads, and every key that shares storage with one (a module registered
    twice, e.g. the actor inside the imagination env)."""
    heads = {k for k in state if k.startswith(_TASK_HEADS)}
    pointers = {state[k].data_ptr() for k in heads if torch.is_tensor(state[k]) and state[k].numel()}
    return heads | {k for k, v in state.items() if torch.is_tensor(v) and v.numel() and v.data_ptr() in pointers}


def carry_agent(parts, optimizer: torch.optim.Optimizer | None, *, grow: int, carry: str = "all",
                seed: int | None = None):
    """The agent the next task starts from: ``parts`` grown by ``grow`` latent coordinates
    (:func:`~mist_torchrl.world_model.grow_latent`, function-preserving, optimizer state carried), then with
    ``carry="world_model"`` the task's heads (:data:`CARRY`) replaced by a fresh agent's and their optimizer
    moments zeroed. ``grow=0`` keeps the latent's size (``parts`` itself goes on, not a copy). Returns :class:`~mist_torchrl.world_model.Growth`.
    """
    from mist_torchrl.agent import make_agent
    from mist_torchrl.world_model.growth import Growth, grow_latent

    if carry not in CARRY:
        raise ValueError(f"carry={carry!r} is not one of {', '.join(CARRY)}")
    if grow:
        grown = grow_latent(parts, grow=grow, optimizer=optimizer, seed=seed)
    else:  # the latent keeps its size: the trained agent itself goes on
        grown = Growth(parts, parts.spec, optimizer)
    if carry == "all":
        return grown
    with torch.random.fork_rng(devices=[], enabled=seed is not None):
        if seed is not None:
            torch.manual_seed(seed + 1)
        fresh = make_agent(grown.spec, device=next(grown.parts.loss.parameters()).device)
    state, fresh_state = grown.parts.loss.state_dict(), fresh.loss.state_dict()
    reset = _task_head_keys(state)
    grown.parts.loss.load_state_dict({k: fresh_state[k] if k in reset else v for k, v in state.items()})
    if grown.optimizer is not None:
        params = dict(grown.parts.loss.named_parameters())
        for name in reset & set(params):
            entry = grown.optimizer.state.get(params[name])
            for value in (entry or {}).values():
                if torch.is_tensor(value) and value.shape == params[name].shape:
                    value.zero_()
    return grown
