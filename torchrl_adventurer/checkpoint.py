"""Atomic checkpoints that load with ``torch.load(..., weights_only=True)``."""

from __future__ import annotations

import errno
import os
import random
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "CheckpointError",
    "Checkpointer",
    "StopSignals",
    "load_checkpoint",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
    "truncate_csv_logs",
]


class CheckpointError(OSError):
    """A checkpoint could not be written; the previous one, if any, is intact."""


def rng_state() -> dict:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached": float(np_state[4]),
        },
        "python": list(random.getstate()[1]),
        # device=cuda draws minibatch orders and estimator noise on the GPU
        **({"cuda": list(torch.cuda.get_rng_state_all())} if torch.cuda.is_available() else {}),
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    py = state["python"]
    random.setstate((3, tuple(py), None))
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])  # (resumed on other GPUs, their streams start afresh)


def save_checkpoint(state: dict, path: str | os.PathLike) -> Path:
    """Write to a temporary file in the same folder, fsync, then rename over ``path``:
    a kill mid-write leaves the previous checkpoint intact."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        why = (
            "the disk is full"
            if e.errno == errno.ENOSPC
            else "the folder is not writable"
            if e.errno in (errno.EACCES, errno.EROFS, errno.EPERM)
            else str(e)
        )
        kept = "the previous checkpoint there is kept" if path.is_file() else "there is no previous checkpoint"
        raise CheckpointError(e.errno, f"cannot write the checkpoint {path}: {why} ({e.strerror or e}); {kept}") from e
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # a truncated or foreign file: say so, never unpickle code
        raise RuntimeError(f"cannot load checkpoint {path} with weights_only=True: {e}") from e


class Checkpointer:
    """A run's stateful parts, saved and loaded together.

    ``parts`` maps names to objects with ``state_dict`` / ``load_state_dict``
    (modules, optimisers, normalisers, metrics). ``run`` says what a
    checkpoint must have been written by to fit this run (env, estimator,
    observation shape): :meth:`load` compares it before it loads anything, and
    names each difference, instead of failing on a ``state_dict`` key dump.
    Saves are atomic and load with ``weights_only=True``
    (:func:`save_checkpoint`, :func:`load_checkpoint`), with the RNG states.

    >>> import tempfile, torch
    >>> net = torch.nn.Linear(2, 2)
    >>> path = Path(tempfile.mkdtemp()) / "ckpt.pt"
    >>> _ = Checkpointer(path, {"net": net}, run={"env": "montezuma"}).save(frames=128)
    >>> Checkpointer(path, {"net": net}, run={"env": "montezuma"}).load(path)
    {'frames': 128}
    >>> Checkpointer(path, {"net": net}, run={"env": "fetch_pick_and_place"}).load(path)
    Traceback (most recent call last):
    ...
    ValueError: checkpoint ... does not fit this run: env is 'montezuma' there, 'fetch_pick_and_place' here
    """

    def __init__(self, path: str | os.PathLike, parts: dict[str, Any], *, run: dict[str, Any]):
        for name, part in parts.items():
            _check_part(name, part)
        self.path = Path(path)
        self.parts = dict(parts)
        self.run = {k: _plain(v) for k, v in run.items()}
        self._loaded: tuple[str, dict] | None = None  # (path, parts) of the checkpoint :meth:`load` read

    def save(self, **counters) -> Path:
        """Write every part, ``counters`` (frames, iteration, ...), the RNG states and ``run``."""
        state = {
            "parts": {n: p.state_dict() for n, p in self.parts.items()},
            "counters": counters,
            "run": self.run,
            "rng": rng_state(),
        }
        return save_checkpoint(state, self.path)

    def add_part(self, name: str, part: Any) -> None:
        """Add a part that exists only after :meth:`load` (the resettable
        memory lives in the collector's envs, built after the counters are
        read). After a :meth:`load`, its state comes from that checkpoint,
        which must hold it."""
        _check_part(name, part)
        self.parts[name] = part
        if self._loaded is not None:
            path, saved = self._loaded
            if name not in saved:
                raise ValueError(f"checkpoint {path} holds no {name} (it has {', '.join(saved)})")
            part.load_state_dict(saved[name])

    def load(self, path: str | os.PathLike) -> dict:
        """Check that the checkpoint at ``path`` fits this run, load every part
        and the RNG states; returns the saved counters."""
        ckpt = load_checkpoint(path)
        if "parts" not in ckpt or "run" not in ckpt:
            raise ValueError(
                f"checkpoint {path} was written by an older torchrl-adventurer (no 'parts' / 'run'); "
                "start the run afresh"
            )
        diffs = [
            f"{k} is {ckpt['run'].get(k)!r} there, {v!r} here" for k, v in self.run.items() if ckpt["run"].get(k) != v
        ]
        if diffs:
            raise ValueError(f"checkpoint {path} does not fit this run: " + "; ".join(diffs))
        missing = [n for n in self.parts if n not in ckpt["parts"]]
        if missing:
            raise ValueError(f"checkpoint {path} holds no {', '.join(missing)} (it has {', '.join(ckpt['parts'])})")
        for name, part in self.parts.items():
            part.load_state_dict(ckpt["parts"][name])
        set_rng_state(ckpt["rng"])
        self._loaded = (str(path), ckpt["parts"])
        return dict(ckpt["counters"])


def _check_part(name: str, part: Any) -> None:
    if not (hasattr(part, "state_dict") and hasattr(part, "load_state_dict")):
        raise TypeError(f"checkpoint part {name!r} ({type(part).__name__}) has no state_dict / load_state_dict")


class StopSignals:
    """Turn SIGINT and SIGTERM into a request to stop at the next batch
    boundary (:attr:`requested`), so that a run writes its checkpoint and
    exits cleanly instead of losing up to ``checkpoint_every`` iterations. A
    second SIGINT (Ctrl-C twice) raises ``KeyboardInterrupt`` at once. The
    previous handlers come back on exit. Outside the main thread, where
    Python cannot take signals, it does nothing.

    >>> with StopSignals() as stop:
    ...     os.kill(os.getpid(), signal.SIGTERM)
    ...     stop.requested
    'SIGTERM'
    """

    def __init__(self):
        self.requested: str | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum, frame) -> None:
        if signum == signal.SIGINT and self.requested == "SIGINT":
            raise KeyboardInterrupt  # the second Ctrl-C
        self.requested = signal.Signals(signum).name

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def _plain(value):
    """Lists for tuples, so a value compares equal after a save / load round trip."""
    return [_plain(v) for v in value] if isinstance(value, (tuple, list)) else value


def truncate_csv_logs(run_dir: str | os.PathLike, last_step: int) -> None:
    """Drop the CSV logger's rows logged after ``last_step`` (the checkpoint a
    run resumes from), so a resumed run logs no step twice."""
    for f in (Path(run_dir) / "csv" / "scalars").rglob("*.csv"):
        rows = [r for r in f.read_text().splitlines() if r and float(r.split(",")[0]) <= last_step]
        f.write_text("".join(r + "\n" for r in rows))
