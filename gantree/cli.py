"""The ``gantree`` command. Each subcommand is a typed dataclass; its docstrings are the help.

Exit codes: 0 success, 2 usage error (bad or conflicting options, unknown game), 1 other
errors (a corrupt dataset, ...). Errors print one line, never a traceback.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from .errors import GantreeError, UsageError
from .evaluation import EvalModelConfig as _EvalModelConfig
from .training.dynamics import TrainModelConfig as _TrainModelConfig


@dataclass
class Games:
    """List the Atari games ale-py ships, with their action meanings."""

    game: str | None = None
    """Show only this game (any name `collect` accepts)."""
    full_action_space: bool = False
    """Show the full 18-action set instead of each game's minimal set."""

    def run(self) -> int:
        from .envs import action_meanings, all_games, resolve_game

        games = [resolve_game(self.game)] if self.game else list(all_games())
        width = max(len(g) for g in games)
        for game in games:
            try:
                meanings = action_meanings(game, self.full_action_space)
            except RuntimeError as error:  # a ROM that fails to load is reported, not fatal
                print(f"{game:<{width}}  (cannot load: {error})")
                continue
            print(f"{game:<{width}}  {len(meanings):2d} actions: {' '.join(meanings)}")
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
    policy: Literal["random"] = "random"
    """Behaviour policy."""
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
    resume: bool = False
    """Add episodes to an existing dataset with the same settings until it holds --steps."""
    progress: bool = True
    """Show a progress bar."""

    def run(self) -> int:
        from .data.collect import POLICIES, collect, default_envs
        from .data.episodes import open_dataset
        from .envs import env_settings

        settings = env_settings(self.game, self.protocol, parse_frame_size(self.frame_size), not self.rgb,
                                self.full_action_space, self.noop_max)
        policy = POLICIES[self.policy](settings)
        result = collect(settings, self.out, self.steps, policy, self.seed,
                         self.envs or default_envs(), self.resume, self.progress)
        for message in result.messages:
            print(message)
        if result.steps_written:
            print(f"wrote {result.episodes_written} episodes, {result.steps_written} agent steps in "
                  f"{result.seconds:.1f} s ({result.steps_per_second:.0f} steps/s)")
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


@dataclass
class Demo:
    """The main job on Pong, small: collect a dataset and summarise it (grows into the full pipeline)."""

    out: Path = Path("runs/demo")
    """Folder for everything the demo makes."""
    steps: int = 5_000
    """Agent steps of random-policy Pong to collect."""
    seed: int = 0
    """Collection seed."""

    def run(self) -> int:
        import time

        from .data.collect import RandomPolicy, collect, default_envs
        from .data.episodes import open_dataset
        from .envs import env_settings

        print(f"[demo 1/1] collect {self.steps} agent steps of random Pong into {self.out / 'data'}")
        started = time.perf_counter()
        settings = env_settings("pong")
        data = self.out / "data"
        resume = (data / "meta.json").exists()
        result = collect(settings, data, self.steps, RandomPolicy(settings.num_actions), self.seed,
                         default_envs(), resume=resume)
        for message in result.messages:
            print(message)
        print(f"[demo 1/1] done in {time.perf_counter() - started:.1f} s")
        print_summary(open_dataset(data).summary())
        return 0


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
    """Folder for figure3.png, figure4.png, figure4.json and rollout.gif."""
    split: str = "test"
    seed: int = 0
    """Picks the episode."""
    steps: int = 30
    """Open-loop steps in the GIF."""

    def run(self) -> int:
        from .report.figures import make_prediction_figures

        paths = make_prediction_figures(self.checkpoint, self.data, self.out, split=self.split, seed=self.seed,
                                        steps=self.steps)
        for name, path in paths.items():
            print(f"{name:13s} {path}")
        return 0


def parse_frame_size(text: str) -> int | tuple[int, int] | str:
    text = text.strip().lower()
    if text == "full":
        return "full"
    try:
        if "x" in text:
            height, width = text.split("x")
            return int(height), int(width)
        return int(text)
    except ValueError:
        raise UsageError(f"--frame-size {text!r}: use N, HxW or full") from None


def print_summary(summary: dict) -> None:
    histogram = summary["action_histogram"]
    total = max(1, sum(histogram.values()))
    actions = ", ".join(f"{name} {count / total:.0%}" for name, count in histogram.items())
    splits = summary["split_episodes"]
    print(
        f"dataset   {summary['path']}\n"
        f"game      {summary['game']} (protocol {summary['protocol']}, frames {'x'.join(map(str, summary['frame_shape']))})\n"
        f"episodes  {summary['episodes']} (train {splits['train']}, val {splits['val']}, test {splits['test']}; "
        f"{summary['terminated_episodes']} game over, {summary['truncated_episodes']} truncated)\n"
        f"steps     {summary['steps']} agent steps, {summary['frames']} frames stored, "
        f"{summary['bytes'] / 1e6:.1f} MB\n"
        f"return    {summary['mean_return']:.2f} mean raw return per episode\n"
        f"actions   {actions}\n"
        f"policy    {summary['policy']}, seed {summary['seed']}"
    )



Command = tyro.conf.OmitSubcommandPrefixes[
    Annotated[Games, tyro.conf.subcommand("games")]
    | Annotated[Collect, tyro.conf.subcommand("collect")]
    | Annotated[Info, tyro.conf.subcommand("info")]
    | Annotated[TrainModel, tyro.conf.subcommand("train-model")]
    | Annotated[EvalModel, tyro.conf.subcommand("eval-model")]
    | Annotated[Figures, tyro.conf.subcommand("figures")]
    | Annotated[Demo, tyro.conf.subcommand("demo")]
]


def parse(argv: list[str] | None) -> object:
    """Parse with tyro; its boxed parse errors become one ``gantree: error: ...`` line, exit 2."""
    import contextlib
    import io
    import os

    captured = io.StringIO()
    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "400"  # tyro wraps its message to the terminal; we want it whole
    try:
        with contextlib.redirect_stderr(captured), contextlib.redirect_stdout(captured):
            return tyro.cli(Command, args=argv, prog="gantree",
                            description="gantree: GAN dynamics models and tree search for Atari.")
    except SystemExit as exit_:
        text = captured.getvalue()
        if exit_.code in (0, None):
            sys.stdout.write(text)
            raise
        # The box: a title line, then sections between rules; the first section is the message.
        message = []
        for line in text.strip().splitlines()[1:]:
            line = line.strip().strip("│|").strip()
            is_rule = not line or set(line) <= set("─-+╭╮╰╯ ")
            if is_rule and message:
                break
            if not is_rule:
                message.append(line)
        print(f"gantree: error: {' '.join(message) or text.strip()}", file=sys.stderr)
        raise SystemExit(2) from None
    finally:
        if columns is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = columns


def main(argv: list[str] | None = None) -> int:
    command = parse(argv)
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


def entry_point() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entry_point()
