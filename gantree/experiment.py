"""``gantree experiment CONFIG``: the whole pipeline for one game from a TOML file, resumable step by step.

Reads top to bottom: the config sections (one dataclass each; every field is a TOML key and every key
is read by the code), loading and checking a file, the run root's layout, the steps of each stage
(what each needs, what it makes, when it is complete), and :func:`run_experiment`, which skips, resumes
or runs them in order.

Stages, in order (``--only`` names them): ``collect`` -> ``train-model`` (one step per model) ->
``eval-model`` (all trained models + copy-last) -> ``figures`` (of the GAN) -> ``train-agent`` (one step
per variant and seed) -> ``evaluate`` (one step per planner) -> ``report``.

A step is *skipped* when its output is complete, *resumed* (``resume=True`` of the underlying
function) when a run of it was stopped part way, and *run* otherwise. Derived outputs (eval-model,
figures, evaluate, report) are complete when they exist, were made with the config's settings, and
are newer than their inputs; otherwise they are made again. A run folder made with other settings
than the config's is never touched: that is an error naming the folder and the settings.

Layout of the run root ``OUT``::

    OUT/experiment.toml                     the config of the latest (non-dry) run
    OUT/data/                               collect: meta.json + episodes/
    OUT/models/<name>/                      train-model: model.pt, summary.json, checkpoints/ ...
    OUT/prediction/metrics.json             eval-model (+ metrics.md)
    OUT/figures/                            figures: figure3.png, figure4.png, rollout.gif, figures.json
    OUT/agents/<variant>-seed<k>/           train-agent: model.pt, summary.json, metrics.jsonl ...
    OUT/evaluation/<label>/evaluation.json  evaluate (+ evaluation.md); label dqn or tree-<model>-d<depth>
    OUT/report.html                         report (the [report] path)

Units, as everywhere in gantree: an *agent step* is one env step (4 emulator *frames*); a model
*iteration* is one discriminator step plus one generator step on one batch of windows.
"""

from __future__ import annotations

import difflib
import json
import re
import shutil
import sys
import time
import tomllib
import types
from collections.abc import Callable
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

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
from .models.kinds import ModelKindName
from .planning.registry import PlannerName, planner_entry
from .precision import resolve_bf16

Stage = Literal["collect", "train-model", "eval-model", "figures", "train-agent", "evaluate", "report"]
STAGES: tuple[str, ...] = get_args(Stage)


def _agent_default(name: str) -> Any:
    """The default of a ``gantree train-agent`` option: an omitted [agents] key behaves like the CLI's."""
    return TrainAgentConfig.__dataclass_fields__[name].default


# --------------------------------------------------------------------------------------------
# The config file: one dataclass per section
# --------------------------------------------------------------------------------------------


@dataclass
class CollectSection:
    """``[collect]``: random-policy rollouts (the paper's Algorithm 1, line 1) into OUT/data."""

    steps: int = 120_000
    """Agent steps in the finished dataset (1 agent step = 4 emulator frames)."""
    protocol: Literal["paper", "machado"] = "paper"
    """Emulator protocol of the data and of the agents: paper (frameskip 4, no sticky actions) or machado
    (frameskip 4, sticky actions 0.25)."""
    frame_size: int | str = 84
    """Frame size of the data and of the agents (the tree's model must see the agent's frames): N (NxN),
    "HxW" or "full" (210x160). Gray frames."""
    envs: int = 0
    """Worker processes playing episodes in parallel; 0 = one per core. The dataset does not depend on it."""


@dataclass
class ModelsSection:
    """``[models]``: dynamics models trained on OUT/data into OUT/models/<name>, then scored by eval-model."""

    train: list[ModelKindName] = field(default_factory=lambda: ["gan", "l2"])
    """Models to train: gan (the action-conditional GAN), mathieu (the same without actions), l2 (G with
    L2 + GDL only), oh (Oh et al. 2015). The GAN is the one the figures and the dqn+tree agents use."""
    preset: Literal["cpu", "fast", "paper", "tiny"] | None = None
    """Network size and training defaults (see ``gantree train-model --preset``); default: the top-level scale."""
    iterations: int | None = None
    """Training iterations of each model (one D step + one G step on one batch each); default: the preset's."""
    eval_horizon: int = 10
    """eval-model: open-loop steps; metrics are reported at horizons 1..eval_horizon."""
    eval_windows: int = 1000
    """eval-model: windows of the test split scored (a fixed random subset by the top-level seed); 0 = all."""


@dataclass
class AgentsSection:
    """``[agents]``: DQN runs in OUT/agents/<variant>-seed<k>, one per variant and seed. Omitted keys take
    ``gantree train-agent``'s defaults."""

    variants: list[Literal["dqn", "dqn+tree", "dqn+oracle-tree"]] = field(default_factory=lambda: ["dqn", "dqn+tree"])
    """dqn: the DQN alone; dqn+tree: the tree over the trained GAN picks the greedy actions (the paper's
    DQN + tree); dqn+oracle-tree: the tree over the real emulator (an upper bound, not a learned model)."""
    seeds: list[int] = field(default_factory=lambda: [0])
    """One run of each variant per seed (weights, exploration, replay sampling, envs)."""
    agent_steps: int = _agent_default("agent_steps")
    """Training length of each run in agent steps (1 agent step = 4 frames)."""
    depth: int = 1
    """Tree depth d of the dqn+tree and dqn+oracle-tree variants (the paper used 1)."""
    n_step: int = _agent_default("n_step")
    """Bootstrap after this many agent steps (n-step returns; 1 is Nature DQN)."""
    learning_starts_agent_steps: int = _agent_default("learning_starts_agent_steps")
    """Agent steps of experience before the first gradient step."""
    buffer_agent_steps: int = _agent_default("buffer_agent_steps")
    """Replay capacity in agent steps (7,064 bytes each at 84x84: 1M = 7.06 GB)."""
    epsilon_fraction: float = _agent_default("epsilon_fraction")
    """Fraction of agent_steps over which exploration epsilon decays linearly from 1 to 0.01."""
    eval_every_agent_steps: int = _agent_default("eval_every_agent_steps")
    """Evaluate (full games, raw scores) every this many agent steps, and at the end; 0: only at the end.
    These evaluations are the learning curves of the report."""
    eval_episodes: int = _agent_default("eval_episodes")
    """Full games per evaluation during training."""


@dataclass
class PlannerSpec:
    """One entry of ``[evaluate] planners``, e.g. ``{ dynamics = "gan", depth = 2 }``."""

    dynamics: str
    """none (the DQN alone), copy (copy-last-frame), oracle (the real emulator), or a model of [models] train."""
    depth: int = 1
    """Tree depth d, MCTS's maximum depth (not given with dynamics = "none")."""
    planner: PlannerName = "tree"
    """The planner over the dynamics (gantree.planning.PLANNERS): tree or mcts."""
    simulations: int | None = None
    """With planner = "mcts": simulations per decision (default 64)."""

    @property
    def label(self) -> str:
        """The folder name under OUT/evaluation: ``dqn``, ``tree-<dynamics>-d<depth>`` or
        ``mcts-<dynamics>-d<depth>[-s<simulations>]``."""
        if self.dynamics == "none":
            return "dqn"
        budget = f"-s{self.simulations}" if self.simulations is not None else ""
        return f"{self.planner}-{self.dynamics}-d{self.depth}{budget}"


def _default_planners() -> list[PlannerSpec]:
    return [PlannerSpec("none"), PlannerSpec("gan"), PlannerSpec("copy"), PlannerSpec("oracle")]


@dataclass
class EvaluateSection:
    """``[evaluate]``: full games with the first seed's ``dqn`` agent, alone and planning; OUT/evaluation/<label>."""

    episodes: int = 10
    """Full games per planner (raw scores; episode k starts from env seed = top-level seed + k)."""
    planners: list[PlannerSpec] = field(default_factory=_default_planners)
    """The planners to evaluate with, e.g. ``[{ dynamics = "none" }, { dynamics = "gan", depth = 1 }]``."""


@dataclass
class ReportSection:
    """``[report]``: the HTML page of everything above."""

    path: str | None = None
    """The HTML file; default OUT/report.html. ``~`` is expanded, a relative path is from the current folder."""
    title: str | None = None
    """Page title; default "gantree experiment: <game> (<scale>)"."""


@dataclass
class ExperimentConfig:
    """A whole ``gantree experiment`` config: top-level keys, then one table per section."""

    game: str
    """Game: short name (pong, breakout, ms_pacman, beam_rider, ...) or an ALE id."""
    scale: Literal["cpu", "paper"] = "cpu"
    """cpu: sized for a 2-core CPU; paper: the paper's sizes, for a GPU. Sets the default [models] preset,
    `out` and the report title."""
    out: str | None = None
    """Run root; default ~/gantree-runs/experiments/<game>-<scale>. ``~`` is expanded, a relative path is
    from the current folder."""
    seed: int = 0
    """Seeds the collection, the models' training, eval-model's windows, the figures' episode and the
    evaluate stage's games (the agents have [agents] seeds)."""
    collect: CollectSection = field(default_factory=CollectSection)
    models: ModelsSection = field(default_factory=ModelsSection)
    agents: AgentsSection = field(default_factory=AgentsSection)
    evaluate: EvaluateSection = field(default_factory=EvaluateSection)
    report: ReportSection = field(default_factory=ReportSection)


# --------------------------------------------------------------------------------------------
# Loading: TOML -> dataclasses, checking keys and types, then the values
# --------------------------------------------------------------------------------------------


def _describe(hint: Any) -> str:
    """What a type hint accepts, in words: ``a list of integers``, ``one of 'cpu', 'paper'``."""
    origin = get_origin(hint)
    if hint is bool:
        return "true or false"
    if hint is int:
        return "an integer"
    if hint is float:
        return "a number"
    if hint is str:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(repr(v) for v in get_args(hint))
    if origin is list:
        inner = _describe(get_args(hint)[0])
        for article in ("an ", "a "):
            if inner.startswith(article):
                return f"a list of {inner[len(article):]}s"
        return f"a list, each {inner}"
    if origin in (Union, types.UnionType):
        return " or ".join(_describe(a) for a in get_args(hint) if a is not type(None))
    if is_dataclass(hint):
        return "a table"
    return str(hint)


def _matches(value: Any, hint: Any) -> bool:
    origin = get_origin(hint)
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is Literal:
        return isinstance(value, str) and value in get_args(hint)
    if origin is list:
        return isinstance(value, list) and all(_matches(v, get_args(hint)[0]) for v in value)
    if origin in (Union, types.UnionType):
        return any(_matches(value, a) for a in get_args(hint) if a is not type(None))
    raise TypeError(f"unsupported config type {hint}")  # pragma: no cover - a field of a new type


def _unknown(key: str, known: list[str], what: str) -> str:
    close = difflib.get_close_matches(key, known, n=1)
    return f"unknown {what} {key!r}" + (f" (did you mean {close[0]!r}?)" if close else f"; known: {', '.join(known)}")


def _parse(cls: type, table: dict[str, Any], where: str) -> Any:
    """A dataclass from a TOML table; ``where`` (``[agents] ``) prefixes every error."""
    hints = get_type_hints(cls)
    known = [f.name for f in fields(cls)]
    for key in table:
        if key not in known:
            what = "section" if cls is ExperimentConfig and isinstance(table[key], dict) else "key"
            raise UsageError(f"{where}{_unknown(key, known, what)}")
    values: dict[str, Any] = {}
    for f in fields(cls):
        hint = hints[f.name]
        if f.name not in table:
            if f.default is MISSING and f.default_factory is MISSING:
                raise UsageError(f"{where}missing key {f.name!r}")
            continue
        value = table[f.name]
        if is_dataclass(hint):  # a section
            if not isinstance(value, dict):
                raise UsageError(f"{f.name} must be a table ([{f.name}]), got {value!r}")
            values[f.name] = _parse(hint, value, f"[{f.name}] ")
        elif hint == list[PlannerSpec]:
            if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
                raise UsageError(f"{where}{f.name} must be a list of tables like {{ dynamics = \"gan\", depth = 1 }}")
            values[f.name] = [_parse(PlannerSpec, v, f"{where}{f.name}[{k}] ") for k, v in enumerate(value)]
            for k, (v, spec) in enumerate(zip(value, values[f.name])):
                if spec.dynamics == "none" and "depth" in v:
                    raise UsageError(f"{where}{f.name}[{k}]: depth has no meaning with dynamics = \"none\" (no tree)")
        elif not _matches(value, hint):
            if get_origin(hint) is list and isinstance(value, list):  # name the element that is wrong
                item = next(v for v in value if not _matches(v, get_args(hint)[0]))
                raise UsageError(f"{where}{f.name}: {item!r} is not {_describe(get_args(hint)[0])}")
            raise UsageError(f"{where}{f.name} must be {_describe(hint)}, got {value!r}")
        else:
            values[f.name] = value
    return cls(**values)


@dataclass
class Experiment:
    """A loaded, checked config and where its outputs go."""

    config: ExperimentConfig
    source: Path
    """The config file."""
    root: Path
    """OUT, the run root (absolute)."""
    game: str
    """The ROM id of the config's game (``ms_pacman`` for ``MsPacman``)."""
    preset: str
    """The models' preset: [models] preset, else the scale."""

    # --- the layout ------------------------------------------------------------------------
    @property
    def data(self) -> Path:
        return self.root / "data"

    def model(self, name: str) -> Path:
        return self.root / "models" / name

    @property
    def prediction(self) -> Path:
        return self.root / "prediction"

    @property
    def figures(self) -> Path:
        return self.root / "figures"

    def agent(self, variant: str, seed: int) -> Path:
        return self.root / "agents" / f"{variant}-seed{seed}"

    def evaluation(self, planner: PlannerSpec) -> Path:
        return self.root / "evaluation" / planner.label

    @property
    def report(self) -> Path:
        path = self.config.report.path
        return Path(path).expanduser().absolute() if path else self.root / "report.html"

    def command(self, stage: str) -> str:
        """The command that redoes one stage: the provenance recorded in its outputs."""
        return f"gantree experiment {self.source} --only {stage}"


def _checked(where: str, check: Callable[[], Any]) -> Any:
    """Run a validation, prefixing its UsageError with the section or key it is about, and naming
    options as the config's keys (``--n-step`` -> ``n_step``)."""
    try:
        return check()
    except UsageError as error:
        message = re.sub(r"--([a-z][a-z-]*)", lambda m: m.group(1).replace("-", "_"), str(error))
        raise UsageError(f"{where}: {message}") from None


def load_config(path: str | Path) -> Experiment:
    """Read and check a config file; every problem is a one-line ``UsageError`` naming the file and key."""
    from .envs import env_settings, resolve_game
    from .training.dqn import resolve_config as resolve_agent
    from .training.dynamics import resolve_config as resolve_model

    source = Path(path)
    try:
        with open(source, "rb") as handle:
            table = tomllib.load(handle)
    except FileNotFoundError:
        raise UsageError(f"{source}: no such config file") from None
    except OSError as error:
        raise UsageError(f"{source}: cannot read it ({error.strerror})") from None
    except tomllib.TOMLDecodeError as error:
        raise UsageError(f"{source}: not valid TOML ({error})") from None
    try:
        config: ExperimentConfig = _parse(ExperimentConfig, table, "")
        game = _checked("game", lambda: resolve_game(config.game))
        collect, models, agents, evaluate = config.collect, config.models, config.agents, config.evaluate
        # [collect]
        _checked("[collect] frame_size", lambda: env_settings(game, collect.protocol, _frame_size(collect.frame_size)))
        if not 1 <= collect.steps <= 100_000_000:
            raise UsageError(f"[collect] steps must be in 1..100,000,000, got {collect.steps}")
        if not 0 <= collect.envs <= 256:
            raise UsageError(f"[collect] envs must be in 0..256 (0 = one per core), got {collect.envs}")
        # [models]
        preset = models.preset or config.scale
        if len(set(models.train)) != len(models.train):
            raise UsageError(f"[models] train lists a model twice: {models.train}")
        for name in models.train:
            _checked(f"[models] ({name})", lambda name=name: resolve_model(TrainModelConfig(
                data=Path("."), out=Path("."), model=name, preset=preset, iterations=models.iterations)))
        if not 1 <= models.eval_horizon <= 100:
            raise UsageError(f"[models] eval_horizon must be in 1..100, got {models.eval_horizon}")
        if models.eval_windows < 0:
            raise UsageError(f"[models] eval_windows must be >= 0 (0 = all), got {models.eval_windows}")
        # [agents]
        if len(set(agents.variants)) != len(agents.variants) or len(set(agents.seeds)) != len(agents.seeds):
            raise UsageError(f"[agents] variants and seeds must not repeat: {agents.variants}, {agents.seeds}")
        if agents.variants and not agents.seeds:
            raise UsageError("[agents] seeds is empty: give at least one seed, or no variants")
        if any(s < 0 for s in agents.seeds):
            raise UsageError(f"[agents] seeds must be >= 0, got {agents.seeds}")
        if "dqn+tree" in agents.variants and "gan" not in models.train:
            raise UsageError("[agents] variants: dqn+tree plans over the trained GAN, but [models] train has no gan")
        if agents.learning_starts_agent_steps >= agents.agent_steps:
            raise UsageError(f"[agents] learning_starts_agent_steps ({agents.learning_starts_agent_steps}) must be "
                             f"below agent_steps ({agents.agent_steps}), or the agents never learn")
        _checked("[agents]", lambda: resolve_agent(_agent_config(config, game, Path("."), "dqn", 0, None)))
        if not 1 <= agents.depth <= 10:
            raise UsageError(f"[agents] depth must be in 1..10, got {agents.depth}")
        # [evaluate]
        if evaluate.episodes < 1:
            raise UsageError(f"[evaluate] episodes must be >= 1, got {evaluate.episodes}")
        choices = ["none", "copy", "oracle", *models.train]
        for k, planner in enumerate(evaluate.planners):
            if planner.dynamics not in choices:
                raise UsageError(f"[evaluate] planners[{k}] dynamics: {planner.dynamics!r} is not one of "
                                 f"{', '.join(choices)} (the models are those of [models] train)")
            if not 1 <= planner.depth <= 10:
                raise UsageError(f"[evaluate] planners[{k}] depth must be in 1..10, got {planner.depth}")
            if planner.dynamics != "none" and not planner_entry(planner.planner).needs_model:
                raise UsageError(f"[evaluate] planners[{k}] planner {planner.planner!r} plans over no dynamics")
        labels = [p.label for p in evaluate.planners]
        if len(set(labels)) != len(labels):
            raise UsageError(f"[evaluate] planners lists one planner twice: {labels}")
        if evaluate.planners and not ("dqn" in agents.variants and agents.seeds):
            raise UsageError("[evaluate] planners evaluate the first seed's dqn agent, but [agents] variants has no dqn "
                             "(add it, or set planners = [])")
    except UsageError as error:
        raise UsageError(f"{source}: {error}") from None
    root = Path(config.out or f"~/gantree-runs/experiments/{game}-{config.scale}").expanduser().absolute()
    return Experiment(config=config, source=source, root=root, game=game, preset=preset)


def _frame_size(value: int | str) -> int | tuple[int, int] | str:
    from .envs import parse_frame_size

    return parse_frame_size(str(value))


def _agent_config(config: ExperimentConfig, game: str, out: Path, variant: str, seed: int,
                  gan: Path | None, resume: bool = False, progress: bool = False) -> TrainAgentConfig:
    """The ``gantree train-agent`` options of one [agents] run."""
    agents = config.agents
    planner, dynamics = {"dqn": ("none", "copy"), "dqn+tree": ("tree", str(gan)),
                         "dqn+oracle-tree": ("tree", "oracle")}[variant]
    return TrainAgentConfig(
        out=out, game=game, protocol=config.collect.protocol, seed=seed, agent_steps=agents.agent_steps,
        frame_size=str(config.collect.frame_size), buffer_agent_steps=agents.buffer_agent_steps,
        learning_starts_agent_steps=agents.learning_starts_agent_steps, epsilon_fraction=agents.epsilon_fraction,
        n_step=agents.n_step, eval_every_agent_steps=agents.eval_every_agent_steps,
        eval_episodes=agents.eval_episodes, planner=planner, depth=agents.depth, dynamics=dynamics,
        resume=resume, progress=progress)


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


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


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
    saved = _read_json(folder / "config.json")
    if not isinstance(saved, dict):
        raise GantreeError(f"{folder} exists but holds no run (no readable config.json): move it away or change "
                           f"`out` in {source}")
    differ = saved_differ(saved)
    if differ:
        raise UsageError(f"{folder} holds a run with other settings than {source} asks for ({', '.join(differ)}): "
                         f"delete it or change `out`")
    summary = _read_json(folder / "summary.json")
    if isinstance(summary, dict) and (folder / "model.pt").exists() and done(summary):
        return Status("skip", f"complete ({folder / 'model.pt'})")
    checkpoint = latest_checkpoint(folder / "checkpoints")
    if checkpoint is None:
        raise GantreeError(f"{folder} holds a run stopped before its first checkpoint: delete the folder to start "
                           f"it again")
    return Status("resume", f"partial: resuming from {checkpoint.name}")


def collect_step(exp: Experiment, progress: bool) -> PipelineStep:
    from .data.collect import IDENTITY_FIELDS, RandomPolicy, dataset_meta
    from .envs import env_settings

    c = exp.config.collect
    meta_path = exp.data / "meta.json"

    def settings():
        return env_settings(exp.game, c.protocol, _frame_size(c.frame_size))

    def status() -> Status:
        from .data.episodes import list_episode_files, read_episode_summary

        if not meta_path.exists():
            return Status("run", f"{c.steps:,} agent steps of random {exp.game} into {exp.data}")
        s = settings()
        expected, saved = dataset_meta(s, RandomPolicy(s.num_actions), exp.config.seed, c.steps), _read_json(meta_path)
        differ = [k for k in IDENTITY_FIELDS if (saved or {}).get(k) != expected.get(k)]
        if differ:
            raise UsageError(f"{exp.data} holds a dataset with other settings than {exp.source} asks for "
                             f"({', '.join(differ)}): delete it or change `out`")
        steps = sum(read_episode_summary(p)["steps"] for p in list_episode_files(exp.data))
        if steps >= c.steps:
            return Status("skip", f"complete ({meta_path}, {steps:,} agent steps)")
        return Status("resume", f"partial: {steps:,} of {c.steps:,} agent steps; collecting the rest")

    def run(st: Status) -> None:
        from .data.collect import collect, default_envs

        s = settings()
        result = collect(s, exp.data, c.steps, RandomPolicy(s.num_actions), exp.config.seed,
                         c.envs or default_envs(), resume=st.action == "resume", progress=progress)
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

    names = exp.config.models.train
    checkpoints = [exp.model(name) / "model.pt" for name in names]
    metrics = exp.prediction / "metrics.json"

    def config(overwrite: bool = False) -> EvalModelConfig:
        return EvalModelConfig(checkpoint=checkpoints, data=exp.data, out=exp.prediction, names=list(names),
                               split="test", horizon=exp.config.models.eval_horizon,
                               windows=exp.config.models.eval_windows, seed=exp.config.seed, overwrite=overwrite,
                               progress=progress)

    def status() -> Status:
        saved = _read_json(metrics) or {}
        recorded = dict(((saved.get("info") or {}).get("config") or {}), models=saved.get("models"))
        expected = {k: v for k, v in json.loads(json.dumps(asdict(config()), default=str)).items()
                    if k in ("checkpoint", "data", "names", "split", "horizon", "windows", "seed")}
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
        return _derived_status(outputs, [gan, exp.data / "meta.json"], _read_json(exp.figures / "figures.json"),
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
        return _agent_config(exp.config, exp.game, folder, variant, seed, gan, resume, progress)

    def status() -> Status:
        expected = config()
        expected = replace(expected, bf16=resolve_bf16(expected.bf16, expected.device))  # as the run resolved it
        return _run_folder_status(
            folder, done=lambda summary: summary.get("agent_steps", 0) >= expected.agent_steps,
            saved_differ=lambda saved: mismatched_options(saved, expected, RESUME_MUST_MATCH, RESUME_DEFAULTS),
            source=exp.source)

    def run(st: Status) -> None:
        from .training.dqn import train_agent

        summary = train_agent(config(resume=st.action == "resume"))
        final = summary.get("final_eval")
        if final:
            print(f"{folder.name}: {summary['agent_steps']:,} agent steps, final raw score "
                  f"{final['score_mean']:.1f} ± {final['score_std']:.1f} over {final['episodes']} games")

    return PipelineStep("train-agent", f"train-agent {folder.name}", inputs, [folder / "model.pt"], status, run)


def evaluate_step(exp: Experiment, planner: PlannerSpec) -> PipelineStep:
    agent = exp.agent("dqn", exp.config.agents.seeds[0]) / "model.pt"
    out = exp.evaluation(planner)
    tree = planner.dynamics != "none"
    trained = planner.dynamics in exp.config.models.train
    dynamics = str(exp.model(planner.dynamics) / "model.pt") if trained else planner.dynamics
    inputs = [agent] + ([Path(dynamics)] if trained else [])
    expected = {"episodes": exp.config.evaluate.episodes, "seed": exp.config.seed, "agent_path": str(agent),
                "depth": planner.depth if tree else 0, "dynamics": dynamics if tree else None}

    def status() -> Status:
        return _derived_status([out / "evaluation.json"], inputs, _read_json(out / "evaluation.json"), expected)

    def run(st: Status) -> None:
        from .agent_evaluation import evaluate_to_folder
        from .locks import writer_lock

        with writer_lock(out, "evaluate"):
            partial = (out / "episodes.jsonl").exists() and not (out / "evaluation.json").exists()
            cfg = EvaluateConfig(agent, out, exp.config.evaluate.episodes, planner.planner if tree else "none",
                                 planner.depth, planner.simulations, dynamics, seed=exp.config.seed,
                                 overwrite=not partial, resume=partial)
            _, line = evaluate_to_folder(cfg, command=exp.command("evaluate"))
        print(line)

    return PipelineStep("evaluate", f"evaluate {planner.label}", inputs, [out / "evaluation.json"], status, run,
                depends=inputs)


REPORT_INPUT_NAMES = {"metrics.json", "metrics.jsonl", "config.json", "summary.json", "evaluation.json",
                      "figure3.png", "figure4.png", "figure4.json", "rollout.gif", "plan.png", "plan.json"}
"""The files ``gantree report`` reads: a report older than any of them is stale."""


def report_step(exp: Experiment, depends: list[Path]) -> PipelineStep:
    folders = [exp.prediction, exp.figures, exp.root / "agents", exp.root / "evaluation"]

    def present() -> list[Path]:
        return [f for f in folders if f.exists()]

    def status() -> Status:
        inputs = [p for folder in present() for p in folder.rglob("*") if p.name in REPORT_INPUT_NAMES]
        if not inputs:
            raise GantreeError(f"report: nothing to report yet under {exp.root} (none of "
                               f"{', '.join(f.name for f in folders)} exists): run the other stages first")
        return _derived_status([exp.report], inputs, {}, {})

    def run(st: Status) -> None:
        from .report.html import build_report

        title = exp.config.report.title or f"gantree experiment: {exp.game} ({exp.config.scale})"
        print(f"wrote {build_report(present(), exp.report, title=title)}")

    return PipelineStep("report", "report", [], [exp.report], status, run, depends=depends)


def plan_steps(exp: Experiment, progress: bool = False) -> list[PipelineStep]:
    """Every step of the config, in pipeline order."""
    config = exp.config
    steps = [collect_step(exp, progress)]
    steps += [train_model_step(exp, name, progress) for name in config.models.train]
    if config.models.train:
        steps.append(eval_model_step(exp, progress))
    if "gan" in config.models.train:
        steps.append(figures_step(exp))
    steps += [train_agent_step(exp, variant, seed, progress) for seed in config.agents.seeds
              for variant in config.agents.variants]
    steps += [evaluate_step(exp, planner) for planner in config.evaluate.planners]
    reported = [p for step in steps if step.stage not in ("collect", "train-model") for p in step.outputs]
    steps.append(report_step(exp, depends=reported))
    return steps


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def run_experiment(config_path: str | Path, only: tuple[str, ...] | list[str] = (), dry_run: bool = False) -> int:
    """Run (or with ``dry_run`` print) the steps of ``config_path``'s pipeline, of the ``only`` stages if given."""
    exp = load_config(config_path)
    unknown = [s for s in only if s not in STAGES]
    if unknown:
        raise UsageError(f"--only {unknown[0]!r}: not a stage; stages are {', '.join(STAGES)}")
    everything = plan_steps(exp, progress=sys.stderr.isatty())
    steps = [s for s in everything if not only or s.stage in only]
    if not steps:
        raise UsageError(f"--only {' '.join(only)}: {exp.source} has no such step (no model, agent or planner of it)")
    made_by = {path: step for step in everything for path in step.outputs}
    print(f"experiment {exp.source}: {exp.game}, scale {exp.config.scale}, preset {exp.preset}, out {exp.root}")
    total = len(steps)

    def missing_input(step: PipelineStep, will_exist: set[Path]) -> str | None:
        path = next((p for p in step.inputs if not p.exists() and p not in will_exist), None)
        if path is None:
            return None
        producer = made_by.get(path)
        how = f"; the {producer.name} step makes it (--only {producer.stage})" if producer else ""
        return f"{step.name}: {path} is missing{how}"

    if dry_run:
        will_exist: set[Path] = set()
        for k, step in enumerate(steps, 1):
            problem = missing_input(step, will_exist)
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
                    line = f"{'skip' if status.action == 'skip' else status.action}: {status.reason}"
                    if status.action != "skip":
                        will_exist |= set(step.outputs)
            print(f"{f'[experiment {k}/{total}]':<{len(str(total)) * 2 + 14}} {step.name:28s} {line}")
        return 0

    will_exist = set()  # every input must exist or be made by an earlier step: checked before anything runs
    for step in steps:
        problem = missing_input(step, will_exist)
        if problem is not None:
            raise GantreeError(problem)
        will_exist |= set(step.outputs)
    exp.root.mkdir(parents=True, exist_ok=True)
    if exp.source.resolve() != (exp.root / "experiment.toml").resolve():
        shutil.copyfile(exp.source, exp.root / "experiment.toml")
    started_all = time.perf_counter()
    for k, step in enumerate(steps, 1):
        prefix = f"[experiment {k}/{total}] {step.name}"
        problem = missing_input(step, set())
        if problem is not None:
            raise GantreeError(problem)
        status = step.status()
        if status.action == "skip":
            print(f"{prefix} skipped: {status.reason}", flush=True)
            continue
        print(f"\n{prefix}: {status.reason}", flush=True)
        started = time.perf_counter()
        step.run(status)
        print(f"{prefix} done in {time.perf_counter() - started:.1f} s", flush=True)
    print(f"experiment done in {time.perf_counter() - started_all:.1f} s; report: {exp.report}")
    return 0
