"""``gantree experiment``'s config file: one dataclass per TOML section (every field is a key and every
key is read by the code), :func:`load_config` reading and checking a file, and the :class:`Experiment`
it gives (the checked config and the run root's layout). The pipeline that runs it is
:mod:`gantree.experiment`.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .configs import TrainAgentConfig, TrainModelConfig
from .errors import UsageError
from .models.kinds import BUILT_IN_DYNAMICS, ModelKindName
from .planning.registry import PlannerName, planner_entry
from .typed_tables import parse_table

# --------------------------------------------------------------------------------------------
# The config file: one dataclass per section
# --------------------------------------------------------------------------------------------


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
class PretrainedModel:
    """One entry of ``[models] pretrained``: a model trained elsewhere, scored and planned with, never trained."""

    TOML_EXAMPLE = '{ name = "shipped_gan", path = "pretrained/pong/gan.pt" }'

    name: str
    """Its name in eval-model's table and in ``[evaluate] planners``' dynamics (letters, digits, ``_``, ``-``)."""
    path: str
    """Its checkpoint (a run's model.pt, a shipped file, or a shipped model's name: ``pong/gan``). ``~`` is
    expanded, a relative path is from the current folder."""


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
    eval_action_shuffle: bool = False
    """eval-model: also score each action-conditioned model under shuffled actions and report the true
    actions' PSNR gain (``gantree eval-model --action-shuffle``)."""
    pretrained: list[PretrainedModel] = field(default_factory=list)
    """Models trained elsewhere, e.g. ``[{ name = "shipped_gan", path = "pretrained/pong/gan.pt" }]``: scored
    by eval-model beside the trained ones and usable as ``[evaluate] planners`` dynamics."""

    @property
    def names(self) -> list[str]:
        """``train``, then the ``pretrained`` names: the models eval-model scores and planners can use."""
        return [*self.train, *(m.name for m in self.pretrained)]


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
    pretrained: str | None = None
    """A trained agent checkpoint (e.g. ``pretrained/pong/dqn.pt``, or a shipped agent's name: ``pong``) that
    [evaluate] plays instead of the first seed's dqn run (variants listed still train). ``~`` is expanded, a
    relative path is from the current folder."""


@dataclass
class PlannerSpec:
    """One entry of ``[evaluate] planners``, e.g. ``{ dynamics = "gan", depth = 2 }``."""

    TOML_EXAMPLE = '{ dynamics = "gan", depth = 1 }'

    dynamics: str
    """none (the DQN alone), copy (copy-last-frame), oracle (the real emulator), or a model of [models] train."""
    depth: int = 1
    """Tree depth d, MCTS's maximum depth (not given with dynamics = "none"); 1 for both unless given
    (`gantree evaluate --planner mcts` defaults to 8)."""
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
    """``[evaluate]``: full games with the first seed's ``dqn`` agent (or ``[agents] pretrained``), alone and
    planning; OUT/evaluation/<label>."""

    episodes: int = 10
    """Full games per planner (raw scores; episode k starts from env seed = top-level seed + k)."""
    planners: list[PlannerSpec] = field(default_factory=_default_planners)
    """The planners to evaluate with, e.g. ``[{ dynamics = "none" }, { dynamics = "gan", depth = 1 }]``."""
    max_episode_steps: int | None = None
    """Cap each game at this many agent steps; default: the protocol's 27,000 (108k frames)."""
    draw: str | None = None
    """A tree planner's label of ``planners`` (e.g. ``tree-gan-d1``): one game's most contested decision of
    that agent is drawn into OUT/plan (plan.png, plan.json). Default: none drawn."""
    bf16: bool | None = None
    """The learned models' precision in the tree planners' games (true: bf16, false: fp32); default: bf16 where
    the device computes it natively. Recorded with the games: an evaluation stopped part way resumes only in
    its precision, so set this to continue one on another kind of CPU. The DQN alone and the oracle ignore it."""


@dataclass
class ReportSection:
    """``[report]``: the HTML page of everything above."""

    path: str | None = None
    """The HTML file (``.html``); default OUT/report.html. ``~`` is expanded, a relative path is from the current
    folder. An existing file there that is not a gantree report is refused, never replaced."""
    title: str | None = None
    """Page title; default "gantree experiment: <game> (<scale>)"."""
    include: list[str] = field(default_factory=list)
    """More folders the page reports beside the run's own (e.g. a checkout's ``results/pong``). ``~`` is
    expanded, a relative path is from the current folder."""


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

    def checkpoint(self, name: str) -> Path:
        """The model.pt of a model of [models] train, or the file of one of [models] pretrained."""
        shipped = {m.name: input_path(m.path, "dynamics") for m in self.config.models.pretrained}
        return shipped[name] if name in shipped else self.model(name) / "model.pt"

    @property
    def model_names(self) -> list[str]:
        """[models] train, then [models] pretrained: the models eval-model scores and planners can use."""
        return self.config.models.names

    @property
    def evaluation_agent(self) -> Path:
        """The agent [evaluate] plays: [agents] pretrained, else the first seed's dqn run."""
        pretrained = self.config.agents.pretrained
        return input_path(pretrained, "agent") if pretrained else self.agent("dqn", self.config.agents.seeds[0]) / "model.pt"

    def evaluation(self, planner: PlannerSpec) -> Path:
        return self.root / "evaluation" / planner.label

    @property
    def plan(self) -> Path:
        return self.root / "plan"

    @property
    def includes(self) -> list[Path]:
        return [input_path(p) for p in self.config.report.include]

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


def input_path(path: str, shipped: Literal["agent", "dynamics"] | None = None) -> Path:
    """A path the config reads (not one it writes): ``~`` expanded, relative ones from the current folder;
    with ``shipped``, a name of a shipped model of that kind (``pong``, ``pong/gan``) where no such file is."""
    given = Path(path).expanduser().absolute()
    if shipped is not None and not given.exists():
        from .shipped import shipped_path  # here: it imports torch, which reading a config does not need

        found = shipped_path(path, shipped)
        if found is not None:
            return found.absolute()
    return given


def load_config(path: str | Path) -> Experiment:
    """Read and check a config file; every problem is a one-line ``UsageError`` naming the file and key."""
    from .envs import check_seed, resolve_game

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
        config: ExperimentConfig = parse_table(ExperimentConfig, table, "")
        game = _checked("game", lambda: resolve_game(config.game))
        _checked("seed", lambda: check_seed(config.seed))
        preset = config.models.preset or config.scale
        _check_collect(config.collect, game)
        _check_models(config.models, preset)
        _check_agents(config, game)
        _check_evaluate(config, table.get("evaluate", {}).get("planners", []))
        if config.report.path is not None and Path(config.report.path).suffix.lower() not in (".html", ".htm"):
            raise UsageError(f"[report] path {config.report.path!r}: the page is HTML, name a .html file")
    except UsageError as error:
        raise UsageError(f"{source}: {error}") from None
    root = Path(config.out or f"~/gantree-runs/experiments/{game}-{config.scale}").expanduser().absolute()
    return Experiment(config=config, source=source, root=root, game=game, preset=preset)


def _check_collect(collect: CollectSection, game: str) -> None:
    from .envs import env_settings

    _checked("[collect] frame_size", lambda: env_settings(game, collect.protocol, frame_size_option(collect.frame_size)))
    if not 1 <= collect.steps <= 100_000_000:
        raise UsageError(f"[collect] steps must be in 1..100,000,000, got {collect.steps}")
    if not 0 <= collect.envs <= 256:
        raise UsageError(f"[collect] envs must be in 0..256 (0 = one per core), got {collect.envs}")


def _check_models(models: ModelsSection, preset: str) -> None:
    from .training.dynamics import resolve_config as resolve_model

    if len(set(models.train)) != len(models.train):
        raise UsageError(f"[models] train lists a model twice: {models.train}")
    for name in models.train:
        _checked(f"[models] ({name})", lambda name=name: resolve_model(TrainModelConfig(
            data=Path("."), out=Path("."), model=name, preset=preset, iterations=models.iterations)))
    names = [m.name for m in models.pretrained]
    for name in names:
        if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_-]*", name):
            raise UsageError(f"[models] pretrained name {name!r}: use letters, digits, _ and - (it names folders)")
        if name in models.train or name in ("none", "copy_last", *BUILT_IN_DYNAMICS) or names.count(name) > 1:
            raise UsageError(f"[models] pretrained name {name!r} is taken (by [models] train, a built-in "
                             f"dynamics or another pretrained model): give each model its own name")
    if not 1 <= models.eval_horizon <= 100:
        raise UsageError(f"[models] eval_horizon must be in 1..100, got {models.eval_horizon}")
    if models.eval_windows < 0:
        raise UsageError(f"[models] eval_windows must be >= 0 (0 = all), got {models.eval_windows}")


def _check_agents(config: ExperimentConfig, game: str) -> None:
    from .training.dqn import resolve_config as resolve_agent

    agents = config.agents
    if len(set(agents.variants)) != len(agents.variants) or len(set(agents.seeds)) != len(agents.seeds):
        raise UsageError(f"[agents] variants and seeds must not repeat: {agents.variants}, {agents.seeds}")
    if agents.variants and not agents.seeds:
        raise UsageError("[agents] seeds is empty: give at least one seed, or no variants")
    if any(s < 0 for s in agents.seeds):
        raise UsageError(f"[agents] seeds must be >= 0, got {agents.seeds}")
    if "dqn+tree" in agents.variants and "gan" not in config.models.train:
        raise UsageError("[agents] variants: dqn+tree plans over the trained GAN, but [models] train has no gan")
    if agents.learning_starts_agent_steps >= agents.agent_steps:
        raise UsageError(f"[agents] learning_starts_agent_steps ({agents.learning_starts_agent_steps}) must be "
                         f"below agent_steps ({agents.agent_steps}), or the agents never learn")
    _checked("[agents]", lambda: resolve_agent(agent_run_config(config, game, Path("."), "dqn", 0, None)))
    if not 1 <= agents.depth <= 10:
        raise UsageError(f"[agents] depth must be in 1..10, got {agents.depth}")


def _check_evaluate(config: ExperimentConfig, raw_planners: list) -> None:
    """``raw_planners``: the TOML's own planner tables (a depth given with no tree is refused)."""
    evaluate = config.evaluate
    if evaluate.episodes < 1:
        raise UsageError(f"[evaluate] episodes must be >= 1, got {evaluate.episodes}")
    if evaluate.max_episode_steps is not None and evaluate.max_episode_steps < 1:
        raise UsageError(f"[evaluate] max_episode_steps must be >= 1, got {evaluate.max_episode_steps}")
    choices = ["none", *BUILT_IN_DYNAMICS, *config.models.names]
    for k, planner in enumerate(evaluate.planners):
        given = raw_planners[k] if k < len(raw_planners) else {}  # the default planners are not in the TOML
        if planner.dynamics == "none" and "depth" in given:
            raise UsageError(f"[evaluate] planners[{k}]: depth has no meaning with dynamics = \"none\" (no tree)")
        if planner.dynamics not in choices:
            raise UsageError(f"[evaluate] planners[{k}] dynamics: {planner.dynamics!r} is not one of "
                             f"{', '.join(choices)} (the models are those of [models] train and pretrained)")
        if not 1 <= planner.depth <= 10:
            raise UsageError(f"[evaluate] planners[{k}] depth must be in 1..10, got {planner.depth}")
        entry = planner_entry(planner.planner)
        if planner.dynamics != "none" and not entry.needs_model:
            raise UsageError(f"[evaluate] planners[{k}] planner {planner.planner!r} plans over no dynamics")
        if planner.dynamics == "none" and "planner" in given and entry.needs_model:
            raise UsageError(f"[evaluate] planners[{k}]: planner {planner.planner!r} needs a model; dynamics = "
                             f"\"none\" is the DQN alone")
        if entry.model_options:
            raise UsageError(f"[evaluate] planners[{k}]: planner {planner.planner!r} needs "
                             f"{', '.join(entry.model_options)}, which [evaluate] cannot give; play it with "
                             f"gantree evaluate --planner {planner.planner}")
        if planner.simulations is not None and planner.planner != "mcts":
            raise UsageError(f"[evaluate] planners[{k}]: simulations is an option of planner = \"mcts\", not "
                             f"{planner.planner!r}")
        if planner.simulations is not None and planner.simulations < 1:
            raise UsageError(f"[evaluate] planners[{k}] simulations must be >= 1, got {planner.simulations}")
    labels = [p.label for p in evaluate.planners]
    if len(set(labels)) != len(labels):
        raise UsageError(f"[evaluate] planners lists one planner twice: {labels}")
    trained_dqn = "dqn" in config.agents.variants and config.agents.seeds
    if evaluate.planners and not (config.agents.pretrained or trained_dqn):
        raise UsageError("[evaluate] planners evaluate the first seed's dqn agent, but [agents] variants has no dqn "
                         "(add it, give [agents] pretrained, or set planners = [])")
    drawable = [p.label for p in evaluate.planners if p.dynamics != "none" and p.planner == "tree"]
    if evaluate.draw is not None and evaluate.draw not in drawable:
        raise UsageError(f"[evaluate] draw: {evaluate.draw!r} is not the label of a tree planner of planners "
                         f"({', '.join(drawable) or 'there is none'})")


def frame_size_option(value: int | str) -> int | tuple[int, int] | str:
    from .envs import parse_frame_size

    return parse_frame_size(str(value))


def agent_run_config(config: ExperimentConfig, game: str, out: Path, variant: str, seed: int,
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
