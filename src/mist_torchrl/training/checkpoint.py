"""Checkpoints every recipe writes and reads: atomic, pruned, with every random stream of the run.

A checkpoint is a folder ``<dir>/frames_<n>/`` holding ``state.pt`` (a dict of plain tensors and
containers, read back with ``torch.load(weights_only=True)``) and, when a replay buffer is
given, ``replay/`` (:meth:`~torchrl.data.ReplayBuffer.dumps`). ``<dir>/latest`` names the newest
complete one.
"""

from __future__ import annotations

import os
import random
import shutil
import zipfile
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import ReplayBuffer
from torchrl.envs import TransformedEnv

__all__ = ["collector_state", "load_checkpoint", "load_collector_state", "read_state_file", "resolve_checkpoint",
           "rng_state", "save_checkpoint", "set_rng_state"]


def save_checkpoint(directory: str | Path, *, state: dict, replay_buffer: ReplayBuffer | None = None,
                    keep: int = 0) -> Path:
    """Write ``<directory>/frames_<n>/`` (``n = state["counters"]["frames"]``) and point
    ``<directory>/latest`` at it, atomically.

    The folder is written under a temporary name and renamed, and ``latest`` is replaced by an
    ``os.replace`` of a fully written file, so a kill at any moment leaves ``latest`` naming a
    complete checkpoint. ``keep > 0``: afterwards, delete all but the ``keep`` newest checkpoints.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    final = directory / f"frames_{state['counters']['frames']:09d}"
    tmp = directory / (final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    torch.save(state, tmp / "state.pt")
    if replay_buffer is not None:
        replay_buffer.dumps(tmp / "replay")
    if final.exists():  # the same frame count written again (a resumed run): move the old one out first
        old = directory / (final.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(final)
    pointer = directory / "latest.tmp"
    with open(pointer, "w") as f:
        f.write(final.name + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(pointer, directory / "latest")
    if keep:
        done = sorted(p for p in directory.glob("frames_*") if p.is_dir() and p.suffix == "" and
                      (p / "state.pt").is_file())
        for old in done[:-keep]:
            if old != final:
                shutil.rmtree(old, ignore_errors=True)
    return final


def resolve_checkpoint(path: str | Path, *, readable: bool = False) -> Path:
    """A checkpoint folder, or a checkpoints folder whose ``latest`` file names one. ``readable``: also open its
    ``state.pt`` (its weights, not the replay buffer) so that a damaged file is named now, not after the envs are
    built.

    Raises:
        FileNotFoundError: naming ``path`` when it is neither, or when ``latest`` names a folder without a
            ``state.pt`` (removed, or never finished).
        ValueError: ``readable`` and ``state.pt`` is not a checkpoint torch can read.
    """
    path = Path(path)
    if (path / "state.pt").is_file():
        found = path
    elif (path / "latest").is_file():
        name = (path / "latest").read_text().strip()
        found = path / name
        if not (found / "state.pt").is_file():
            raise FileNotFoundError(f"{str(path / 'latest')!r} names {name!r}, which holds no state.pt (a checkpoint "
                                    "removed or never finished)")
    else:
        raise FileNotFoundError(f"{str(path)!r} is neither a checkpoint (no state.pt) nor a folder with a 'latest' "
                                "file")
    if readable:
        _read_state(found)
    return found


def _read_state(folder: Path) -> dict:
    return read_state_file(folder / "state.pt")


def read_state_file(file: str | Path, *, what: str = "checkpoint", weights_only: bool = True,
                    map_location="cpu") -> dict:
    """``torch.load(file)``, or a ``ValueError`` in one line naming ``file`` as not a readable ``what`` (damaged,
    cut short, or not a checkpoint)."""
    # torch.save writes a zip archive; for any other file torch.load's weights-only error suggests
    # weights_only=False, the wrong advice for a damaged checkpoint, so that case is named here.
    file = Path(file)
    if not zipfile.is_zipfile(file):
        raise ValueError(f"{str(file)!r} is not a readable {what}: not the zip archive torch.save writes (damaged, "
                         "or not a checkpoint)")
    try:
        return torch.load(file, weights_only=weights_only, map_location=map_location)
    except Exception as err:  # noqa: BLE001 - torch.load of a damaged archive raises many kinds
        reason = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise ValueError(f"{str(file)!r} is not a readable {what}: {reason}") from None


def load_checkpoint(path: str | Path, replay_buffer: ReplayBuffer | None = None) -> dict:
    """The ``state`` dict of a checkpoint (``path``: see :func:`resolve_checkpoint`); fills
    ``replay_buffer`` from it when given."""
    path = resolve_checkpoint(path)
    state = _read_state(path)
    if replay_buffer is not None:
        replay_buffer.loads(path / "replay")
    return state


def _numpy_state() -> dict:
    """numpy's global RNG state in types ``torch.load(weights_only=True)`` reads back."""
    name, state_keys, pos, has_gauss, gauss = np.random.get_state()
    return {"name": name, "keys": torch.from_numpy(state_keys.astype(np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "gauss": float(gauss)}


def _env_generator(env):
    """The env's own ``torch.Generator`` (the factored POMDP's), read from the instance itself: a batched
    simulator env (``SerialEnv``) forwards unknown attributes to its workers, which never hold one (and, closed,
    recurses on them)."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    generator = vars(base).get("generator")
    return generator if isinstance(generator, torch.Generator) else None


def rng_state(env=None) -> dict:
    """Every random stream a run draws from: torch (CPU and, when present, every CUDA device: sampling,
    exploration noise), numpy, python's ``random``, and the env's own ``torch.Generator`` when it has
    one (the factored POMDP).

    Simulator suites keep their randomness inside the simulators: a resumed run re-seeds the env
    (:func:`set_rng_state`), so it continues from fresh episodes.
    """
    generator = _env_generator(env) if env is not None else None
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": _numpy_state(),
        "python": random.getstate(),
        "env": generator.get_state() if generator is not None else None,
    }


def set_rng_state(state: dict, env=None, *, reseed: int = 0) -> None:
    """Restore :func:`rng_state`; an env without a stored generator is re-seeded with ``reseed``."""
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    if state.get("numpy") is not None:
        n = state["numpy"]
        np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    if state.get("python") is not None:
        version, internal, gauss = state["python"]
        random.setstate((version, tuple(internal), gauss))
    if env is None:
        return
    generator = _env_generator(env)
    if state.get("env") is not None and generator is not None:
        generator.set_state(state["env"])
    else:
        env.set_seed(reseed)


def _sim_state_holders(env) -> list | None:
    """The base env and the transforms that keep hidden per-episode state, in order; ``None`` when the base
    env cannot hand over its state (a simulator suite: MuJoCo's state is not all in its physics arrays)."""
    # No getattr on the env itself: a batched env's __getattr__ forwards to its sub-envs, and once the collector
    # has closed a SerialEnv (after its last batch) that lookup recurses without end (TorchRL 0.14).
    transformed = isinstance(env, TransformedEnv)
    base = env.base_env if transformed else env
    if not callable(getattr(type(base), "sim_state", None)):
        return None
    transforms = list(env.transform) if transformed else []
    return [base] + [t for t in transforms if callable(getattr(t, "sim_state", None))]


def collector_state(collector, env) -> dict | None:
    """What a single-process TorchRL ``Collector`` carries between batches, for a resume that continues the
    episodes in flight: its carrier (the next step's input: observation, recurrent state, step counts,
    trajectory ids), its trajectory-id counter, and the hidden state of ``env`` (the factored POMDP's
    factors and any stateful transform's, through their ``sim_state()``).

    ``None`` when ``env`` cannot hand over its state (the simulator suites): such a run resumes on fresh
    episodes. TorchRL's own ``Collector.state_dict`` leaves the carrier out (runtime env state is not
    serialisable in general), so this reads the collector's ``_carrier`` and ``_traj_pool``.
    """
    holders = _sim_state_holders(env)
    carrier = getattr(collector, "_carrier", None)
    if holders is None or carrier is None:
        return None
    return {
        "carrier": carrier.to_dict(),
        "batch_size": list(carrier.batch_size),
        "device": None if carrier.device is None else str(carrier.device),
        "traj_pool": collector._traj_pool.state_dict(),
        "sim": [h.sim_state() for h in holders],
    }


def load_collector_state(collector, env, state: dict | None) -> bool:
    """Put :func:`collector_state` back into a freshly built collector over an env built as the saved one
    was. Call it after the collector is built (building resets the env) and after :func:`set_rng_state`.
    Returns whether it did; ``False`` (nothing changed) when there is no state or the env cannot take it."""
    holders = _sim_state_holders(env)
    if state is None or holders is None or len(holders) != len(state["sim"]):
        return False
    if list(collector._carrier.batch_size) != list(state["batch_size"]):
        raise ValueError(f"the checkpoint's collector ran {state['batch_size']} envs; this one runs "
                         f"{list(collector._carrier.batch_size)}: resume with the same collector.num_envs")
    for holder, sim in zip(holders, state["sim"]):
        holder.load_sim_state(sim)
    collector._carrier = TensorDict(state["carrier"], batch_size=state["batch_size"], device=state["device"])
    collector._traj_pool.load_state_dict(state["traj_pool"])
    return True
