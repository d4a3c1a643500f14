"""Checks that make a MIST structure loss wired into someone else's training loop fail loudly.

Dropped into a TorchRL DreamerV3 script (``sota-implementations/dreamer_v3``), the structure loss can be
wired wrongly in ways that raise nothing and train the wrong thing: its parameter groups in no optimizer,
its groups under the script's learning-rate warm-up, ``total_steps`` given a frame count, an actor that
never reads the masked latent. :class:`OptimizerWatch` sees every ``torch.optim`` step (a global step
pre-hook, registered at the loss's first training-mode call and removed once it has nothing left to
check or count) and tells which of them update the structure; the loss asks it at its own calls.
Each finding is one :class:`DropInWarning` whose message names the fix.
"""

from __future__ import annotations

import math
import sys
import warnings
import weakref

from torch.optim.optimizer import register_optimizer_step_pre_hook

__all__ = ["DropInWarning", "OptimizerWatch", "check_masked_readers"]

# The structure's learning rate counts as "held down" below this fraction of its own, and a warm-up that holds
# it there for at least RATE_SPAN of the training is reported.
RATE_FLOOR = 0.5
RATE_SPAN = 0.1


class DropInWarning(UserWarning):
    """A MIST piece wired into a training loop in a way that silently changes what trains."""


def _warn(message: str) -> None:
    warnings.warn(message, DropInWarning, stacklevel=4)


class OptimizerWatch:
    """What the optimizers of the process do to one structure loss's parameters.

    * **Which step is an update.** The first optimizer seen stepping a structure parameter that has a
      gradient becomes the counting optimizer; each of its steps with a structure gradient is one update
      (``loss._count_update()``, which moves the progress when the loss has ``total_steps``). Forward calls
      that no step follows (logging, evaluation in training mode, a compile warm-up) count nothing, and a
      second optimizer holding some of the same parameters (the mask inside an actor's optimizer) does not
      count twice.
    * **Parameters in no optimizer.** Once one whole update has passed (the loss is called again after an
      optimizer step), every structure parameter must have been in an optimizer that stepped since the
      loss's first call; the missing parts are named with :meth:`MistStructureLoss.param_groups`.
    * **A warm-up over the structure's group.** At the counting optimizer's steps, a structure group whose
      rate is below ``RATE_FLOOR`` of its own lr (``initial_lr`` where a scheduler set one) because of
      DreamerV3's ``warmup_steps`` or an lr scheduler is reported when it stays there for ``RATE_SPAN`` of
      the run's updates or more: the updates held are predicted from ``warmup_steps`` (or the scheduler's
      slope over two steps), the run's updates are ``total_steps``, or, with ``set_progress``, estimated from
      how many updates the progress takes to move (see :meth:`_run_length`). A short warm-up over a long run
      (the recipe's 100 updates) is not reported.
    * **total_steps that the run cannot reach.** When the loss is collected (end of the run, or of the
      interpreter), a loss with ``total_steps`` whose progress stayed below ``schedule_start`` after at least
      one update says that its MI and sparsity weights never moved.
    """

    def __init__(self, loss):
        self._loss = weakref.ref(loss)
        named = [(name, p) for name, p in loss.structure.named_parameters() if p.requires_grad]
        self._part = {id(p): name.split(".")[0] for name, p in named}
        self._covered: set[int] = set()
        self._called = False  # the loss had a training-mode call
        self._stepped_since_call = False  # an optimizer stepped after it
        self._counter = None  # weakref to the counting optimizer
        self._groups = weakref.WeakKeyDictionary()  # optimizer -> (group count, [(group, structure params)])
        self.decided = not named
        self._rate = {}  # id(group) -> what its warm-up check has seen; None once checked
        self._marks = []  # (updates counted, progress set) where the progress set changed
        self._rate_done = not named
        self.counted = 0
        self._progress = loss.progress
        self._total_steps, self._schedule_start = loss.total_steps, loss.schedule_start
        self._handle = register_optimizer_step_pre_hook(self._on_step)
        weakref.finalize(loss, self.finish)

    def _structure_groups(self, optimizer) -> list:
        cached = self._groups.get(optimizer)
        if cached is None or cached[0] != len(optimizer.param_groups):
            found = []
            for group in optimizer.param_groups:
                params = [p for p in group["params"] if id(p) in self._part]
                if params:
                    found.append((group, params))
            cached = (len(optimizer.param_groups), found)
            self._groups[optimizer] = cached
        return cached[1]

    def _on_step(self, optimizer, args, kwargs) -> None:
        loss = self._loss()
        if loss is None:
            return
        found = self._structure_groups(optimizer)
        if not self.decided and self._called:
            self._stepped_since_call = True
            self._covered.update(id(p) for _, params in found for p in params)
        if not found or not any(p.grad is not None for _, params in found for p in params):
            return
        if self._counter is None:
            self._counter = weakref.ref(optimizer)
        if self._counter() is not optimizer:
            return
        self.counted += 1
        loss._count_update()
        if not self._rate_done:
            self._check_rate(loss, found)
        if self.decided and self._rate_done and loss.total_steps is None:
            self._handle.remove()  # nothing left to check or count

    def on_forward(self) -> None:
        """The loss's training-mode call: one whole update has passed if an optimizer stepped since its last call.

        Deciding only here, at the loss's own calls, keeps a loss that is no longer used (another agent's, or
        one not yet collected) from judging the optimizers of the process by their steps."""
        if not self.decided and self._stepped_since_call:
            self.decide()
        self._called = True

    def decide(self) -> None:
        self.decided = True
        missing = sorted({part for i, part in self._part.items() if i not in self._covered})
        if missing:
            _warn(f"MistStructureLoss: the structure's {', '.join(missing)} parameters were in no optimizer that "
                  f"stepped during the first update, so nothing trains them. They belong to no TorchRL DreamerV3 "
                  f"loss: add the structure loss's param_groups(lr=...) to an optimizer, e.g. "
                  f"torch.optim.Adam([*model_groups, *mist_loss.param_groups(lr=1e-4)])")

    def _run_length(self, loss) -> float | None:
        """Updates in the whole run: ``total_steps``, or, with :meth:`set_progress`, estimated from the updates
        between the first two changes of the progress seen at the counting optimizer's steps (the updates before
        the first change can be a partial batch of a collector). No device read: the progress set is a float."""
        if loss.total_steps:
            return float(loss.total_steps)
        value = loss._progress_value
        if value is None:
            return None
        if not self._marks or value != self._marks[-1][1]:
            self._marks.append((self.counted, value))
        if len(self._marks) < 3:
            return None
        (k1, p1), (k2, p2) = self._marks[1], self._marks[2]
        return (k2 - k1) / (p2 - p1) if p2 > p1 else None

    def _check_rate(self, loss, found) -> None:
        """Per structure group: how many updates its rate stays below ``RATE_FLOOR`` of its own (``held``, predicted
        from DreamerV3's ``warmup_steps``, or from a scheduler's slope over two steps), against the run's length."""
        run = self._run_length(loss)
        pending = False
        for group, _ in found:
            key = id(group)
            seen = self._rate.get(key)
            if key in self._rate and seen is None:
                continue
            own = group.get("initial_lr", group["lr"])
            warmup = int(group.get("warmup_steps", 0) or 0)  # TorchRL's DreamerV3Optimizer: per-group warm-up
            step = group.get("step", 0)
            factor = (group["lr"] / own if own > 0 else 1.0) * (min(1.0, step / warmup) if warmup else 1.0)
            if seen is None:
                if factor >= RATE_FLOOR:
                    self._rate[key] = None
                    continue
                held = None
                if warmup and group["lr"] >= own:
                    held = math.ceil(RATE_FLOOR * warmup) - step
                seen = dict(first=self.counted, factor=factor, held=held, warmup=warmup if group["lr"] >= own else 0)
                self._rate[key] = seen
            elif seen["held"] is None:  # a scheduler: its slope over two of its steps
                slope = factor - seen["factor"]
                left = (RATE_FLOOR - factor) / slope if slope > 0 else math.inf
                seen["held"] = self.counted - seen["first"] + max(left, 0.0)
                seen["factor_now"] = factor
            if seen["held"] is None or run is None:
                pending = True
                continue
            self._rate[key] = None
            if seen["held"] / run >= RATE_SPAN:
                how = (f"DreamerV3Optimizer's warmup_steps={seen['warmup']} in its group" if seen["warmup"]
                       else f"an lr scheduler (lr={group['lr']:.3g} of initial_lr={own:.3g})")
                span = "a run longer than the training" if math.isinf(seen["held"]) else \
                    f"about {seen['held']:.0f} updates, {seen['held'] / run:.0%} of the run's {run:.0f}"
                _warn(f"MistStructureLoss: the structure's param group ran at {seen['factor']:.1%} of its lr={own:.3g} "
                      f"because of the optimizer's warm-up ({how}), and stays below {RATE_FLOOR:.0%} of it for "
                      f"{span}. Keep the structure out of the script's warm-up: with DreamerV3Optimizer pass "
                      f"param_groups(lr=..., warmup_steps=0); with an lr scheduler (LinearLR), put the groups in "
                      f"an optimizer of their own that no scheduler steps")
                for g, _ in found:
                    self._rate[id(g)] = None
                pending = False
                break
        self._rate_done = not pending

    def finish(self) -> None:
        """At the end of the run (the loss collected, or the interpreter exiting)."""
        self._handle.remove()
        if self._total_steps is None or not self.counted:
            return
        progress = float(self._progress)
        if progress < self._schedule_start:
            _warn(f"MistStructureLoss: {self.counted} updates ran with total_steps={self._total_steps}, so the "
                  f"progress ended at {progress:.3g}, below schedule_start={self._schedule_start}: the MI and "
                  f"sparsity weights never moved from their start values. total_steps counts optimizer updates "
                  f"of the structure, not environment frames: pass the number of updates the run makes, or call "
                  f"set_progress(fraction_done) each update")


def check_masked_readers(module, depth: int = 16) -> None:
    """Warn when the TensorDict sequence running ``module`` (a masked-features module) reads the unmasked latent.

    Looks up the call stack (at most ``depth`` frames) for the ``TensorDictSequential`` whose ``forward``
    is running ``module``; if the modules after it read ``module``'s inputs (``state`` / ``belief``) and none
    reads its outputs (``mist_state`` / ``mist_belief``), the actor or value behind the mask ignores it.
    Called once, at the module's first call; a caller that is not a TensorDict sequence is not checked.
    """
    from tensordict.nn import TensorDictSequential

    frame = sys._getframe(1)
    for _ in range(depth):
        frame = frame.f_back
        if frame is None:
            return
        owner = frame.f_locals.get("self")
        if isinstance(owner, TensorDictSequential):
            modules = list(owner.module)
            where = next((i for i, m in enumerate(modules) if m is module), None)
            if where is None:
                continue
            read = set()
            for later in modules[where + 1:]:
                read.update(getattr(later, "in_keys", ()))
            outputs, inputs = set(module.out_keys), set(module.in_keys)
            if read & inputs and not read & outputs:
                _warn(f"the modules after the mask read {sorted(map(str, read & inputs))}, the unmasked latent, and "
                      f"none reads the masked one: build the actor / value network with in_keys="
                      f"{sorted(map(str, outputs))} (what masked_features_module writes)")
            return
