"""The ``gantree`` command. Each subcommand is a typed dataclass; its docstrings are the help.

Exit codes: 0 success, 2 usage error (bad or conflicting options, unknown game), 1 other
errors (a corrupt dataset, ...). Errors print one line, never a traceback.
"""

from __future__ import annotations

import json
import sys
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

# Start-up stays fast (benchmarks/startup.py): nothing imported here imports torch or matplotlib
# (tests/test_cli.py checks); each command imports what it runs inside its run().
from .configs import DreamConfig as _DreamConfig
from .configs import EvalModelConfig as _EvalModelConfig
from .configs import EvalPlannerConfig as _EvalPlannerConfig
from .configs import EvaluateConfig as _EvaluateConfig
from .configs import ReportConfig as _ReportConfig
from .configs import TrainAgentConfig as _TrainAgentConfig
from .configs import TrainModelConfig as _TrainModelConfig
from .configs import TrainRewardConfig as _TrainRewardConfig
from .configs import TrainValueReaderConfig as _TrainValueReaderConfig
from .cpu_memory import keep_large_allocations
from .errors import GantreeError, UsageError
from .experiment import Stage as _Stage
from .files import atomic_write_json
from .provenance import command_line, git_revision


def _collect_envs(envs: int, default_envs) -> int:
    """``--envs``: 0 is one per core (``default_envs()``), 1..256 that many."""
    if not 0 <= envs <= 256:
        raise UsageError(f"--envs must be in 0..256 (0 = one per core), got {envs}")
    return envs or default_envs()


@dataclass
class Games:
    """List the Atari games ale-py ships, with their action meanings."""

    game: str | None = None
    """Show only this game (any name `collect` accepts)."""
    full_action_space: bool = False
    """Show the full 18-action set instead of each game's minimal set."""

    def run(self) -> int:
        from .games import action_meanings, ale_version, all_games, resolve_game, unsupported_games

        games = [resolve_game(self.game)] if self.game else list(all_games())
        unsupported = [] if self.game else list(unsupported_games())
        width = max(len(g) for g in games + unsupported)
        for game in games:
            meanings = action_meanings(game, self.full_action_space)
            print(f"{game:<{width}}  {len(meanings):2d} actions: {' '.join(meanings)}")
        for game in unsupported:
            print(f"{game:<{width}}  not playable: ale-py {ale_version()} ships its ROM but cannot load it")
        return 0


@dataclass
class Collect:
    """Collect rollouts from an Atari game into a dataset folder (meta.json + episodes/*.npz)."""

    out: Path
    """Dataset folder to create; an existing dataset is only added to with --resume."""
    game: str = "pong"
    """Game: short name (pong, breakout, ms_pacman, beam_rider, ...) or an ALE id (ALE/Pong-v5)."""
    steps: int = 100_000
    """Agent steps in the finished dataset (one agent step = frameskip emulator frames)."""
    policy: Literal["random", "agent"] = "random"
    """Behaviour policy: random (the paper's data), or agent: a trained agent's epsilon-greedy play
    (--agent), for a model of the states the agent visits (the paper trained its GAN on the DQN's
    experience)."""
    agent: Path | None = None
    """With --policy agent: the agent checkpoint (a run folder, its model.pt or a ckpt-*.pt)."""
    epsilon: float = 0.1
    """With --policy agent: probability of a uniformly random action at each agent step."""
    seed: int = 0
    """Collection seed: episode k's env seed and policy RNG derive from (seed, k)."""
    protocol: Literal["paper", "machado"] = "paper"
    """paper: frameskip 4, no sticky actions; machado: frameskip 4, sticky actions 0.25."""
    envs: int = 0
    """Worker processes playing episodes in parallel; 0 = one per core. The dataset does not
    depend on it."""
    frame_size: str = "84"
    """Frame size: N (NxN), HxW (e.g. 105x80), or full (native 210x160)."""
    rgb: bool = False
    """Store RGB frames [C,H,W] instead of grayscale [H,W]."""
    noop_max: int = 0
    """Up to this many random no-op frames at each episode start."""
    full_action_space: bool = False
    """Use all 18 actions instead of the game's minimal action set."""
    counterfactual: bool = False
    """Also store, at every agent step, each action's next frame, raw reward and game over from the same
    emulator state (clone / restore; issue 13 lever d): the episode's sibling_* arrays. Costs one emulator
    step per action per agent step (stated in the summary) and actions x the frames on disk."""
    counterfactual_pairs: int = 0
    """With --counterfactual: also this many two-step action pairs (a1, a2) per agent step, a1 uniform over
    the actions not taken and a2 over all, each with the frame after both from the same state (pair_*
    arrays): the targets of depth-2 leaves off the path taken (train-model --sibling-horizon 2). Two
    emulator steps and one more frame on disk per pair."""
    resume: bool = False
    """Add episodes to an existing dataset with the same settings until it holds --steps (a stopped collection
    resumed is the uninterrupted one; a finished one grown to more --steps keeps its last episode as it was cut,
    truncated, where one collection of the larger size plays it whole)."""
    progress: bool = True
    """Show a progress bar."""

    def run(self) -> int:
        from .behaviour import make_policy
        from .data.collect import CollectOptions, collect, default_envs
        from .data.episodes import open_dataset
        from .envs import env_settings, parse_frame_size

        settings = env_settings(self.game, self.protocol, parse_frame_size(self.frame_size), not self.rgb,
                                self.full_action_space, self.noop_max)
        policy = make_policy(self.policy, settings, self.agent, self.epsilon)
        options = CollectOptions(seed=self.seed, envs=_collect_envs(self.envs, default_envs), resume=self.resume,
                                 progress=self.progress, counterfactual=self.counterfactual,
                                 pairs=self.counterfactual_pairs)
        result = collect(settings, self.out, self.steps, policy, options)
        for message in result.messages:
            print(message)
        if result.steps_written:
            siblings = (f"; {result.sibling_steps_written} more emulator steps for the sibling frames"
                        if result.sibling_steps_written else "")
            print(f"wrote {result.episodes_written} episodes, {result.steps_written} agent steps in "
                  f"{result.seconds:.1f} s ({result.steps_per_second:.0f} steps/s){siblings}")
        print_summary(open_dataset(self.out).summary())
        return 0


@dataclass
class Info:
    """Summarise a dataset: episodes, steps, bytes, action histogram, mean return, protocol."""

    path: tyro.conf.Positional[Path]
    """Dataset folder."""
    json: bool = False
    """Print the summary as JSON."""
    skip_corrupt: bool = False
    """Skip truncated or corrupt episode files with a warning instead of failing."""

    def run(self) -> int:
        from .data.episodes import open_dataset

        summary = open_dataset(self.path, skip_corrupt=self.skip_corrupt).summary()
        if self.json:
            print(json.dumps(summary, indent=2))
        else:
            print_summary(summary)
        return 0


DEMO_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "demo.toml"
"""The demo's experiment config, in the checkout that holds the package."""


@dataclass
class Demo:
    """The main job on Pong, small: ``gantree experiment configs/demo.toml`` of this checkout (collect, train a
    GAN for 300 iterations, score it and the shipped one, play the shipped DQN alone and with trees, report;
    about an hour on 2 CPU cores without AMX). Run it from the repository root: the config's paths are
    relative. Re-run, it skips what is complete."""

    only: tuple[_Stage, ...] = ()
    """Run only the steps of these stages (as ``gantree experiment --only``)."""
    dry_run: bool = False
    """Print the plan (each step: run, resume or skip, and why) and exit."""

    def run(self) -> int:
        from .experiment import run_experiment

        if not DEMO_CONFIG.exists():
            raise UsageError(f"{DEMO_CONFIG} is missing: gantree demo runs a checkout's configs/demo.toml "
                             f"(clone the repository and run `make demo` there)")
        root = DEMO_CONFIG.parent.parent
        if Path.cwd().resolve() != root:
            raise UsageError(f"run gantree demo from {root} (configs/demo.toml's paths are relative to it), "
                             f"or `gantree experiment {DEMO_CONFIG}` from a folder with its own pretrained/")
        return run_experiment(DEMO_CONFIG.relative_to(root), self.only, self.dry_run)


@dataclass
class TrainModel:
    """Train a dynamics model (the action-conditional GAN or a baseline) on a dataset."""

    config: tyro.conf.OmitArgPrefixes[_TrainModelConfig]

    def run(self) -> int:
        from .training.dynamics import train_model

        summary = train_model(self.config)
        if summary:
            print(json.dumps(summary, indent=2))
        return 0


@dataclass
class EvalModel:
    """Open-loop prediction metrics (PSNR, Sharp.Diff., SSIM; full frame and changed pixels) per horizon."""

    config: tyro.conf.OmitArgPrefixes[_EvalModelConfig]

    def run(self) -> int:
        from .evaluation import markdown_table, run_eval_model

        report = run_eval_model(self.config)
        print(markdown_table(report))
        print(f"wrote {self.config.out / 'metrics.json'} and {self.config.out / 'metrics.md'}")
        return 0


@dataclass
class Figures:
    """Figure 3 (prediction at each scale), Figure 4 (next frame per action) and an open-loop rollout GIF."""

    checkpoint: Path
    """A dynamics checkpoint (a run's model.pt)."""
    data: Path
    """Dataset folder; a test episode and a moving start are picked from it."""
    out: Path
    """Folder for figure3.png, figure4.png, figure4.json, rollout.gif and figures.json (what made them)."""
    split: Literal["train", "val", "test"] = "test"
    """The dataset split the episode is picked from."""
    seed: int = 0
    """Picks the episode."""
    steps: int = 30
    """Open-loop steps in the GIF (>= 1)."""
    overwrite: bool = False
    """Replace the figures an earlier run wrote in --out."""

    def run(self) -> int:
        from .locks import output_lock
        from .report.figures import FIGURE_FILES, make_prediction_figures

        if self.steps < 1:
            raise UsageError(f"--steps must be >= 1, got {self.steps}")
        with output_lock(self.out, "figures", (*FIGURE_FILES, "figures.json"), self.overwrite):
            paths = make_prediction_figures(self.checkpoint, self.data, self.out, split=self.split, seed=self.seed,
                                            steps=self.steps)
            provenance = {"command": command_line(), "git_revision": git_revision(),
                          "checkpoint": str(self.checkpoint), "data": str(self.data), "split": self.split,
                          "seed": self.seed, "steps": self.steps}
            atomic_write_json(Path(self.out) / "figures.json", provenance)
        for name, path in paths.items():
            print(f"{name:13s} {path}")
        return 0


@dataclass
class TrainAgent:
    """Train a DQN (optionally with the tree planner choosing the greedy actions, the paper's DQN + Tree)."""

    config: tyro.conf.OmitArgPrefixes[_TrainAgentConfig]

    def run(self) -> int:
        from .training.dqn import train_agent

        summary = train_agent(self.config)
        if summary:
            print(json.dumps(summary, indent=2, default=str))
        return 0


def check_decision_rule(depth: int | None, tie_tolerance: float | None, blend: float | None) -> None:
    """--depth, --tie-tolerance and --blend where given: in range, or a one-line UsageError naming the flag."""
    from .planning.tree import MAX_DEPTH

    if depth is not None and not 1 <= depth <= MAX_DEPTH:
        raise UsageError(f"--depth must be an integer in 1..{MAX_DEPTH}, got {str(depth)[:20]}")
    if tie_tolerance is not None and not tie_tolerance >= 0:
        raise UsageError(f"--tie-tolerance must be >= 0, got {tie_tolerance}")
    if blend is not None and not 0 <= blend <= 1:
        raise UsageError(f"--blend must be in [0, 1], got {blend}")


class Evaluate(_EvaluateConfig):
    """Play full games with an agent (the DQN alone, or a planner over a model) and report raw scores."""

    def run(self) -> int:
        from .agent_evaluation import evaluate_to_folder
        from .locks import writer_lock

        check_decision_rule(self.depth, self.tie_tolerance, self.blend)
        with writer_lock(self.out, "evaluate"):
            _, line = evaluate_to_folder(self, command=command_line())
        print(line)
        return 0


@dataclass
class EvalPlanner:
    """The offline planning benchmark: planners (tree, MCTS) over models judged by the tree over the emulator on stored
    states of the agent's play (agreement, regret, overrides); fits the blend w and trust margin tau."""

    config: tyro.conf.OmitArgPrefixes[_EvalPlannerConfig]

    def run(self) -> int:
        from .planner_benchmark import run_eval_planner

        result = run_eval_planner(self.config, command=command_line())
        print((self.config.out / "benchmark.md").read_text(), end="")
        if self.config.export is not None:
            row = result["rows"][0]
            rule = row["test"]["fitted" if self.config.export_rule == "fitted" else "given 1"]
            print(f"wrote {self.config.export} (depth {row['depth']}, w {rule['blend']:g}, "
                  f"tau {rule['tie_tolerance']:g}; {self.config.export_rule})")
        return 0


@dataclass
class TrainReward:
    """Add a reward and termination head to a dynamics checkpoint (the planner then adds path rewards)."""

    config: tyro.conf.OmitArgPrefixes[_TrainRewardConfig]

    def run(self) -> int:
        from .training.reward import train_reward

        print(json.dumps(train_reward(self.config), indent=2))
        return 0


@dataclass
class TrainValueReader:
    """Distil the agent's Q-network into a value reader of a dynamics model's predicted frames, stored with
    the model: planners over it score the model's nodes with the reader, the real root with the agent."""

    config: tyro.conf.OmitArgPrefixes[_TrainValueReaderConfig]

    def run(self) -> int:
        from .training.value_reader import train_value_reader

        print(json.dumps(train_value_reader(self.config), indent=2))
        return 0


@dataclass
class PlanCommand:
    """Draw one tree-search decision of an agent: per first action the predicted next frame and the best
    leaf value (plan.png + plan.json, which `gantree report` embeds)."""

    agent: Path
    """Agent run folder, its model.pt, or a checkpoint."""
    out: Path
    """Folder for plan.png and plan.json."""
    dynamics: str = "copy"
    """The tree's model: copy, oracle (the real emulator: an upper bound), or a dynamics checkpoint."""
    depth: int | None = None
    """Tree depth d; default: the dynamics checkpoint's planning default, else 1."""
    decisions: int = 300
    """Play up to this many agent steps of one game and draw the decision whose per-action values differ most."""
    seed: int = 0
    """The game: env.reset(seed=seed)."""
    tie_tolerance: float | None = None
    """tau: root scores within this of the best are ties, which go to the DQN's greedy action;
    default: the checkpoint's, else 0.02."""
    blend: float | None = None
    """w: the tree's weight against the DQN's Q in each first action's score; default: the checkpoint's, else 1."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the Q-network and a learned model run: auto takes a CUDA GPU when present, else the CPU."""
    quiet: bool = False
    """No progress bar over the decisions played."""
    video: bool = False
    """Also write the game played as OUT/plan.mp4 (the emulator's RGB screen, every agent step, in real time:
    15 frames/s), encoded as it plays."""
    overwrite: bool = False
    """Replace the plan.png, plan.json and plan.mp4 an earlier run wrote in --out."""

    def run(self) -> int:
        from .locks import output_lock
        from .report.figures import TreeChoice, draw_decision

        check_decision_rule(self.depth, self.tie_tolerance, self.blend)
        video = self.out / "plan.mp4" if self.video else None
        tree = TreeChoice(self.dynamics, self.depth, self.tie_tolerance, self.blend, self.device)
        with output_lock(self.out, "plan", ("plan.mp4", "plan.png", "plan.json"), self.overwrite,
                         stale=() if self.video else ("plan.mp4",)):
            path = draw_decision(self.agent, self.out, tree, self.decisions, self.seed, progress=not self.quiet,
                                 video=video, info={"command": command_line(), "git_revision": git_revision()})
        print(f"plan          {path}\nplan data     {path.with_suffix('.json')}" + (f"\nvideo         {video}" if video else ""))
        return 0


class Report(_ReportConfig):
    __doc__ = _ReportConfig.__doc__

    def run(self) -> int:
        from .report.html import run_report  # here: it imports matplotlib

        return run_report(self)


class Dream(_DreamConfig):
    __doc__ = _DreamConfig.__doc__

    def run(self) -> int:
        from .dream.compare import run_dream  # here: it imports torch

        return run_dream(self)


@dataclass
class ExperimentCommand:
    """The whole pipeline for one game from a TOML config (configs/README.md): collect, train-model,
    eval-model, figures, train-agent, evaluate, report. Re-running it skips what is complete and resumes
    what was stopped part way."""

    config: tyro.conf.Positional[Path]
    """The TOML config file (see configs/*.toml)."""
    only: tuple[_Stage, ...] = ()
    """Run only the steps of these stages (in pipeline order, whatever the order given)."""
    dry_run: bool = False
    """Print the plan (each step: run, resume or skip, and why) and exit."""

    def run(self) -> int:
        from .experiment import run_experiment

        return run_experiment(self.config, self.only, self.dry_run)


def print_summary(summary: dict) -> None:
    histogram = summary["action_histogram"]
    total = max(1, sum(histogram.values()))
    actions = ", ".join(f"{name} {count / total:.0%}" for name, count in histogram.items())
    splits = summary["split_episodes"]
    mean_return = summary["mean_return"]
    returns = (f"{mean_return:.2f} mean raw return per episode" if mean_return is not None
               else "none (no episodes)")
    print(
        f"dataset   {summary['path']}\n"
        f"game      {summary['game']} (protocol {summary['protocol']}, frames {'x'.join(map(str, summary['frame_shape']))})\n"
        f"episodes  {summary['episodes']} (train {splits['train']}, val {splits['val']}, test {splits['test']}; "
        f"{summary['terminated_episodes']} game over, {summary['truncated_episodes']} truncated)\n"
        f"steps     {summary['steps']} agent steps, {summary['frames']} frames stored, "
        f"{summary['bytes'] / 1e6:.1f} MB\n"
        f"return    {returns}\n"
        f"actions   {actions}\n"
        f"policy    {summary['policy']}, seed {summary['seed']}"
    )
    if summary.get("counterfactual"):
        pairs = summary.get("counterfactual_pairs", 0)
        print(f"siblings  every action's next frame at every step{f' and {pairs} two-step action pairs' if pairs else ''} "
              f"({summary['sibling_steps']} extra emulator steps)")



# Subcommand name -> its dataclass, in the order of `gantree --help` and docs/cli.md.
SUBCOMMANDS: dict[str, type] = {
    "games": Games, "collect": Collect, "info": Info, "train-model": TrainModel, "train-reward": TrainReward,
    "train-value-reader": TrainValueReader,
    "eval-model": EvalModel,
    "figures": Figures, "train-agent": TrainAgent, "evaluate": Evaluate, "eval-planner": EvalPlanner, "plan": PlanCommand, "dream": Dream, "report": Report,
    "experiment": ExperimentCommand, "demo": Demo,
}
Command = tyro.conf.OmitSubcommandPrefixes[
    Union[tuple(Annotated[cls, tyro.conf.subcommand(name)] for name, cls in SUBCOMMANDS.items())]  # noqa: UP007
]


def list_flags(cls: type) -> set[str]:
    """The ``--flags`` of ``cls``'s list- or tuple-valued fields (nested config dataclasses included)."""
    import dataclasses
    import typing

    flags: set[str] = set()
    if not dataclasses.is_dataclass(cls):
        return flags
    for name, hint in typing.get_type_hints(cls, include_extras=True).items():
        while typing.get_origin(hint) is Annotated:
            hint = typing.get_args(hint)[0]
        options = typing.get_args(hint) if typing.get_origin(hint) in (Union, types.UnionType) else (hint,)
        for option in options:
            if typing.get_origin(option) in (list, tuple):
                flags.add("--" + name.replace("_", "-"))
            elif dataclasses.is_dataclass(option):
                flags |= list_flags(option)
    return flags


def repeated_flag(argv: list[str]) -> str | None:
    """The first list option given twice (``--checkpoint A --checkpoint B``): argparse would keep
    the last silently, so eval-model would score B alone. List options take all their values after
    one flag; a scalar option given twice keeps its last value, as argparse does."""
    if not argv or argv[0] not in SUBCOMMANDS:
        return None
    lists, seen = list_flags(SUBCOMMANDS[argv[0]]), set()
    for token in argv[1:]:
        if token == "--":
            break
        flag = token.split("=", 1)[0]
        if flag in lists:
            if flag in seen:
                return flag
            seen.add(flag)
    return None


def unknown_command(args: list[str]) -> str | None:
    """The error for a first argument that is no subcommand (tyro's own lists every later token as
    misplaced), with the closest commands; ``None`` when it is one, or a flag."""
    import difflib

    if not args or args[0].startswith("-") or args[0] in SUBCOMMANDS:
        return None
    close = difflib.get_close_matches(args[0], SUBCOMMANDS, n=3)
    hint = (f"did you mean {', '.join(close[:-1])} or {close[-1]}?" if len(close) > 1 else f"did you mean {close[0]}?"
            if close else f"commands: {', '.join(SUBCOMMANDS)}")
    return f"unknown command {args[0]!r}; {hint}"


def one_line_error(box: str) -> str:
    """tyro's boxed parse error as one line: the message, and its "Perhaps you meant" flags or the
    subcommand closest to an unknown one as a "did you mean" hint."""
    import difflib

    # The box: a title line, then sections between rules; the first section is the message.
    sections: list[list[str]] = [[]]
    for line in box.strip().splitlines()[1:]:
        line = line.strip().strip("│|").strip()
        if not line or set(line) <= set("─-+╭╮╰╯ "):
            if sections[-1]:
                sections.append([])
        else:
            sections[-1].append(line)
    message, *more = [section for section in sections if section] or [[box.strip()]]
    text = " ".join(message)
    for section in more:
        if section[0].startswith("Perhaps you meant"):
            flags = dict.fromkeys(line.split()[0] for line in section[1:] if line.startswith("-"))
            if flags:
                return f"{text}; did you mean {' or '.join(flags)}?"
        if section[0].startswith("Available subcommands") and text.startswith("Unrecognized options:"):
            unknown = text.split(":", 1)[1].replace(",", " ").split()
            close = [match for token in unknown for match in difflib.get_close_matches(token, SUBCOMMANDS, n=1)]
            hint = f"did you mean {' or '.join(dict.fromkeys(close))}?" if close else f"commands: {', '.join(SUBCOMMANDS)}"
            return f"{text}; {hint}"
    return text


def parse(argv: list[str] | None) -> object:
    """Parse with tyro; its boxed parse errors become one ``gantree: error: ...`` line, exit 2."""
    import contextlib
    import io
    import os

    unknown = unknown_command(list(argv if argv is not None else sys.argv[1:]))
    if unknown is not None:
        print(f"gantree: error: {unknown}", file=sys.stderr)
        raise SystemExit(2)
    flag = repeated_flag(list(argv if argv is not None else sys.argv[1:]))
    if flag is not None:
        print(f"gantree: error: {flag} given twice; a list option takes all its values after one flag "
              f"({flag} A B)", file=sys.stderr)
        raise SystemExit(2)
    captured = io.StringIO()
    columns = os.environ.get("COLUMNS")
    if not {"-h", "--help"} & set(argv if argv is not None else sys.argv[1:]):
        os.environ["COLUMNS"] = "400"  # tyro wraps error messages to the terminal; we want them whole
    try:
        with contextlib.redirect_stderr(captured), contextlib.redirect_stdout(captured):
            return tyro.cli(Command, args=argv, prog="gantree",
                            description="gantree: GAN dynamics models and tree search for Atari.")
    except SystemExit as exit_:
        text = captured.getvalue()
        if exit_.code in (0, None):
            sys.stdout.write(text)
            raise
        print(f"gantree: error: {one_line_error(text)}", file=sys.stderr)
        raise SystemExit(2) from None
    finally:
        if columns is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = columns


def main(argv: list[str] | None = None) -> int:
    command = parse(argv)
    keep_large_allocations()
    try:
        return command.run()
    except UsageError as error:
        print(f"gantree: error: {error}", file=sys.stderr)
        return 2
    except GantreeError as error:
        print(f"gantree: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("gantree: interrupted", file=sys.stderr)
        return 130
    except OSError as error:  # a file that could not be read or written, outside the wrapped paths
        from .files import describe_os_error

        print(f"gantree: error: {describe_os_error(error)}", file=sys.stderr)
        return 1


def entry_point() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entry_point()
