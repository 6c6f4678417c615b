"""One run loop for every trainer: ``train-model``, ``train-agent`` and ``train-reward`` supply their state,
their step and their evaluation; the loop owns the rest, once.

The run folder (refused unless resuming, locked against a second writer), the resume-match check (one
error type, :class:`~gantree.errors.UsageError`, naming the options that differ), config.json, the metrics
log (metrics.jsonl and TensorBoard), the progress bar, SIGINT/SIGTERM (a checkpoint at a step boundary,
then a clean stop), checkpoints every few minutes and when a trainer asks, the final checkpoint, the
export, summary.json, and provenance.jsonl (the command, git revision and time of every start). Under
``torchrun`` every rank runs the loop and only rank 0 writes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

from .. import __version__
from ..configs import mismatched_options
from ..errors import UsageError, first_line
from ..files import LineLog, atomic_write_json, count_records, drop_records_after, file_digest, keep_records
from ..locks import refuse_if_held, run_lock
from ..progress import progress_bar
from ..provenance import command_line, git_revision
from .checkpoint import (
    CheckpointError,
    StopSignals,
    check_run_folder,
    load_checkpoint,
    save_checkpoint,
    tensorboard_writer,
)


@dataclass
class RunSpec:
    """What the loop needs to know about a run besides its trainer."""

    out: Path
    """The run folder."""
    command: str
    """The command that owns it (``train-agent``): names its lock."""
    kind: str
    """The checkpoint kind (``agent``, ``dynamics``, ``reward``): a checkpoint of another kind is refused."""
    config: Any
    """The resolved options (a dataclass): config.json, and what a resumed run must match."""
    unit: str
    """The records' key of training progress: ``agent_steps`` or ``iteration``."""
    unit_name: str
    """The unit in messages: ``agent step``, ``iteration``."""
    total: int
    """Train until the trainer has done this many units."""
    resume: bool = False
    """Continue from the latest checkpoint (else a new run; an existing run is refused)."""
    resume_keys: tuple[str, ...] = ()
    """Options that change what the run computes: a resumed run must have the same ones."""
    resume_defaults: dict[str, Any] = field(default_factory=dict)
    """The value of a resume key in runs saved before the option existed."""
    checkpoint_minutes: float = 10.0
    """Minutes between checkpoints (a trainer can ask for one at any step, e.g. after evaluating)."""
    keep_checkpoints: int = 2
    """Checkpoints kept in checkpoints/ (the newest)."""
    checkpoint_digits: int = 10
    """Digits of the unit count in checkpoint names (``ckpt-0000001000.pt``)."""
    progress: bool = True
    """Show a progress bar (on the writing rank); without one, a status line is printed instead every
    ``status_minutes`` (so a run under nohup is never silent)."""
    status_minutes: float = 5.0
    """Minutes between status lines when there is no progress bar."""
    tensorboard: bool = True
    """Write TensorBoard events under tensorboard/."""
    description: str = "train"
    """The progress bar's label."""
    extra_config: dict[str, Any] = field(default_factory=dict)
    """More entries of config.json (env settings, network configs, world size, ...)."""
    input_files: dict[str, Path] = field(default_factory=dict)
    """The files the run reads, by option (``{"--agent": path}``): their digests go into every checkpoint,
    and a resume refuses one whose bytes changed since (a model trained on at the same path)."""
    finish_hint: str = "pass a larger total to train on"
    """What the message for an already finished run suggests."""
    stop_note: str = ""
    """Appended to the message of a run stopped by a signal."""


@dataclass
class StepReport:
    """What one trainer step tells the loop."""

    checkpoint: bool = False
    """Write a checkpoint now (e.g. the step evaluated)."""
    postfix: dict[str, str] | None = None
    """New values to show beside the progress bar."""


class Trainable(Protocol):
    """A trainer as the run loop drives it."""

    writes: bool
    """This process writes the run's files (rank 0 under torchrun; always, alone)."""

    @property
    def done(self) -> int:
        """Units of training done (agent steps, iterations)."""
        ...

    def start(self) -> None:
        """A new run's first state (reset envs, initialise from another model, ...)."""

    def resumed(self, checkpoint: Path) -> str:
        """After ``load_state``: the line that says what a resumed run continues from."""
        ...

    def step(self, run: RunLog) -> StepReport:
        """One unit of training (records go to ``run.log``)."""
        ...

    def state(self) -> dict[str, Any]:
        """A checkpoint's contents."""
        ...

    def load_state(self, state: dict[str, Any]) -> None:
        ...

    def finish(self, run: RunLog, out: Path, seconds: float) -> dict[str, Any]:
        """After the last checkpoint (``seconds`` of training in this process): evaluate, export
        ``out``/model.pt; returns the summary (``{}`` on a rank that does not write)."""
        ...


class RunLog:
    """The records of a run: metrics.jsonl and TensorBoard scalars (on the writing rank; elsewhere
    nothing), how many records metrics.jsonl holds (a checkpoint keeps the count), and the time since
    this process started training."""

    def __init__(self, out: Path | None, spec: RunSpec, units_at_start: int, resumed: bool = False):
        self.spec = spec
        self.units_at_start = units_at_start
        self.started = time.perf_counter()
        self.metrics = LineLog(out / "metrics.jsonl") if out is not None else None
        self.records = count_records(self.metrics.path) if self.metrics is not None else 0
        self.writer = None
        if out is not None and spec.tensorboard:
            self.writer = tensorboard_writer(out, units_at_start if resumed else None)

    def seconds(self) -> float:
        """Seconds since this process started training."""
        return time.perf_counter() - self.started

    def log(self, record: dict[str, Any]) -> None:
        """Append ``record`` (it holds the unit key) to metrics.jsonl; its numbers also go to TensorBoard,
        as ``event/key`` when it names an event, else ``key``."""
        if self.metrics is None:
            return
        self.metrics.write(record)
        self.records += 1
        if self.writer is not None:
            step = record[self.spec.unit]
            prefix = f"{record['event']}/" if "event" in record else ""
            for key, value in record.items():
                if isinstance(value, int | float) and not isinstance(value, bool) and key not in (
                        self.spec.unit, "event", "frames"):
                    self.writer.add_scalar(prefix + key, value, step)

    def rewind(self, last: int) -> None:
        """Drop the records after unit ``last`` (metrics.jsonl's, TensorBoard's hidden by a purge step): a
        rollback to the checkpoint at ``last`` makes them again."""
        if self.metrics is None:
            return
        path = self.metrics.path
        self.metrics.close()
        drop_records_after(path, self.spec.unit, last)
        self.metrics = LineLog(path)
        self.records = count_records(path)
        if self.writer is not None:
            self.writer.close()
            self.writer = tensorboard_writer(path.parent, last)

    def image(self, tag: str, image, step: int) -> None:
        """A TensorBoard image (uint8 [H, W] or [C, H, W])."""
        if self.writer is not None and image is not None:
            self.writer.add_image(tag, image, step, dataformats="HW" if image.ndim == 2 else "CHW")

    def close(self) -> None:
        for handle in (self.metrics, self.writer):
            if handle is not None:
                handle.close()


@contextmanager
def run_folder(out: str | Path, command: str, resume: bool) -> Iterator[Path | None]:
    """Hold the run folder ``out`` for ``command`` (refused unless resuming, and locked); yields the
    checkpoint to resume from (``None``: a new run). A refusal touches nothing, not even a lock file."""
    try:
        check_run_folder(out, resume)
    except UsageError:
        refuse_if_held(out)  # a writer before its first checkpoint: it is named, not "no checkpoint yet"
        raise
    with run_lock(out, command):
        yield check_run_folder(out, resume)  # again, under the lock


def run_training(trainer: Trainable, spec: RunSpec, checkpoint: Path | None) -> dict[str, Any]:
    """Train ``trainer`` to ``spec.total`` from ``checkpoint`` (or from the start); returns the summary
    (also written to summary.json by the writing rank)."""
    out = Path(spec.out)
    digests = {option: file_digest(path) for option, path in spec.input_files.items()}
    if checkpoint is not None:
        finished = _resume(trainer, spec, checkpoint, digests)
        if finished is not None:
            return finished
    else:
        trainer.start()
    writes = trainer.writes
    if writes:
        config = {**asdict(spec.config), **spec.extra_config}
        atomic_write_json(out / "config.json", config, default=str)
        record_start(out, spec, trainer.done)
    run = RunLog(out if writes else None, spec, trainer.done, resumed=checkpoint is not None)
    bar = _progress_bar(spec, trainer.done) if writes and spec.progress else None
    status = StatusLines(spec, trainer.done) if writes and bar is None else None
    # A resumed run shows its last evaluation's figures until it evaluates again.
    shown: dict[str, str] | None = getattr(trainer, "resumed_postfix", None) if checkpoint is not None else None
    if shown:
        if bar is not None:
            bar.set_postfix(shown, refresh=False)
        if status is not None:
            status.postfix = dict(shown)
    saver = _Checkpoints(trainer, spec, run, digests)
    try:
        with StopSignals() as stop:
            while trainer.done < spec.total:
                report = trainer.step(run)
                due, stopping = _agree(trainer, saver.due(), stop.requested)
                if report.checkpoint or due or stopping:
                    saver.save()
                if bar is not None:
                    bar.update(trainer.done - bar.n)
                    if report.postfix:
                        bar.set_postfix(report.postfix, refresh=False)
                if status is not None:
                    status.update(trainer.done, report.postfix)
                if stopping:
                    if writes:
                        print(f"{out}: stopped by {stop.name or 'a signal'} at {spec.unit_name} {trainer.done:,}; "
                              f"checkpoint written, continue with the same command plus --resume{spec.stop_note}",
                              flush=True)
                    raise KeyboardInterrupt
        if bar is not None:
            bar.close()
            bar = None
        seconds = run.seconds()
        saver.save()
        summary = trainer.finish(run, out, seconds)
    finally:
        if bar is not None:
            bar.close()
        run.close()
    if writes:
        atomic_write_json(out / "summary.json", summary)
    return summary


def record_start(out: Path, spec: RunSpec, done: int) -> None:
    """Append to ``out``/provenance.jsonl what trains the run from ``done`` units on: the command line
    (``None`` from the Python API), the git revision, the gantree version and the UTC time (one line per
    start or resume, so a run resumed from other code says so)."""
    log = LineLog(out / "provenance.jsonl")
    try:
        log.write({spec.unit: done, "started": datetime.now(UTC).isoformat(timespec="seconds"),
                   "command": command_line(), "git_revision": git_revision(), "gantree_version": __version__})
    finally:
        log.close()


def _resume(trainer: Trainable, spec: RunSpec, checkpoint: Path, digests: dict[str, str]) -> dict[str, Any] | None:
    """Load ``checkpoint`` into ``trainer`` after checking its options and input files (``digests``) match;
    the saved summary when the run had already finished (nothing to do), else ``None``."""
    out = Path(spec.out)
    state = load_checkpoint(checkpoint, kind=spec.kind)
    saved = json.loads(state["train_config"])
    differ = mismatched_options(saved, spec.config, spec.resume_keys, spec.resume_defaults)
    if differ:
        raise UsageError(f"cannot resume {out}: options differ from the run's ({', '.join(differ)})")
    began = state.get(INPUT_DIGESTS) or {}  # none in checkpoints from before 2026-12-24: nothing to compare
    changed = [option for option, digest in digests.items() if option in began and began[option] != digest]
    if changed:
        files = ", ".join(f"{option} {spec.input_files[option]}" for option in changed)
        raise UsageError(f"cannot resume {out}: {files} changed since the run began (other bytes at the same "
                         f"path); give the file it trained with, or start a new run")
    records = state.get(METRICS_RECORDS)
    check_resume: Callable[[dict[str, Any]], None] | None = getattr(trainer, "check_resume", None)
    if check_resume is not None:  # what the options do not name (a dataset grown since), the trainer checks
        check_resume(state)
    try:
        trainer.load_state(state)
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise CheckpointError(f"{checkpoint}: mismatched or incomplete training checkpoint "
                              f"({first_line(error)})") from None
    del state
    unit = spec.unit_name
    if trainer.done >= spec.total and (out / "summary.json").exists() and (out / "model.pt").exists():
        if trainer.writes:
            print(f"{out}: run already finished at {unit} {trainer.done:,}; nothing to do ({spec.finish_hint})")
        return json.loads((out / "summary.json").read_text())
    if trainer.writes:
        if records is None or (out / "summary.json").exists():
            # A checkpoint from before 2026-12-24, or a finished run extended: its final evaluation, logged after
            # the last checkpoint, is not made again; the records by step.
            drop_records_after(out / "metrics.jsonl", spec.unit, trainer.done)
        else:  # exactly those written before it (a final evaluation logged after it is made again)
            keep_records(out / "metrics.jsonl", records)
        print(trainer.resumed(checkpoint))
    return None


INPUT_DIGESTS = "input_digests"
"""The checkpoint entry of the digests of the run's input files (:attr:`RunSpec.input_files`)."""
METRICS_RECORDS = "metrics_records"
"""The checkpoint entry of how many records metrics.jsonl held when it was saved."""


class _Checkpoints:
    """Checkpoint files of a run: written by the writing rank, every ``checkpoint_minutes`` or on demand."""

    def __init__(self, trainer: Trainable, spec: RunSpec, run: RunLog, digests: dict[str, str]):
        self.trainer, self.spec, self.run, self.digests = trainer, spec, run, digests
        self.out = Path(spec.out)
        self.last = time.monotonic()
        self.saved_at: tuple[int, int] | None = None
        """(units done, rollbacks) of the state last written: a rollback to it changed it (halved rates)."""

    def due(self) -> bool:
        return time.monotonic() - self.last > self.spec.checkpoint_minutes * 60

    def save(self) -> None:
        if self.saved_at == self._key():  # this state is on disk already
            self.last = time.monotonic()
            return
        state = {**self.trainer.state(), INPUT_DIGESTS: self.digests, METRICS_RECORDS: self.run.records}
        if self.trainer.writes:
            name = f"ckpt-{self.trainer.done:0{self.spec.checkpoint_digits}d}.pt"
            save_checkpoint(state, self.out / "checkpoints" / name, keep=self.spec.keep_checkpoints)
        checkpointed: Callable[[dict[str, Any]], None] | None = getattr(self.trainer, "checkpointed", None)
        if checkpointed is not None:
            checkpointed(state)
        self.saved_at = self._key()
        self.last = time.monotonic()

    def _key(self) -> tuple[int, int]:
        return self.trainer.done, getattr(self.trainer, "rollbacks", 0)


class StatusLines:
    """Progress without a bar: every ``spec.status_minutes`` one line on stdout, e.g. ``train gan: iteration
    1,200 of 2,000 (60.0%), 5.31 s per iteration, about 1 h 11 min left; psnr 38.10, changed 20.56``. The rate is this
    process's own (a resumed run's earlier units do not count)."""

    def __init__(self, spec: RunSpec, done: int, clock: Callable[[], float] = time.monotonic):
        self.spec, self.clock = spec, clock
        self.started = self.last = clock()
        self.done_at_start = done
        self.postfix: dict[str, str] = {}

    def update(self, done: int, postfix: dict[str, str] | None = None) -> str | None:
        """Called after every unit; returns the line when one was printed."""
        if postfix:
            self.postfix = dict(postfix)
        now = self.clock()
        if now - self.last < self.spec.status_minutes * 60:
            return None
        self.last = now
        line = self.line(done, now)
        print(line, flush=True)
        return line

    def line(self, done: int, now: float) -> str:
        spec = self.spec
        units = done - self.done_at_start
        text = f"{spec.description}: {spec.unit_name} {done:,} of {spec.total:,} ({100 * done / spec.total:.1f}%)"
        if units > 0:
            per_unit = (now - self.started) / units
            rate = f"{per_unit:.3g} s per {spec.unit_name}" if per_unit >= 1 else f"{1 / per_unit:.3g} {spec.unit_name}s/s"
            text += f", {rate}, about {_duration(per_unit * max(0, spec.total - done))} left"
        if self.postfix:
            text += "; " + ", ".join(f"{key} {value}" for key, value in self.postfix.items())
        return text


def _duration(seconds: float) -> str:
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{max(minutes, 1)} min"


def _agree(trainer: Trainable, *flags: bool) -> list[bool]:
    """Under torchrun every rank checkpoints and stops together: a flag is set if any rank sets it."""
    agree = getattr(trainer, "agree", None)
    return list(flags) if agree is None else agree(*flags)


def _progress_bar(spec: RunSpec, initial: int):
    unit = "step" if spec.unit == "agent_steps" else "it"
    return progress_bar(spec.total, spec.description, unit, initial=initial, smoothing=0.05)
