"""A run's checkpoint, all of it: what it holds, writing it atomically, loading it as data,
checking a run directory and a resume against it, and restoring a trainer from it.

A checkpoint stands on the rows of ``metrics.csv`` written before it: it records the run's
identity (its settings, seed and a run id drawn once, when the run starts) and, for each
seed's file, the number of rows and a SHA-256 digest of the header and those rows. A resume
refuses, naming the file, when the rows are missing, fewer, or not the same (another run's, or
edited), before anything in the run folder is touched."""

from __future__ import annotations

import hashlib
import io
import json
import os
import signal
import sys
import tempfile
from pathlib import Path

import torch

from torchrl_trgppo.experiments.config import ConfigError, compile_step, run_configuration
from torchrl_trgppo.experiments.envs import load_normalization_state, normalization_state
from torchrl_trgppo.experiments.metrics import truncate_csv

__all__ = [
    "CHECKPOINT",
    "CHECKPOINT_VERSION",
    "StopOnSignal",
    "check_checkpoint_matches",
    "check_rows",
    "check_run_dir",
    "load_checkpoint",
    "read_checkpoint",
    "restore_trainer",
    "rows_digest",
    "rows_record",
    "save_checkpoint",
    "trainer_state",
    "write_trainer_checkpoint",
]

CHECKPOINT = "checkpoint.pt"
# 2: records the run's configuration; 3: seed-stacked networks; 4: the run id and the rows
# of metrics.csv it stands on
CHECKPOINT_VERSION = 4


def save_checkpoint(state: dict, path: str | os.PathLike) -> Path:
    """Write ``state`` to ``path`` atomically: a temporary file in the same folder, fsync,
    then ``os.replace``, so a run killed mid-write leaves the previous checkpoint intact.
    Serialised in memory first: a write the file system refuses (disk full) then raises
    its own ``OSError`` (torch's file writer would report it as a bare RuntimeError)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(buffer.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Load a checkpoint as data (``weights_only=True``): a checkpoint file never runs code."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    return torch.load(path, map_location="cpu", weights_only=True)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def read_checkpoint(path: Path) -> dict:
    """The checkpoint at ``path``, or a ConfigError that says in one line what is wrong."""
    try:
        state = load_checkpoint(path)
    except Exception as err:  # truncated, empty, not a torch file, unsafe content...
        raise ConfigError(
            f"{path} is not a readable checkpoint ({type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else 'no detail'}); delete it to start "
            f"over."
        ) from None
    if not isinstance(state, dict) or "version" not in state:
        raise ConfigError(f"{path} is not a checkpoint of this training app.")
    if state["version"] < CHECKPOINT_VERSION or "config" not in state:
        raise ConfigError(
            f"{path} was written by an older version of this app (checkpoint version "
            f"{state['version']}, this app writes {CHECKPOINT_VERSION}); it cannot be resumed "
            f"safely: delete it to start over."
        )
    return state


def check_checkpoint_matches(cfg, path: Path) -> None:
    """A resume's settings are the checkpoint's, or a ConfigError naming each that differs;
    and its update runs as the checkpoint's did, compiled or eager (``compile``): the two
    round apart, and README promises a resume that continues exactly."""
    state = read_checkpoint(path)
    compiled = state.get("compiled")  # absent in checkpoints written before it was kept
    if compiled is not None and bool(compiled) != compile_step(cfg):
        mode = {True: "a compiled", False: "an eager"}
        raise ConfigError(
            f"resume=true with {mode[compile_step(cfg)]} update, but the checkpoint in "
            f"{path.parent} was written by {mode[bool(compiled)]} one: the two round "
            f"apart, so the run would not continue exactly as it would have. Resume with "
            f"compile={'true' if compiled else 'false'}."
        )
    saved = _flatten(json.loads(state["config"]))
    now = _flatten(json.loads(json.dumps(run_configuration(cfg))))
    diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
    if diff:

        def value(d, k):
            return repr(d[k]) if k in d else "absent"

        shown = ", ".join(
            f"{k} (checkpoint {value(saved, k)}, now {value(now, k)})" for k in diff[:6]
        )
        more = f" and {len(diff) - 6} more" if len(diff) > 6 else ""
        raise ConfigError(
            f"resume=true under another configuration than the checkpoint in {path.parent} "
            f"was written with: {shown}{more}. Resume with the run's own settings, or start "
            f"a new run in another directory."
        )


def rows_digest(path: Path, rows: int) -> str | None:
    """SHA-256 of the header and the first ``rows`` rows of the CSV file at ``path`` (None:
    the file is missing or has fewer rows)."""
    path = Path(path)
    if not path.is_file():
        return None
    with path.open("rb") as f:
        lines = f.readlines()
    if len(lines) < rows + 1:
        return None
    return hashlib.sha256(b"".join(lines[: rows + 1])).hexdigest()


def rows_record(trainer, rows: int) -> list[dict]:
    """What a checkpoint stands on: each seed's ``metrics.csv`` (relative to the run
    directory), its first ``rows`` rows' count and :func:`rows_digest`. The file is only
    appended to, so the digest can be taken whenever the checkpoint is written."""
    out = []
    for d in trainer.seed_dirs:
        path = Path(d) / "metrics.csv"
        out.append({"file": path.relative_to(trainer.run_dir).as_posix(), "rows": rows,
                    "sha256": rows_digest(path, rows)})  # fmt: skip
    return out


def check_rows(state: dict, run_dir: Path) -> None:
    """Each ``metrics.csv`` the checkpoint stands on holds its rows, or a ConfigError naming
    the file: a checkpoint copied alone, a deleted or edited row, another run's file."""
    run_dir = Path(run_dir)
    for record in state["rows"]:
        path, rows = run_dir / record["file"], int(record["rows"])
        where = (
            f"the checkpoint in {run_dir} (run {state['run_id']}, iteration "
            f"{state['iteration']}) stands on its first {rows} rows"
        )
        fix = (
            "resume only in the folder the run wrote (copy it whole), or start a new run in "
            "another hydra.run.dir."
        )
        if not path.is_file():
            raise ConfigError(f"{path} is missing: {where}; {fix}")
        if rows_digest(path, rows) is None:
            with path.open("rb") as f:
                have = max(0, sum(1 for _ in f) - 1)
            raise ConfigError(f"{path} holds {have} rows, but {where}; {fix}")
        if rows_digest(path, rows) != record["sha256"]:
            raise ConfigError(
                f"{path} does not hold the rows the checkpoint was written after ({where}, "
                f"and they differ: another run's file, or edited); {fix}"
            )


#: the files a run writes in its folder (and each seed's): none may be a folder
RUN_FILES = (CHECKPOINT, "metrics.csv", "summary.json", "learning_curve.png", "run.lock")


def check_run_folder(run_dir: Path) -> None:
    """The run folder can hold the run: not a file nor below one, creatable, writable,
    with no folder where the run writes a file (:data:`RUN_FILES`); a ConfigError naming
    the path and the cause otherwise. Checked before any environment is built."""
    run_dir = Path(run_dir)
    for p in (run_dir, *run_dir.parents):
        if p.exists():
            if not p.is_dir():
                raise ConfigError(
                    f"the run folder {run_dir} cannot be made: {p} is a file (hydra.run.dir)."
                )
            break
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=run_dir, prefix=".write-check-"):
            pass
    except OSError as err:
        raise ConfigError(
            f"the run folder {run_dir} is not writable: {err.strerror or err} "
            f"({err.filename or run_dir})."
        ) from None
    for name in RUN_FILES:
        if (run_dir / name).is_dir():
            raise ConfigError(
                f"{run_dir / name} is a folder where the run writes its {name}: remove it or "
                f"choose another hydra.run.dir."
            )


def check_run_dir(cfg, run_dir: Path) -> None:
    """A new run needs a directory without a checkpoint; a resume needs the run's own
    (and either a folder that can hold it: :func:`check_run_folder`)."""
    run_dir = Path(run_dir)
    check_run_folder(run_dir)
    if cfg.resume and not (run_dir / CHECKPOINT).is_file():
        raise ConfigError(
            f"resume=true but the run directory {run_dir} holds no {CHECKPOINT}; start a new "
            f"run without resume, or point hydra.run.dir at the run to continue."
        )
    if not cfg.resume and (run_dir / CHECKPOINT).is_file():
        # a new run here would later resume from (or overwrite) the earlier run's state
        raise ConfigError(
            f"the run directory {run_dir} holds an earlier run's {CHECKPOINT}: continue it "
            f"with resume=true, or start the new run in another hydra.run.dir (or delete "
            f"that directory)."
        )
    if cfg.resume:
        check_checkpoint_matches(cfg, run_dir / CHECKPOINT)
        check_rows(read_checkpoint(run_dir / CHECKPOINT), run_dir)


def write_trainer_checkpoint(trainer, state: dict | None = None) -> Path:
    """Write ``state`` (a :func:`trainer_state`; the trainer's own now by default) to the
    run's checkpoint with the rows of ``metrics.csv`` it stands on (:func:`rows_record`)."""
    state = trainer_state(trainer) if state is None else state
    state = {**state, "rows": rows_record(trainer, int(state["iteration"]))}
    return save_checkpoint(state, Path(trainer.run_dir) / CHECKPOINT)


def trainer_state(trainer) -> dict:
    """Everything a resume needs to go on exactly: parameters, optimiser, normalisation,
    the running episodes, generators, counters, and the run's configuration (the rows it
    stands on are added when it is written, :func:`write_trainer_checkpoint`)."""
    collector = trainer.collector
    return {
        "version": CHECKPOINT_VERSION,
        "config": json.dumps(run_configuration(trainer.cfg), sort_keys=True),
        # how the update ran: a resume runs it the same way (check_checkpoint_matches)
        "compiled": trainer.step.graph is not None,
        "run_id": trainer.run_id,
        "iteration": trainer.iteration,
        "frames": trainer.frames,
        "wall_time": trainer.wall_time,
        "loss": trainer.loss.state_dict(),
        "optimizer": trainer.optim.state_dict(),
        "normalization": [normalization_state(env) for env in collector.envs],
        "recent_returns": [
            torch.tensor(list(r), dtype=torch.float64) for r in trainer.recent_returns
        ],
        "rng": [g.get_state() for g in trainer.generators],
        # the episodes running now, to go on with them exactly (None: restart them)
        "episodes": collector.episodes() if hasattr(collector, "episodes") else None,
        "seed": int(trainer.cfg.seed),
        "total_frames": trainer.total_frames,
    }


def restore_trainer(trainer, path: Path) -> None:
    """Put ``trainer`` back in the state of the checkpoint at ``path`` (and each seed's
    ``metrics.csv`` back to its rows up to it)."""
    state = read_checkpoint(path)
    trainer.run_id = state["run_id"]
    trainer.loss.load_state_dict(state["loss"])
    trainer.optim.load_state_dict(state["optimizer"])
    trainer.iteration = int(state["iteration"])
    trainer.frames = int(state["frames"])
    trainer.wall_time = float(state["wall_time"])
    for recent, saved in zip(trainer.recent_returns, state["recent_returns"]):
        recent.extend(saved.tolist())
    for g, rng in zip(trainer.generators, state["rng"]):
        g.set_state(rng)
    collector = trainer.collector
    episodes = state.get("episodes", None)
    if episodes is not None and hasattr(collector, "restore_episodes"):
        collector.restore_episodes(episodes)  # an exact continuation
    else:
        # episodes that could not be captured (Atari, TorchRL's collectors, older
        # checkpoints) are restarted, reproducibly
        collector.set_seed([s + 7919 * trainer.iteration for s in trainer.seeds])
    # after the episodes: restoring them resets the environments, which would move
    # the running statistics
    for env, norm in zip(collector.envs, state["normalization"]):
        load_normalization_state(env, norm)
    collector.frames = trainer.frames * trainer.num_seeds
    for d in trainer.seed_dirs:
        truncate_csv(d / "metrics.csv", trainer.iteration)


class StopOnSignal:
    """SIGINT and SIGTERM ask the run to stop at its next safe point: the loop finishes the
    iteration, checkpoints it and stops (``resume=true`` goes on from there); a second
    signal stops at once (``KeyboardInterrupt``). A context manager: the previous
    handlers come back on exit. Outside the main thread it installs nothing.
    """

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.signum = None
        self.previous: dict = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def handler(self, signum, frame):
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum
        print(
            f"\n{signal.Signals(signum).name}: stopping after this iteration with a "
            f"checkpoint in {self.run_dir} (resume=true continues)",
            file=sys.stderr,
            flush=True,
        )

    def __enter__(self):
        for signum in (signal.SIGINT, signal.SIGTERM):
            try:
                self.previous[signum] = signal.signal(signum, self.handler)
            except ValueError:  # not the main thread: leave the handlers alone
                pass
        return self

    def __exit__(self, *exc):
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)
