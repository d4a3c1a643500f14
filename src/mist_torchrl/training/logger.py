"""The run's metrics logger: TorchRL's ``get_logger`` with this project's defaults."""

from __future__ import annotations

import os
from pathlib import Path

from mist_torchrl.arguments import check_choice

__all__ = ["LOGGER_BACKENDS", "make_logger"]

#: ``make_logger`` backends; ``none``: no logger.
LOGGER_BACKENDS = ("wandb", "tensorboard", "csv", "none")


def make_logger(backend: str, *, run_dir: str | Path, exp_name: str, wandb_mode: str = "offline",
                project: str | None = None, state_dict: dict | None = None):
    """TorchRL's logger of ``backend`` writing under ``<run_dir>/logs`` (``None`` for ``backend="none"``);
    ``state_dict``: a resumed run's logger state. wandb runs silently, in ``wandb_mode``, under ``run_dir``."""
    check_choice("backend", backend, LOGGER_BACKENDS)
    if backend == "none":
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {}
    if backend == "wandb":
        os.environ.setdefault("WANDB_SILENT", "true")
        kwargs["wandb_kwargs"] = {"mode": wandb_mode, "project": project, "dir": str(run_dir)}
    return get_logger(backend, str(Path(run_dir) / "logs"), exp_name, state_dict=state_dict, **kwargs)
