"""What ``gantree report`` finds: every results or run folder scanned for what the other commands write
(eval-model's metrics.json, figures, evaluate's evaluation.json, train-agent run folders, drawn plans),
read into small records (:class:`Found`), with the labels and orders the report shows them in.
Nothing here imports torch or matplotlib.
"""

from __future__ import annotations

import os
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..benchmark_table import is_benchmark
from ..errors import first_line
from ..files import read_json, read_json_lines
from ..models.kinds import BUILT_IN_DYNAMICS, MODEL_KINDS, SHUFFLED
from ..planning.rule import describe_member_rules, describe_rule
from ..results import planner_and_model

GAME_ORDER = ("pong", "breakout", "ms_pacman", "beam_rider")
"""The paper's games, in its order; other games follow alphabetically."""
GAME_NAMES = {"pong": "Pong", "breakout": "Breakout", "ms_pacman": "Ms.Pacman", "beam_rider": "BeamRider"}
MODEL_ORDER = (*MODEL_KINDS, "copy_last")
MODEL_NOTES = {**{name: kind.description for name, kind in MODEL_KINDS.items()},
               "copy_last": "copy the last input frame (the null model)"}
PAPER_TABLE1 = {
    ("pong", "gan"): (13.7, 15.0), ("pong", "mathieu"): (22.5, 17.2),
    ("breakout", "gan"): (14.5, 12.8), ("breakout", "mathieu"): (22.9, 13.3),
    ("ms_pacman", "gan"): (23.2, 7.9), ("ms_pacman", "mathieu"): (26.9, 14.5),
    ("beam_rider", "gan"): (1.4, 10.2), ("beam_rider", "mathieu"): (3.0, 12.3),
}
"""Xiao & Kesineni 2017, Table 1: (PSNR, Sharp.Diff.) at 1 step, in the paper's convention. Its "action"
network is our ``gan``, its "non-action" (Mathieu et al.) network our ``mathieu``."""
PAPER_ROW_NAMES = {"gan": "action", "mathieu": "non-action"}
TABLE_HORIZONS = (1, 3, 5, 10)
ORACLE = "oracle (real emulator, upper bound)"
SKIPPED_FOLDERS = {"checkpoints", "tensorboard", "episodes", "__pycache__", "node_modules"}
"""Folders that hold only checkpoints, event files or dataset episodes: never report inputs, and often
thousands of files, so the scan does not walk them."""


# --- what was found ---------------------------------------------------------------------------------------
@dataclass
class Prediction:
    """One ``metrics.json`` of ``gantree eval-model``."""

    path: Path
    game: str
    split: str
    windows: int | None
    models: list[str]
    metrics: dict[str, dict[int, dict[str, float]]]
    """model -> horizon -> metric."""
    info: dict[str, Any]


@dataclass
class FigureSet:
    """The files ``gantree figures`` wrote into one folder (any of them may be missing)."""

    folder: Path
    figure3: Path | None = None
    figure4: Path | None = None
    figure4_json: dict[str, Any] | None = None
    rollout: Path | None = None
    provenance: dict[str, Any] | None = None
    """figures.json: the command, git revision and inputs that made them (None where absent)."""


@dataclass
class Evaluation:
    """One ``evaluation.json`` of ``gantree evaluate``."""

    path: Path
    data: dict[str, Any]

    @property
    def planner(self) -> str:
        """The planner's registry name (``none``: the DQN alone; ``tree``, ``mcts``, ``consensus``)."""
        return planner_and_model(self.data)[0]

    @property
    def model(self) -> str:
        """The name of the model the planner plans over (``none`` for the DQN alone; ``gan``, ``oracle``...)."""
        return planner_and_model(self.data)[1]

    @property
    def label(self) -> str:
        planned = self.planner != "none"
        label = agent_label(planned, self.data.get("depth", 1), self.model, self.data.get("search_label"))
        if not planned:
            return label
        members = (self.data.get("planner_options") or {}).get("members")
        if members:  # a consensus: each member tree decides with its own rule
            search = self.data.get("search_label") or "consensus"
            return f"DQN + {search} over {', '.join(m['model'] for m in members)} ({describe_member_rules(members)})"
        return f"{label} ({describe_rule(self.data.get('blend'), self.data.get('tie_tolerance'))})"


@dataclass
class AgentRun:
    """An agent run folder of ``gantree train-agent``: its config and its evaluation records."""

    folder: Path
    config: dict[str, Any]
    evals: list[dict[str, Any]]
    """The ``event == "eval"`` records of metrics.jsonl, in agent-step order."""
    finished: bool
    """summary.json exists: the run reached its last agent step (else it is still training, or was stopped)."""
    game: str
    label: str
    """The agent: ``DQN`` or ``DQN + tree d=D over X`` (see :func:`agent_label`)."""
    starts: list[dict[str, Any]] = field(default_factory=list)
    """The records of provenance.jsonl: what trained the run from which agent step on (command, git
    revision, time); empty for runs from before the file existed."""
    source: Path | None = None
    """The ``curves.json`` of ``scripts/figure5.py`` the run was read from, where its own folder is not
    among the inputs (``None``: read from the run folder)."""


@dataclass
class PlanFile:
    """A ``plan.png`` and the ``plan.json`` beside it."""

    png: Path
    data: dict[str, Any]


@dataclass
class Benchmark:
    """One benchmark.json of ``gantree eval-planner``, whatever its file name (its content says what it is)."""

    path: Path
    data: dict[str, Any]

    @property
    def game(self) -> str:
        return str(self.data["state_meta"].get("game", "?"))


@dataclass
class Found:
    """Everything the scan found, and the files it could not use (with why)."""

    predictions: list[Prediction] = field(default_factory=list)
    figures: list[FigureSet] = field(default_factory=list)
    evaluations: list[Evaluation] = field(default_factory=list)
    runs: list[AgentRun] = field(default_factory=list)
    plans: list[PlanFile] = field(default_factory=list)
    benchmarks: list[Benchmark] = field(default_factory=list)
    skipped: list[tuple[Path, str]] = field(default_factory=list)
    read: int = 0
    """How many files under the inputs the report reads (:func:`report_inputs`): a file removed since a page
    was made changes it."""


# --- labels and order -------------------------------------------------------------------------------------
def game_name(game: str) -> str:
    """``ms_pacman`` -> ``Ms.Pacman`` (the paper's spelling), unknown games title-cased."""
    return GAME_NAMES.get(game, game.replace("_", " ").title())


def game_key(game: str) -> tuple[int, str]:
    return (GAME_ORDER.index(game), "") if game in GAME_ORDER else (len(GAME_ORDER), game)


def base_model(model: str) -> str:
    """eval-model names a second model of the same kind with a prime (``gan'``): its kind is ``gan``."""
    return model.rstrip("'")


def model_key(model: str) -> tuple[int, str, bool]:
    """Known kinds in MODEL_ORDER, then others by name; a model's shuffled-action row right after it."""
    shuffled = model.endswith(SHUFFLED)
    name = model.removesuffix(SHUFFLED)
    base = base_model(name)
    return (MODEL_ORDER.index(base) if base in MODEL_ORDER else len(MODEL_ORDER), name, shuffled)


def agent_label(tree: bool, depth: Any, model: str, search: str | None = None) -> str:
    """``DQN`` or ``DQN + tree d=D over X`` (``search``: how the planner names itself, e.g. ``MCTS 64
    simulations, depth <= 8``; the tree's before planners named themselves); the oracle is named as the
    real emulator, an upper bound."""
    if not tree:
        return "DQN"
    return f"DQN + {search or f'tree d={depth}'} over {ORACLE if model == 'oracle' else model}"


def label_key(label: str) -> tuple[int, str]:
    """DQN first, then trees over learned models, copy-last, and the oracle last (it bounds the others)."""
    if label == "DQN" or label.startswith("DQN, "):
        return 0, label
    model = label.split(" over ", 1)[1] if " over " in label else ""  # "copy (ties within 0.02), ..."
    if model.startswith(ORACLE):
        return 3, label
    return (2 if model == "copy" or model.startswith(("copy ", "copy,")) else 1), label


def dynamics_name(dynamics: Any, run_folder: Path) -> str:
    """The tree's model of an agent run: ``copy``, ``oracle``, or the kind of a dynamics checkpoint.

    A checkpoint's kind (gan, l2, ...) is read from the config.json of the train-model run it came from
    when that is found (its path is as the run recorded it: from where it ran, or from the run folder);
    otherwise the file name stands for it (``pretrained/pong/gan.pt`` -> ``gan``).
    """
    name = str(dynamics or "copy")
    if name in BUILT_IN_DYNAMICS:
        return name
    checkpoint = Path(name)
    for folder in (checkpoint.parent, run_folder / checkpoint.parent):
        config = read_json(folder / "config.json")
        if isinstance(config, dict) and isinstance(config.get("model"), str):
            return config["model"]
    return checkpoint.parent.name if checkpoint.stem == "model" and checkpoint.parent.name else checkpoint.stem


# --- scanning ---------------------------------------------------------------------------------------------
def _files(inputs: list[Path]) -> list[Path]:
    """Every file under the inputs (or the input file itself), each once."""
    seen: dict[Path, Path] = {}
    for root in inputs:
        if root.is_file():
            seen.setdefault(root.resolve(), root)
            continue
        for folder, subfolders, names in os.walk(root):
            subfolders[:] = sorted(d for d in subfolders if not d.startswith(".") and d not in SKIPPED_FOLDERS)
            for name in sorted(names):
                path = Path(folder) / name
                seen.setdefault(path.resolve(), path)
    return list(seen.values())


READ_IMAGES = ("figure3.png", "figure4.png", "rollout.gif", "plan.png")
"""The images a report embeds; of the other files it reads only JSON (``.json``, ``.jsonl``)."""


def is_read(path: Path) -> bool:
    """Whether the report may read a file of this name (a result file, or an image it embeds)."""
    return path.suffix in (".json", ".jsonl") or path.name in READ_IMAGES


def report_inputs(inputs: list[Path]) -> list[Path]:
    """Every file under ``inputs`` that the report may read: a page older than any of them is stale."""
    return [p for p in _files(inputs) if is_read(p)]


def scan(inputs: list[Path]) -> Found:
    """Find and parse the report's inputs under ``inputs``; never raises for a malformed file."""
    files = _files(inputs)  # walked once: the files parsed and the count of those read
    found = Found(read=sum(map(is_read, files)))
    figure_sets: dict[Path, FigureSet] = {}
    for path in files:
        name = path.name
        if name == "metrics.json":
            _add(found, path, _prediction)
        elif name == "evaluation.json":
            _add(found, path, _evaluation)
        elif name == "metrics.jsonl":
            _add(found, path, _agent_run)
        elif name == "curves.json":
            _add(found, path, _curve_records)
        elif name.endswith(".json") and name not in NOT_BENCHMARKS:
            _benchmark(found, path)
        elif name == "plan.png":
            _add(found, path, _plan)
        elif name in ("figure3.png", "figure4.png", "rollout.gif"):
            if path.parent.resolve() not in figure_sets:  # its figures.json, read once per folder
                provenance = read_json(path.parent / "figures.json")
                figure_sets[path.parent.resolve()] = FigureSet(
                    folder=path.parent, provenance=provenance if isinstance(provenance, dict) else None)
            figures = figure_sets[path.parent.resolve()]
            setattr(figures, {"figure3.png": "figure3", "figure4.png": "figure4", "rollout.gif": "rollout"}[name], path)
            if name == "figure4.png":
                data = read_json(path.with_suffix(".json"))
                figures.figure4_json = data if isinstance(data, dict) else None
    folders = {run.folder.resolve() for run in found.runs if run.source is None}
    found.runs = [run for run in found.runs if run.source is None  # a run folder given beside its record wins
                  or not _recorded_folders(run) & folders]
    found.figures = sorted(figure_sets.values(), key=lambda f: str(f.folder))
    found.predictions.sort(key=lambda p: (game_key(p.game), str(p.path)))
    found.evaluations.sort(key=lambda e: (game_key(str(e.data.get("game", ""))), label_key(e.label), str(e.path)))
    found.runs.sort(key=lambda r: (game_key(r.game), label_key(r.label), str(r.config.get("seed")), str(r.folder)))
    found.benchmarks.sort(key=lambda b: (game_key(b.game), str(b.path)))
    return found


def _recorded_folders(run: AgentRun) -> set[Path]:
    """Where the run folder a curves.json record names may lie: as recorded (from where figure5.py ran,
    or absolute), relative to a folder above the curves.json, or as ``figure5.py --keep-runs`` copied it
    (``runs/<name>`` beside the curves.json)."""
    recorded = run.folder.expanduser()
    if run.source is None:
        return {recorded.resolve()}
    kept = (run.source.parent / "runs" / recorded.name).resolve()
    if recorded.is_absolute():
        return {recorded.resolve(), kept}
    return {recorded.resolve(), kept} | {(above / recorded).resolve() for above in run.source.resolve().parents}


def _add(found: Found, path: Path, parse) -> None:
    """Parse one file into ``found``; a file of the wrong format is listed as skipped, with why."""
    try:
        parse(found, path)
    except SkipFile as why:
        found.skipped.append((path, str(why)))
    except (TypeError, KeyError, ValueError, AttributeError) as error:  # a field of another type than written
        found.skipped.append((path, f"a malformed field ({type(error).__name__}: {first_line(error)})"))


class SkipFile(Exception):
    """A file with a report input's name that cannot be used; the message says why."""


def _prediction(found: Found, path: Path) -> None:
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("metrics"), dict) or "game" not in data:
        raise SkipFile("not a gantree eval-model metrics.json (no game and metrics)")
    metrics: dict[str, dict[int, dict[str, float]]] = {}
    for model, per_horizon in data["metrics"].items():
        if not isinstance(per_horizon, dict):
            continue
        rows = {int(h): m for h, m in per_horizon.items() if str(h).isdigit() and isinstance(m, dict)}
        if rows:
            metrics[str(model)] = dict(sorted(rows.items()))
    if not metrics:
        raise SkipFile("metrics.json holds no per-horizon metrics")
    models = [m for m in data.get("models", []) if m in metrics]
    models += [m for m in metrics if m not in models]
    windows = data.get("windows")
    found.predictions.append(Prediction(
        path=path, game=str(data["game"]), split=str(data.get("split", "?")),
        windows=windows if isinstance(windows, int) else None, models=sorted(models, key=model_key),
        metrics=metrics, info=data.get("info") if isinstance(data.get("info"), dict) else {}))


def _evaluation(found: Found, path: Path) -> None:
    data = read_json(path)
    if not isinstance(data, dict) or "score_mean" not in data or "game" not in data:
        raise SkipFile("not a gantree evaluate evaluation.json (no game and score_mean)")
    # the fields the page reads later: of another type, the file is not used (rather than a failing page)
    counts = [data.get(key) for key in ("episodes", "truncated_episodes", "distinct_games", "max_episode_steps")]
    scores = data.get("scores", [])
    if not all(c is None or (isinstance(c, int) and not isinstance(c, bool)) for c in counts) or \
            not (isinstance(scores, list) and all(is_number(x) for x in scores)):
        raise SkipFile("evaluation.json with a malformed field (episodes, scores, truncated or distinct games)")
    found.evaluations.append(Evaluation(path=path, data=data))


def _agent_run(found: Found, path: Path) -> None:
    config = read_json(path.parent / "config.json")
    if not isinstance(config, dict):
        raise SkipFile("metrics.jsonl without a readable config.json beside it")
    if "planner" not in config:
        # A train-model run has the same files; its curves (losses) are not in this report.
        raise SkipFile("not an agent run (a dynamics training run?): its config.json names no planner")
    evals = [record for record in read_json_lines(path) if record.get("event") == "eval"
             and is_number(record.get("score_mean")) and is_number(record.get("agent_steps"))]
    if not evals:
        raise SkipFile("agent run with no evaluation record yet")
    evals.sort(key=lambda r: r["agent_steps"])
    game = str((config.get("env_settings") or {}).get("game") or config.get("game", "?"))
    planner = str(config.get("planner", "none"))
    search = None if planner == "tree" else f"{planner.upper()} depth <= {config.get('depth', 1)}"
    label = agent_label(planner != "none", config.get("depth", 1), dynamics_name(config.get("dynamics"), path.parent),
                        search)
    protocol = (config.get("env_settings") or {}).get("protocol", "paper")
    if protocol != "paper":  # another game than the paper's: another agent, never pooled with it
        label += f", {protocol} protocol"
    starts = [r for r in read_json_lines(path.parent / "provenance.jsonl") if is_number(r.get("agent_steps"))]
    found.runs.append(AgentRun(folder=path.parent, config=config, evals=evals,
                               finished=(path.parent / "summary.json").exists(), game=game, label=label,
                               starts=starts))



def is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _plan(found: Found, path: Path) -> None:
    data = read_json(path.with_suffix(".json"))
    if not isinstance(data, dict):
        raise SkipFile("plan.png without a readable plan.json beside it")
    found.plans.append(PlanFile(png=path, data=data))


NOT_BENCHMARKS = {"config.json", "summary.json", "meta.json", "figure4.json", "figures.json", "plan.json",
                  "states-meta.json"}
"""JSON files other commands write: never a benchmark, so not read to find out."""
BENCHMARK_MAX_BYTES = 20_000_000


def _benchmark(found: Found, path: Path) -> None:
    """A JSON file that is a benchmark.json of eval-planner (any name) is kept; any other is left alone."""
    try:
        if path.stat().st_size > BENCHMARK_MAX_BYTES:
            return
    except OSError:
        return
    data = read_json(path)
    if is_benchmark(data):
        found.benchmarks.append(Benchmark(path=path, data=data))


def _curve_records(found: Found, path: Path) -> None:
    """The runs a ``curves.json`` of ``scripts/figure5.py`` records (game, agent, seed, finished, and every
    evaluation's agent steps, frames and game scores), for results that keep that file, not the runs."""
    data = read_json(path)
    keys = ("game", "agent", "seed", "folder", "finished", "evaluations")
    if not isinstance(data, list) or not data or not all(isinstance(r, dict) and all(k in r for k in keys)
                                                         for r in data):
        raise SkipFile("not a curves.json of scripts/figure5.py (a list of runs with game, agent, seed, evaluations)")
    runs = []  # added once every record is read: a file is used whole or not at all
    for record in data:
        evals = [{**e, "score_std": statistics.pstdev(e["scores"])} for e in record["evaluations"]
                 if isinstance(e, dict) and is_number(e.get("score_mean")) and is_number(e.get("agent_steps"))
                 and e.get("scores")]
        if not evals:
            continue
        config = {"game": record["game"], "seed": record["seed"], "agent_steps": record.get("agent_steps_planned")}
        frames, steps = evals[-1].get("frames"), evals[-1]["agent_steps"]
        if is_number(frames) and steps > 0:
            config["env_settings"] = {"frameskip": round(frames / steps)}
        runs.append(AgentRun(folder=Path(str(record["folder"])), config=config,
                             evals=sorted(evals, key=lambda e: e["agent_steps"]), finished=bool(record["finished"]),
                             game=str(record["game"]), label=str(record["agent"]), source=path))
    found.runs.extend(runs)

