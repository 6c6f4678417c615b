"""``gantree experiment CONFIG``: the whole pipeline for one game from a TOML file, resumable step by step.

The config file (its sections, loading and checking, the run root's layout) is
:mod:`gantree.experiment_config`. Reads top to bottom: the steps of each stage (what each needs, what it
makes, when it is complete), and :func:`run_experiment`, which skips, resumes or runs them in order.

Stages, in order (``--only`` names them): ``collect`` -> ``train-model`` (one step per model) ->
``eval-model`` (the trained and pretrained models + copy-last) -> ``figures`` (of the GAN) -> ``train-agent``
(one step per variant and seed) -> ``evaluate`` (one step per planner) -> ``plan`` (one drawn decision,
with ``[evaluate] draw``) -> ``report``.

A step is *skipped* when its output is complete, *resumed* (``resume=True`` of the underlying
function) when a run of it was stopped part way, and *run* otherwise. Derived outputs (eval-model,
figures, evaluate, report) are complete when they exist, were made with the config's settings, and
are newer than their inputs; otherwise they are made again (an evaluation asked for more games than it
played keeps its games and plays only the new ones). A run folder made with other settings
than the config's is never touched: that is an error naming the folder and the settings.

Layout of the run root ``OUT``::

    OUT/experiment.toml                     the config of the latest (non-dry) run
    OUT/data/                               collect: meta.json + episodes/
    OUT/models/<name>/                      train-model: model.pt, summary.json, checkpoints/ ...
    OUT/prediction/metrics.json             eval-model (+ metrics.md)
    OUT/figures/                            figures: figure3.png, figure4.png, rollout.gif, figures.json
    OUT/agents/<variant>-seed<k>/           train-agent: model.pt, summary.json, metrics.jsonl ...
    OUT/evaluation/<label>/evaluation.json  evaluate (+ evaluation.md); label dqn or tree-<model>-d<depth>
    OUT/plan/                               plan: plan.png, plan.json
    OUT/report.html                         report (the [report] path)

Units, as everywhere in gantree: an *agent step* is one env step (4 emulator *frames*); a model
*iteration* is one discriminator step plus one generator step on one batch of windows.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, get_args

from .configs import (
    MODEL_RESUME_DEFAULTS,
    MODEL_RESUME_MUST_MATCH,
    RESUME_DEFAULTS,
    RESUME_MUST_MATCH,
    EvaluateConfig,
    TrainAgentConfig,
    TrainModelConfig,
    mismatched_options,
)
from .errors import GantreeError, UsageError
from .experiment_config import Experiment, PlannerSpec, agent_run_config, frame_size_option, load_config
from .files import atomic_write_bytes, read_json
from .models.kinds import SHUFFLED
from .precision import resolve_bf16

Stage = Literal["collect", "train-model", "eval-model", "figures", "train-agent", "evaluate", "plan", "report"]
STAGES: tuple[str, ...] = get_args(Stage)


# --------------------------------------------------------------------------------------------
# Steps: what each needs, what it makes, whether it is complete, and how to run it
# --------------------------------------------------------------------------------------------


@dataclass
class Status:
    """What a step will do: ``skip`` (complete), ``resume`` (partial) or ``run``, and why."""

    action: Literal["skip", "resume", "run"]
    reason: str


@dataclass
class PipelineStep:
    """One unit of the pipeline (a stage, or one model / agent / planner of a stage)."""

    stage: str
    """The stage it belongs to (what ``--only`` selects)."""
    name: str
    """``train-model gan``, ``train-agent dqn-seed0``, ..."""
    inputs: list[Path]
    """Files that must exist before it runs (made by earlier steps)."""
    outputs: list[Path]
    """The files it makes that later steps read."""
    status: Callable[[], Status]
    run: Callable[[Status], None]
    depends: list[Path] = field(default_factory=list)
    """Files whose remaking makes its output stale (derived steps): with --dry-run, a step whose
    dependencies an earlier step will remake is shown as run."""


def _newer_input(outputs: list[Path], inputs: list[Path]) -> Path | None:
    """An input modified after the oldest output (so the outputs are stale), or None."""
    oldest = min(p.stat().st_mtime for p in outputs)
    return next((p for p in inputs if p.exists() and p.stat().st_mtime > oldest), None)


def _derived_status(outputs: list[Path], inputs: list[Path], recorded: dict[str, Any] | None,
                    expected: dict[str, Any]) -> Status:
    """Complete when every output exists, records the ``expected`` settings, and is newer than the inputs."""
    missing = [p for p in outputs if not p.exists()]
    if missing:
        return Status("run", f"{missing[0]} does not exist yet")
    recorded = recorded or {}
    changed = [k for k, v in expected.items() if recorded.get(k) != v]
    if changed:
        return Status("run", f"stale: made with other settings ({', '.join(changed)}); making it again")
    newer = _newer_input(outputs, inputs)
    if newer is not None:
        return Status("run", f"stale: {newer} is newer; making it again")
    return Status("skip", f"complete ({outputs[0]})")


def _run_folder_status(folder: Path, done: Callable[[dict], bool], saved_differ: Callable[[dict], list[str]],
                       source: Path) -> Status:
    """A training run folder: complete (summary.json + model.pt, target reached), partial (a checkpoint to
    resume from), or new. A folder with other settings than the config's is an error."""
    from .locks import folder_entries
    from .training.checkpoint import latest_checkpoint

    if not folder_entries(folder):  # a lock file alone is left by a run killed before it wrote anything
        return Status("run", f"new run in {folder}")
    saved = read_json(folder / "config.json")
    if not isinstance(saved, dict):
        raise GantreeError(f"{folder} exists but holds no run (no readable config.json): move it away or change "
                           f"`out` in {source}")
    differ = saved_differ(saved)
    if differ:
        raise UsageError(f"{folder} holds a run with other settings than {source} asks for ({', '.join(differ)}): "
                         f"delete it or change `out`")
    summary = read_json(folder / "summary.json")
    if isinstance(summary, dict) and (folder / "model.pt").exists() and done(summary):
        return Status("skip", f"complete ({folder / 'model.pt'})")
    checkpoint = latest_checkpoint(folder / "checkpoints")
    if checkpoint is None:
        raise GantreeError(f"{folder} holds a run stopped before its first checkpoint: delete the folder to start "
                           f"it again")
    return Status("resume", f"partial: resuming from {checkpoint.name}")


def collect_step(exp: Experiment, progress: bool) -> PipelineStep:
    from .data.collect import IDENTITY_FIELDS, RandomPolicy, dataset_meta, field_of
    from .envs import env_settings

    c = exp.config.collect
    meta_path = exp.data / "meta.json"

    def settings():
        return env_settings(exp.game, c.protocol, frame_size_option(c.frame_size))

    def status() -> Status:
        from .data.episodes import list_episode_files, read_episode_summary

        if not meta_path.exists():
            return Status("run", f"{c.steps:,} agent steps of random {exp.game} into {exp.data}")
        s = settings()
        expected, saved = dataset_meta(s, RandomPolicy(s.num_actions), exp.config.seed, c.steps), read_json(meta_path)
        differ = [k for k in IDENTITY_FIELDS if field_of(saved or {}, k) != expected.get(k)]  # as collect --resume
        if differ:
            raise UsageError(f"{exp.data} holds a dataset with other settings than {exp.source} asks for "
                             f"({', '.join(differ)}): delete it or change `out`")
        steps = sum(read_episode_summary(p)["steps"] for p in list_episode_files(exp.data))
        if steps >= c.steps:
            return Status("skip", f"complete ({meta_path}, {steps:,} agent steps)")
        return Status("resume", f"partial: {steps:,} of {c.steps:,} agent steps; collecting the rest")

    def run(st: Status) -> None:
        from .data.collect import CollectOptions, collect, default_envs

        s = settings()
        options = CollectOptions(seed=exp.config.seed, envs=c.envs or default_envs(), resume=st.action == "resume",
                                 progress=progress)
        result = collect(s, exp.data, c.steps, RandomPolicy(s.num_actions), options)
        print(f"wrote {result.episodes_written} episodes, {result.steps_written:,} agent steps "
              f"({result.total_steps:,} in all) in {result.seconds:.1f} s")

    return PipelineStep("collect", "collect", [], [meta_path], status, run)


def train_model_step(exp: Experiment, name: str, progress: bool) -> PipelineStep:
    from .training.dynamics import resolve_config

    folder = exp.model(name)

    def config(resume: bool = False) -> TrainModelConfig:
        return TrainModelConfig(data=exp.data, out=folder, model=name, preset=exp.preset,
                                iterations=exp.config.models.iterations, seed=exp.config.seed, resume=resume,
                                progress=progress)

    resolved = resolve_config(config())  # the options as the run records them (the preset's filled in)

    def status() -> Status:
        return _run_folder_status(
            folder, done=lambda summary: summary.get("iterations", 0) >= resolved.iterations,
            saved_differ=lambda saved: mismatched_options(saved, resolved, MODEL_RESUME_MUST_MATCH,
                                                          MODEL_RESUME_DEFAULTS),
            source=exp.source)

    def run(st: Status) -> None:
        from .training.dynamics import train_model

        summary = train_model(config(resume=st.action == "resume"))
        if "val/psnr" in summary:
            print(f"{name}: {summary['iterations']} iterations, validation PSNR {summary['val/psnr']:.2f} dB "
                  f"(copy-last {summary['val/psnr_copy_last']:.2f}), changed pixels {summary['val/psnr_changed']:.2f} "
                  f"dB (copy-last {summary['val/psnr_changed_copy_last']:.2f})")

    return PipelineStep("train-model", f"train-model {name}", [exp.data / "meta.json"], [folder / "model.pt"], status, run)


def eval_model_step(exp: Experiment, progress: bool) -> PipelineStep:
    from .configs import EvalModelConfig

    names = exp.model_names
    checkpoints = [exp.checkpoint(name) for name in names]
    metrics = exp.prediction / "metrics.json"

    def config(overwrite: bool = False) -> EvalModelConfig:
        return EvalModelConfig(checkpoint=checkpoints, data=exp.data, out=exp.prediction, names=list(names),
                               split="test", horizon=exp.config.models.eval_horizon,
                               windows=exp.config.models.eval_windows, seed=exp.config.seed, overwrite=overwrite,
                               action_shuffle=exp.config.models.eval_action_shuffle, progress=progress)

    def status() -> Status:
        saved = read_json(metrics) or {}
        # Results from before --action-shuffle existed were made without it; its extra rows are not models.
        recorded = {"action_shuffle": False, **((saved.get("info") or {}).get("config") or {}),
                    "models": [m for m in saved.get("models") or [] if not m.endswith(SHUFFLED)] or None}
        expected = {k: v for k, v in json.loads(json.dumps(asdict(config()), default=str)).items()
                    if k in ("checkpoint", "data", "names", "split", "horizon", "windows", "seed", "action_shuffle")}
        return _derived_status([metrics], [exp.data / "meta.json", *checkpoints], recorded,
                               {**expected, "models": [*names, "copy_last"]})

    def run(st: Status) -> None:
        from .evaluation import markdown_table, run_eval_model

        print(markdown_table(run_eval_model(config(overwrite=True))))

    inputs = [exp.data / "meta.json", *checkpoints]
    return PipelineStep("eval-model", "eval-model", inputs, [metrics], status, run, depends=inputs)


FIGURE_FILES = ("figure3.png", "figure4.png", "figure4.json", "rollout.gif", "figures.json")
FIGURE_STEPS = 30
"""Open-loop agent steps in the rollout GIF."""


def figures_step(exp: Experiment) -> PipelineStep:
    gan = exp.model("gan") / "model.pt"
    outputs = [exp.figures / name for name in FIGURE_FILES]
    expected = {"checkpoint": str(gan), "data": str(exp.data), "split": "test", "seed": exp.config.seed,
                "steps": FIGURE_STEPS}

    def status() -> Status:
        return _derived_status(outputs, [gan, exp.data / "meta.json"], read_json(exp.figures / "figures.json"),
                               expected)

    def run(st: Status) -> None:
        from .files import atomic_write_json
        from .provenance import git_revision
        from .report.figures import make_prediction_figures

        paths = make_prediction_figures(gan, exp.data, exp.figures, split="test", seed=exp.config.seed,
                                        steps=FIGURE_STEPS)
        provenance = {"command": exp.command("figures"), "git_revision": git_revision(), **expected}
        atomic_write_json(exp.figures / "figures.json", provenance)  # as `gantree figures`
        print(" ".join(str(p) for p in paths.values()))

    inputs = [gan, exp.data / "meta.json"]
    return PipelineStep("figures", "figures", inputs, outputs, status, run, depends=inputs)


def train_agent_step(exp: Experiment, variant: str, seed: int, progress: bool) -> PipelineStep:
    folder = exp.agent(variant, seed)
    gan = exp.model("gan") / "model.pt"
    inputs = [gan] if variant == "dqn+tree" else []

    def config(resume: bool = False) -> TrainAgentConfig:
        cfg = agent_run_config(exp.config, exp.game, folder, variant, seed, gan, resume, progress)
        saved = read_json(folder / "config.json")
        if cfg.bf16 is None and isinstance(saved, dict) and isinstance(saved.get("bf16"), bool):
            # auto precision: a run goes on (or stands) in the one it began in, on whichever machine
            cfg = replace(cfg, bf16=saved["bf16"])
        return cfg

    def status() -> Status:
        expected = config()
        expected = replace(expected, bf16=resolve_bf16(expected.bf16, expected.device))  # as the run resolved it
        st = _run_folder_status(
            folder, done=lambda summary: summary.get("agent_steps", 0) >= expected.agent_steps,
            saved_differ=lambda saved: mismatched_options(saved, expected, RESUME_MUST_MATCH, RESUME_DEFAULTS),
            source=exp.source)
        started = folder / "config.json"
        if st.action == "resume" and inputs and gan.exists() and gan.stat().st_mtime > started.stat().st_mtime:
            raise GantreeError(f"{folder}: its planner's model {gan} was trained further after the run started; "
                               f"resumed, it would plan over another model than it began with: move {folder} away "
                               f"to train it again")
        return st

    def run(st: Status) -> None:
        from .training.dqn import train_agent

        summary = train_agent(config(resume=st.action == "resume"))
        final = summary.get("final_eval")
        if final:
            print(f"{folder.name}: {summary['agent_steps']:,} agent steps, final raw score "
                  f"{final['score_mean']:.1f} ± {final['score_std']:.1f} over {final['episodes']} games")

    return PipelineStep("train-agent", f"train-agent {folder.name}", inputs, [folder / "model.pt"], status, run)


def _planner_dynamics(exp: Experiment, planner: PlannerSpec) -> tuple[str, list[Path]]:
    """The ``--dynamics`` of a planner (a model's checkpoint path, or copy / oracle / none) and the files it reads."""
    if planner.dynamics in exp.model_names:
        checkpoint = exp.checkpoint(planner.dynamics)
        return str(checkpoint), [checkpoint]
    return planner.dynamics, []


def evaluate_step(exp: Experiment, planner: PlannerSpec) -> PipelineStep:
    from .envs import resolve_protocol

    agent = exp.evaluation_agent
    out = exp.evaluation(planner)
    tree = planner.dynamics != "none"
    dynamics, model_files = _planner_dynamics(exp, planner)
    inputs = [agent, *model_files]
    expected = {"episodes": exp.config.evaluate.episodes, "seed": exp.config.seed, "agent_path": str(agent),
                "depth": planner.depth if tree else 0, "dynamics": dynamics if tree else None}
    # the cap the games were played with: the config's, else the protocol's, as evaluation.json records it
    expected["max_episode_steps"] = (exp.config.evaluate.max_episode_steps
                                     or resolve_protocol(exp.config.collect.protocol).max_episode_steps)
    precision = None if not model_files or exp.config.evaluate.bf16 is None else (
        "bf16" if exp.config.evaluate.bf16 else "fp32")  # a precision asked for: the games played in it

    def status() -> Status:
        recorded = read_json(out / "evaluation.json")
        wanted = dict(expected)
        if precision is not None and isinstance(recorded, dict) and "dynamics_precision" in recorded:
            wanted["dynamics_precision"] = precision  # files from before it was recorded match any
        return _derived_status([out / "evaluation.json"], inputs, recorded, wanted)

    def run(st: Status) -> None:
        from .agent_evaluation import evaluate_to_folder
        from .locks import writer_lock

        with writer_lock(out, "evaluate"):
            resume = _resumable_evaluation(out, exp.config.evaluate.episodes)
            cfg = EvaluateConfig(agent, out, exp.config.evaluate.episodes, planner=planner.planner if tree else "none",
                                 depth=planner.depth if tree else None, simulations=planner.simulations,
                                 dynamics=dynamics if tree else "copy",  # the DQN alone: no model read
                                 seed=exp.config.seed,
                                 overwrite=not resume, resume=resume,
                                 max_episode_steps=exp.config.evaluate.max_episode_steps,
                                 bf16=exp.config.evaluate.bf16 if model_files else None,  # a learned model only
                                 quiet=not sys.stderr.isatty())  # a bar only on a terminal, as the other steps
            _, line = evaluate_to_folder(cfg, command=exp.command("evaluate"), restart_stale=True)
        print(line)

    return PipelineStep("evaluate", f"evaluate {planner.label}", inputs, [out / "evaluation.json"], status, run,
                depends=inputs)


def _resumable_evaluation(out: Path, episodes: int) -> bool:
    """Whether the evaluation in ``out`` goes on from its game log rather than starting again: a stopped one
    (a log, no evaluation.json), or a finished one of fewer games than ``episodes`` whose log records its model
    files' digests (its games are kept and only the new ones played; an older log could not tell a retrained
    agent from the one it played). A log made with other settings is then started again (``restart_stale``)."""
    log = out / "episodes.jsonl"
    if not log.exists():
        return False
    if not (out / "evaluation.json").exists():
        return True
    finished = read_json(out / "evaluation.json")
    if not isinstance(finished, dict):  # unreadable: made again
        return False
    played = finished.get("episodes")
    if not (isinstance(played, int) and not isinstance(played, bool) and played < episodes):
        return False
    from .agent_evaluation import log_settings

    try:
        return "agent_sha1" in log_settings(log)
    except UsageError:
        return False


PLAN_DECISIONS = 200
"""Agent steps of the one game in which ``plan`` looks for the most contested decision."""


def plan_step(exp: Experiment, planner: PlannerSpec) -> PipelineStep:
    agent = exp.evaluation_agent
    dynamics, model_files = _planner_dynamics(exp, planner)
    inputs = [agent, *model_files]
    outputs = [exp.plan / "plan.png", exp.plan / "plan.json"]
    expected = {"agent": str(agent), "dynamics": dynamics, "depth": planner.depth, "seed": exp.config.seed}

    def status() -> Status:
        recorded = (read_json(exp.plan / "plan.json") or {}).get("info")  # draw_decision's details
        return _derived_status(outputs, inputs, recorded, expected)

    def run(st: Status) -> None:
        from .provenance import git_revision
        from .report.figures import TreeChoice, draw_decision

        drawn = draw_decision(agent, exp.plan, TreeChoice(dynamics, planner.depth), decisions=PLAN_DECISIONS,
                              seed=exp.config.seed, progress=sys.stderr.isatty(),
                              info={"command": exp.command("plan"), "git_revision": git_revision()})
        print(f"one decision of {planner.label} drawn: {drawn}")

    return PipelineStep("plan", f"plan {planner.label}", inputs, outputs, status, run, depends=inputs)


def report_step(exp: Experiment, depends: list[Path]) -> PipelineStep:
    folders = [exp.prediction, exp.figures, exp.root / "agents", exp.root / "evaluation", exp.plan]

    def present() -> list[Path]:
        return [f for f in folders if f.exists()] + exp.includes

    title = exp.config.report.title or f"gantree experiment: {exp.game} ({exp.config.scale})"

    def status() -> Status:
        from .report.html import report_settings
        from .report.scan import report_inputs

        inputs = report_inputs(present())
        if not inputs:
            raise GantreeError(f"report: nothing to report yet under {exp.root} (none of "
                               f"{', '.join(f.name for f in folders)} exists): run the other stages first")
        recorded = report_settings(exp.report)
        if recorded is None and exp.report.exists():  # [report] path names a file of the user's
            raise GantreeError(f"report: {exp.report} exists and is not a gantree report; it is not replaced "
                               f"(move it away or change [report] path in {exp.source})")
        return _derived_status([exp.report], inputs, recorded,
                               {"title": title, "sources": [str(p) for p in present()], "files": len(inputs)})

    def run(st: Status) -> None:
        from .report.html import build_report

        print(f"wrote {build_report(present(), exp.report, title=title)}")

    return PipelineStep("report", "report", exp.includes, [exp.report], status, run, depends=depends)


def plan_steps(exp: Experiment, progress: bool = False) -> list[PipelineStep]:
    """Every step of the config, in pipeline order."""
    config = exp.config
    steps = [collect_step(exp, progress)]
    steps += [train_model_step(exp, name, progress) for name in config.models.train]
    if exp.model_names:
        steps.append(eval_model_step(exp, progress))
    if "gan" in config.models.train:
        steps.append(figures_step(exp))
    steps += [train_agent_step(exp, variant, seed, progress) for seed in config.agents.seeds
              for variant in config.agents.variants]
    steps += [evaluate_step(exp, planner) for planner in config.evaluate.planners]
    steps += [plan_step(exp, planner) for planner in config.evaluate.planners if planner.label == config.evaluate.draw]
    reported = [p for step in steps if step.stage not in ("collect", "train-model") for p in step.outputs]
    steps.append(report_step(exp, depends=reported))
    return steps


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def run_experiment(config_path: str | Path, only: tuple[str, ...] | list[str] = (), dry_run: bool = False) -> int:
    """Run (or with ``dry_run`` print) the steps of ``config_path``'s pipeline, of the ``only`` stages if given."""
    exp = load_config(config_path)
    _check_out_folder(exp)
    _check_pretrained(exp)
    unknown = [s for s in only if s not in STAGES]
    if unknown:
        raise UsageError(f"--only {unknown[0]!r}: not a stage; stages are {', '.join(STAGES)}")
    everything = plan_steps(exp, progress=sys.stderr.isatty())
    steps = [s for s in everything if not only or s.stage in only]
    if not steps:
        raise UsageError(f"--only {' '.join(only)}: {exp.source} has no such step (no model, agent or planner of it)")
    inputs = _InputCheck({path: step for step in everything for path in step.outputs})
    print(f"experiment {exp.source}: {exp.game}, scale {exp.config.scale}, preset {exp.preset}, out {exp.root}")
    if dry_run:
        _print_plan(steps, inputs)
        return 0
    will_exist: set[Path] = set()  # every input must exist or be made by an earlier step: checked before anything runs
    for step in steps:
        problem = inputs.missing(step, will_exist)
        if problem is not None:
            raise GantreeError(problem)
        will_exist |= set(step.outputs)
    exp.root.mkdir(parents=True, exist_ok=True)

    def record_config() -> None:  # the config that made the outputs: written once a step of it is accepted
        if exp.source.resolve() != (exp.root / "experiment.toml").resolve():
            atomic_write_bytes(exp.root / "experiment.toml", exp.source.read_bytes())

    started_all = time.perf_counter()
    for k, step in enumerate(steps, 1):
        prefix = f"[experiment {k}/{len(steps)}] {step.name}"
        problem = inputs.missing(step, set())
        if problem is not None:
            raise GantreeError(problem)
        status = step.status()
        if status.action == "skip":
            print(f"{prefix} skipped: {status.reason}", flush=True)
            continue
        print(f"\n{prefix}: {status.reason}", flush=True)
        record_config()
        started = time.perf_counter()
        step.run(status)
        print(f"{prefix} done in {time.perf_counter() - started:.1f} s", flush=True)
    record_config()
    print(f"experiment done in {time.perf_counter() - started_all:.1f} s; report: {exp.report}")
    return 0


def _check_out_folder(exp: Experiment) -> None:
    """``out`` is this experiment's folder or a new one: not a file, not another command's output."""
    root = exp.root
    if root.exists() and not root.is_dir():
        raise UsageError(f"{exp.source}: out {root} is a file, not a folder")
    source = exp.source.resolve()
    held = [p for p in root.iterdir() if not p.name.startswith(".") and p.resolve() != source] if root.is_dir() else []
    if held and not (root / "experiment.toml").exists():
        raise UsageError(f"{exp.source}: out {root} is not empty and holds no experiment (no experiment.toml): "
                         "choose a new folder")


def _check_pretrained(exp: Experiment) -> None:
    """Each ``pretrained`` file of the config that exists is a checkpoint of its kind and of the config's game
    (checked before any step runs, and in a dry run)."""
    from .checkpoints import checkpoint_game, load_checkpoint  # here: it imports torch

    config = exp.config
    files = [(f"[models] pretrained {m.name!r}", exp.checkpoint(m.name), "dynamics", "a model")
             for m in config.models.pretrained]
    if config.agents.pretrained:
        files.append(("[agents] pretrained", exp.evaluation_agent, "agent", "an agent"))
    for key, path, kind, what in files:
        if not path.is_file():
            continue  # a missing input is reported with the step that reads it
        try:
            state = load_checkpoint(path, kind=kind)
        except GantreeError as error:
            raise UsageError(f"{exp.source}: {key}: {error}") from None
        game = checkpoint_game(state)
        if game is not None and game != exp.game:
            raise UsageError(f"{exp.source}: {key} {path} is {what} of {game}, the config's game is {exp.game}")


@dataclass
class _InputCheck:
    """Which step makes each output of the pipeline, to say what a missing input needs."""

    made_by: dict[Path, PipelineStep]

    def missing(self, step: PipelineStep, will_exist: set[Path]) -> str | None:
        """The first input of ``step`` that neither exists nor is in ``will_exist``, as an error message."""
        path = next((p for p in step.inputs if not p.exists() and p not in will_exist), None)
        if path is None:
            return None
        producer = self.made_by.get(path)
        how = f"; the {producer.name} step makes it (--only {producer.stage})" if producer else ""
        return f"{step.name}: {path} is missing{how}"


def _print_plan(steps: list[PipelineStep], inputs: _InputCheck) -> None:
    """``--dry-run``: each step's action (skip, resume, run, blocked, fails) and why."""
    will_exist: set[Path] = set()
    total = len(steps)
    for k, step in enumerate(steps, 1):
        problem = inputs.missing(step, will_exist)
        if problem is not None:
            line = f"blocked: {problem}"
        elif any(p in will_exist for p in step.depends):
            line = "run: the steps above (re)make its inputs"
            will_exist |= set(step.outputs)
        else:
            try:
                status = step.status()
            except GantreeError as error:
                line = f"fails: {error}"
            else:
                line = f"{status.action}: {status.reason}"
                if status.action != "skip":
                    will_exist |= set(step.outputs)
        print(f"{f'[experiment {k}/{total}]':<{len(str(total)) * 2 + 14}} {step.name:28s} {line}")
