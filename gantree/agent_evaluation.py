"""``gantree evaluate``: an evaluation folder (evaluation.json, evaluation.md, and the game log that makes
it resumable), its games played in one process, N at a time in one process (``--envs``), or in worker
processes (``--workers``); and the agent tables' rows.
"""

from __future__ import annotations

import json
import multiprocessing
import queue
import time
from collections.abc import Callable
from concurrent import futures
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from .agents import Agent, AgentBatch, load_agent
from .configs import EvaluateConfig
from .devices import resolve_device
from .envs import AtariEnv, EnvSettings
from .errors import UsageError
from .files import atomic_write_json, atomic_write_text
from .models.kinds import BUILT_IN_DYNAMICS, refuse_bf16_without_learned
from .models.learned import load_dynamics
from .planning.mcts import MCTSConfig
from .planning.registry import PLANNERS, planner_entry
from .planning.rule import describe_member_rules, describe_rule
from .playing import evaluate_agent, evaluation_settings, game_statistics, play_games
from .processes import die_with_parent
from .progress import GameProgress
from .results import games_played, override_share, planner_and_model, standard_error
from .shipped import model_file_digest
from .video import VideoWriter

__all__ = ["AGENT_TABLE_HEADER", "agent_table_row", "evaluate_to_folder", "game_revisions", "pool_evaluations"]


def evaluate_to_folder(cfg: EvaluateConfig, command: str | None = None,
                       restart_stale: bool = False) -> tuple[dict[str, Any], str]:
    """``gantree evaluate``: play ``cfg.episodes`` full games, write ``cfg.out``/evaluation.json and
    evaluation.md (the options are :class:`~gantree.configs.EvaluateConfig`'s; ``command``: the command
    line recorded as provenance; ``restart_stale``: with ``resume``, a game log that cannot be resumed, made
    with other settings or holding more games, is started again instead of refused, as ``gantree experiment``
    remakes a stale output).

    Each finished game is appended to ``out``/episodes.jsonl as it ends, so with ``resume`` an evaluation
    stopped part way plays only the games it is missing (same settings and the same agent and model files,
    by digest, required: a file moved elsewhere resumes), and a finished one is
    extended to a larger ``episodes`` by playing only the new games. With ``workers`` > 1
    the games are played in that many processes (one thread each): the same games as one process up to
    floating-point near-ties, which can differ between thread counts. Returns the result (what
    evaluation.json holds) and its markdown table row.
    """
    from .provenance import git_revision

    git_revision()  # the code as it starts, not as the checkout is when the games end
    tree = planner_entry(cfg.planner).needs_model  # it plans over --dynamics
    if not tree and cfg.dynamics not in ("copy", None):  # "copy" is the option's default: not told from one left out
        raise UsageError(f"--dynamics {cfg.dynamics} given without a planner that uses it: pass --planner tree or mcts")
    refuse_bf16_without_learned(cfg.bf16, [cfg.dynamics, *(cfg.members or [])] if tree else [],
                                f"this planner has none (--planner {cfg.planner}, --dynamics {cfg.dynamics})")
    out, games_file = _check_evaluation_folder(cfg)
    settings = load_agent(cfg.agent, device="cpu").settings  # only its env settings: no device to set up
    if settings is None:
        raise UsageError(f"{cfg.agent}: the agent checkpoint records no env settings")
    settings = evaluation_settings(settings, cfg.protocol, cfg.max_episode_steps)  # recorded as the agent's noop_max
    played_settings = replace(settings, noop_max=cfg.noop_max)
    env = AtariEnv(played_settings)
    options = _planner_options(cfg)
    loader = dict(path=cfg.agent, planner=cfg.planner, depth=cfg.depth, dynamics=cfg.dynamics if tree else None,
                  tie_tolerance=cfg.tie_tolerance, blend=cfg.blend, device=cfg.device, options=options,
                  bf16=cfg.bf16)
    agent = _load_evaluated_agent(loader, env)
    recorded, digests = _recorded_settings(cfg, agent, settings, options, tree)
    played = _open_game_log(cfg, out, games_file, recorded, restart_stale)

    def keep(record: dict[str, Any]) -> None:
        record["git_revision"] = git_revision()  # a resumed row's games may come from several revisions
        with games_file.open("a") as handle:
            handle.write(json.dumps(record) + "\n")

    video_path = out / "episode0.mp4" if cfg.video and 0 not in played else None
    with GameProgress(cfg.episodes, len(played), enabled=not cfg.quiet) as progress:
        if cfg.workers > 1 and cfg.episodes - len(played) > 1:
            loader.update(settings=played_settings, epsilon=cfg.epsilon)
            _play_in_workers(loader, cfg, played, video_path, keep, progress)
            video_path = None
        batch, envs = _batch_of(agent, env, loader, cfg.envs)
        result = evaluate_agent(batch, envs, cfg.episodes, cfg.seed, epsilon=cfg.epsilon, video=video_path,
                                played=played, on_episode=keep, progress=progress)
    result.update(game=settings.game, protocol=settings.protocol, noop_max=cfg.noop_max,
                  max_episode_steps=settings.max_episode_steps, dynamics=cfg.dynamics if tree else None,
                  dynamics_precision=recorded.get("dynamics_precision"),
                  **digests, agent_path=str(cfg.agent), command=command, git_revision=git_revision(),
                  game_revisions=_revisions_of(games_file, recorded))
    atomic_write_json(out / "evaluation.json", result)
    line = agent_table_row(result)
    atomic_write_text(out / "evaluation.md", AGENT_TABLE_HEADER + line + "\n")
    return result, line


def game_revisions(records) -> dict[str, int]:
    """How many of the games ``records`` (in game order) were played under each git revision, in order of
    first game (``unrecorded``: games logged before each game kept its revision)."""
    counts: dict[str, int] = {}
    for record in records:
        revision = record.get("git_revision", "unrecorded")
        counts[revision] = counts.get(revision, 0) + 1
    return counts


def _revisions_of(games_file: Path, recorded: dict[str, Any]) -> dict[str, int]:
    """:func:`game_revisions` of the games in an evaluation's log."""
    games = _played_games(games_file, recorded)
    return game_revisions([games[k] for k in sorted(games)])


def _planner_options(cfg: EvaluateConfig) -> dict[str, Any]:
    """The planner's own options an evaluation passes and records; ``--simulations`` at MCTS's default is
    recorded as left out (a resume with it spelled out plays the same games)."""
    at_default = cfg.planner == "mcts" and cfg.simulations == MCTSConfig.simulations
    simulations = None if at_default else cfg.simulations
    return {name: value for name, value in (("simulations", simulations), ("members", cfg.members))
            if value is not None}


def _recorded_settings(cfg: EvaluateConfig, agent: Agent, settings: EnvSettings, options: dict[str, Any],
                       tree: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    """What the game log's head records of an evaluation (resume compares it), and the files' digests
    among it. The rule is ``agent``'s as resolved from the options and the model's defaults."""
    rule = agent.planner.settings() if tree else {}
    precision = _learned_precision(agent.planner)
    digests = {"agent_sha1": _model_digest(cfg.agent, "agent"),
               "dynamics_sha1": _model_digest(cfg.dynamics, "dynamics") if tree else None,
               **({"members_sha1": [_model_digest(m, "dynamics") for m in cfg.members]} if cfg.members else {})}
    recorded = {"agent_path": str(cfg.agent), "planner": cfg.planner, "depth": rule.get("depth", 0),
                "dynamics": cfg.dynamics if tree else None, "tie_tolerance": rule.get("tie_tolerance"),
                "blend": rule.get("blend"), **({"gamma": agent.planner.gamma} if tree else {}),
                "settings": settings.to_dict(), "noop_max": cfg.noop_max,
                "epsilon": float(cfg.epsilon), "seed": cfg.seed, **digests,
                **({"planner_options": options} if options else {}),
                **({"dynamics_precision": precision} if precision is not None else {})}
    return recorded, digests


def _open_game_log(cfg: EvaluateConfig, out: Path, games_file: Path, recorded: dict[str, Any],
                   restart_stale: bool = False) -> dict[int, dict[str, Any]]:
    """The games already played (with ``resume``: those of ``games_file`` made with ``recorded``'s
    settings, else none), after (re)writing the log as its settings line and those games. With
    ``restart_stale`` a log that cannot be resumed is started again (see :func:`evaluate_to_folder`)."""
    try:
        played = _played_games(games_file, recorded) if cfg.resume and games_file.exists() else {}
        beyond = sorted(k for k in played if k >= cfg.episodes)
        if beyond:  # resuming with fewer games would drop played ones from the log
            raise UsageError(f"cannot resume {out} with --episodes {cfg.episodes}: its log already holds game "
                             f"{beyond[-1]}; pass --episodes {beyond[-1] + 1} or more")
    except UsageError as refused:
        if not restart_stale:
            raise
        print(f"{out}: {refused}; playing its games again")
        played = {}
        cfg = replace(cfg, overwrite=True)  # the old evaluation's files go with its log
    out.mkdir(parents=True, exist_ok=True)
    if cfg.overwrite:  # a run stopped part way must not leave the old evaluation's row beside its new log
        for stale in ("evaluation.json", "evaluation.md", "episode0.mp4"):
            (out / stale).unlink(missing_ok=True)
    # A line cut short by a kill is dropped: that game is played again.
    atomic_write_text(games_file, "".join(json.dumps(line) + "\n" for line in
                                          [{"settings": recorded}, *(played[k] for k in sorted(played))]))
    if 0 < len(played) < cfg.episodes:
        print(f"{out}: resuming, {len(played)} of {cfg.episodes} games already played")
    return played


def _check_evaluation_folder(cfg: EvaluateConfig) -> tuple[Path, Path]:
    """The evaluation's options that need no model, and its folder: refused where it would overwrite a
    finished or partial evaluation without --overwrite / --resume. Returns the folder and its game log."""
    if not isinstance(cfg.episodes, int) or cfg.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {cfg.episodes}")
    if not isinstance(cfg.workers, int) or cfg.workers < 1:
        raise UsageError(f"--workers must be an integer >= 1, got {cfg.workers!r}")
    if not isinstance(cfg.envs, int) or not 1 <= cfg.envs <= 256:
        raise UsageError(f"--envs must be an integer in 1..256, got {cfg.envs!r}")
    if cfg.envs > 1 and cfg.workers > 1:
        raise UsageError("--envs and --workers both above 1: choose one (--envs N plays N games in one process, "
                         "--workers N in N processes)")
    if not 0 <= cfg.noop_max <= 1000:
        raise UsageError(f"--noop-max must be in 0..1000, got {cfg.noop_max}")
    resolve_device(cfg.device)
    out = Path(cfg.out)
    if cfg.overwrite and cfg.resume:
        raise UsageError("--overwrite and --resume contradict each other: choose one")
    games_file = out / "episodes.jsonl"
    if not cfg.overwrite and (out / "evaluation.json").exists():
        if not cfg.resume:
            raise UsageError(f"{out} already holds evaluation.json; pass --overwrite, choose another --out, or "
                             f"--resume with more --episodes to extend it")
        finished = _finished_games(out / "evaluation.json")
        if cfg.episodes <= finished:
            raise UsageError(f"{out} already holds a finished evaluation (evaluation.json) of {finished} games; "
                             f"pass --episodes above {finished} to extend it, --overwrite, or another --out")
        if not games_file.exists():
            raise UsageError(f"cannot extend {out}: its game log ({games_file.name}) is gone; pass --overwrite")
    if games_file.exists() and not (cfg.resume or cfg.overwrite):
        raise UsageError(f"{out} holds a partial evaluation ({games_file.name}); pass --resume to finish it or "
                         f"--overwrite to start again")
    return out, games_file


def _model_digest(path: str | Path | None, kind: str) -> str | None:
    """The file digest of a checkpoint given by path or shipped name (``None`` for copy / oracle)."""
    return None if path is None or str(path) in BUILT_IN_DYNAMICS else model_file_digest(path, kind)


def _finished_games(path: Path) -> int:
    """How many games the finished evaluation ``path`` (evaluation.json) holds."""
    try:
        return int(json.loads(path.read_text())["episodes"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UsageError(f"{path} is not a gantree evaluation ({err}); pass --overwrite or choose another --out") \
            from None


def _batch_of(agent: Agent, env: AtariEnv, loader: dict[str, Any], count: int) -> tuple[AgentBatch, list[AtariEnv]]:
    """``count`` agents and envs playing side by side: ``agent`` shared where its planner plans many roots at
    once, else (a live emulator) one agent of ``loader``'s per env."""
    envs = [env] + [AtariEnv(env.settings) for _ in range(count - 1)]
    if count > 1 and getattr(agent.planner.model, "max_roots", None) == 1:
        planners = [agent.planner] + [_load_evaluated_agent(loader, e).planner for e in envs[1:]]
        return AgentBatch(agent, count, planners, rngs=[agent.rng] * count), envs
    return AgentBatch(agent, count, rngs=[agent.rng] * count), envs


def _learned_precision(planner) -> str | None:
    """``bf16`` or ``fp32``: the precision the planner's learned models predict in (a consensus: all its
    members'; ``mixed`` where they differ); ``None`` without a learned model."""
    models = [tree.model for tree in getattr(planner, "trees", None) or [planner]]
    flags = {getattr(getattr(m, "dynamics", m), "bf16", None) for m in models if m is not None} - {None}
    if not flags:
        return None
    return "mixed" if len(flags) > 1 else "bf16" if flags.pop() else "fp32"


def _load_evaluated_agent(loader: dict[str, Any], env: AtariEnv) -> Agent:
    """The agent of an evaluation from its loader (the options a worker process loads it with too)."""
    dynamics, options = loader["dynamics"], dict(loader["options"])
    if loader.get("bf16") is not None:  # learned models loaded here, in the precision asked for
        def learned(name):
            if str(name) in BUILT_IN_DYNAMICS:
                return name
            return load_dynamics(name, bf16=loader["bf16"], device=loader["device"])

        dynamics = None if dynamics is None else learned(dynamics)
        if "members" in options:
            options["members"] = [learned(m) for m in options["members"]]
    return load_agent(loader["path"], planner=loader["planner"], depth=loader["depth"], dynamics=dynamics,
                      env=env, tie_tolerance=loader["tie_tolerance"], blend=loader["blend"], device=loader["device"],
                      **options)


def _play_in_workers(loader: dict[str, Any], cfg: EvaluateConfig, played: dict[int, dict[str, Any]],
                     video_path: Path | None, keep: Callable[[dict[str, Any]], None], progress: GameProgress) -> None:
    """Play the games missing from ``played`` in ``cfg.workers`` processes, adding each to the game log as it
    ends (a stopped evaluation keeps every finished game; readers key the games by number)."""
    missing = [k for k in range(cfg.episodes) if k not in played]
    context = multiprocessing.get_context("spawn")  # safe whatever the parent has imported
    steps = context.Queue()  # the workers' games in progress, for the parent's bar or status lines
    every_s = progress.every_s if progress.enabled else None
    with futures.ProcessPoolExecutor(min(cfg.workers, len(missing)), mp_context=context, initializer=_init_worker,
                                     initargs=(loader, steps, every_s)) as pool:
        pending = {pool.submit(_worker_game, episode, cfg.seed, video_path): episode for episode in missing}
        while pending:
            try:
                progress.step(*steps.get(timeout=1.0))
            except queue.Empty:
                pass
            for game in sorted((g for g in pending if g.done()), key=pending.get):
                del pending[game]
                record = game.result()
                played[record["episode"]] = record
                keep(record)
                progress.game_done(record)


AGENT_TABLE_HEADER = ("| game | agent | raw score (mean ± std) | s.e. | episodes | overrides | ms per decision |\n"
                      "|---|---|---|---|---|---|---|\n")
"""The header of the agent tables: one row per ``gantree evaluate`` (:func:`agent_table_row`)."""


def agent_table_row(result: dict[str, Any]) -> str:
    """The agent-table row of an evaluation (what evaluation.json holds; older files lack the blend, the
    standard error and the override rate: the blend is then 1, the others are computed or shown as -); the
    overrides column is :func:`gantree.results.override_share`."""
    planned = result.get("depth", 0) > 0
    what = "DQN"
    if planned:
        members = (result.get("planner_options") or {}).get("members")
        rule = describe_member_rules(members) if members else describe_rule(result.get("blend"), result["tie_tolerance"])
        search = result.get("search_label") or f"tree d={result['depth']}"  # files before MCTS: the tree
        what = f"DQN + {search} over {result['dynamics']} ({rule})"
    if result.get("protocol", "paper") != "paper":
        what += f", {result['protocol']} protocol"
    if result.get("epsilon"):  # random actions besides the agent's: another agent than the greedy one
        what += f", epsilon {result['epsilon']:g}"
    what += {"bf16": ", the model in bf16", "mixed": ", models in bf16 and fp32"}.get(result.get("dynamics_precision"), "")
    sem = standard_error(result)
    games, overrides = games_played(result), override_share(result)
    return (f"| {result['game']} | {what} | {result['score_mean']:.1f} ± {result['score_std']:.1f} | "
            f"{'-' if sem is None else f'{sem:.1f}'} | {games} | {overrides} | {result['latency_ms']['mean']:.1f} ms |")


UNRECORDED_BEFORE = ("dynamics_precision",)
"""Settings that game logs written before they were recorded lack: such a log matches any value of them
(resumed, its header then records the value it was resumed with)."""

PLAYED_BEFORE = {"gamma": 0.99}
"""Settings that game logs written before they were recorded lack, with the value every such log was played
at (planners discounted at 0.99 whatever the agent's own gamma)."""


def _normalised_header(header: dict[str, Any]) -> dict[str, Any]:
    """A game log's settings as the current code records them: the settings of :data:`PLAYED_BEFORE` filled
    in where a planner's log lacks them, and an MCTS log's ``--simulations`` at the default left out."""
    if header.get("planner") in PLANNERS and planner_entry(header["planner"]).needs_model:
        for key, value in PLAYED_BEFORE.items():
            header.setdefault(key, value)
    options = header.get("planner_options")
    if header.get("planner") == "mcts" and isinstance(options, dict) \
            and options.get("simulations") == MCTSConfig.simulations:
        options = {k: v for k, v in options.items() if k != "simulations"}
        header["planner_options"] = options
        if not options:
            del header["planner_options"]
    return header


def _played_games(path: Path, recorded: dict[str, Any], lines: list[str] | None = None) -> dict[int, dict[str, Any]]:
    """The finished games of a partial evaluation, after checking it was made with ``recorded``'s
    settings (a line cut short by a kill is dropped: that game is played again). Model files are compared
    by the digests the log records, so a model moved or copied to another path resumes. ``lines``: the
    log's lines, already read."""
    lines = _log_lines(path) if lines is None else lines
    header = log_settings(path, lines)
    moved = _moved_files(header, recorded)  # before the defaults: a log without digests proves no move
    for key in ("agent_sha1", "dynamics_sha1", *UNRECORDED_BEFORE):  # logs from before these keys
        header.setdefault(key, recorded.get(key))
    differ = sorted(k for k in set(header) | set(recorded) if k not in moved and header.get(k) != recorded.get(k))
    if differ:
        raise UsageError(f"cannot resume {path.parent}: its games were played with other settings "
                         f"({', '.join(differ)}); pass --overwrite to start again")
    games: dict[int, dict[str, Any]] = {}
    for line in lines[1:]:
        try:
            record = json.loads(line)
            games[int(record["episode"])] = record
        except (ValueError, KeyError, TypeError):
            continue
    return games


DIGEST_KEYS = ("agent_sha1", "dynamics_sha1", "members_sha1")
"""The model files' digests an evaluation records (evaluation.json, and its game log's head from when they
were added)."""


def _with_digests(header: dict[str, Any], result: dict[str, Any]) -> dict[str, Any]:
    """A game log's settings with its evaluation.json's digests (the log's own where that lacks them)."""
    return {**header, **{key: result.get(key) or header.get(key) for key in DIGEST_KEYS}}


def _moved_files(header: dict[str, Any], recorded: dict[str, Any]) -> tuple[str, ...]:
    """The path settings whose files the digests show to be the same in ``header`` and ``recorded``: a
    model copied or moved elsewhere is still the model the games were played with."""
    def same(key: str) -> bool:
        return header.get(key) is not None and header.get(key) == recorded.get(key)

    return (*(("agent_path",) if same("agent_sha1") else ()), *(("dynamics",) if same("dynamics_sha1") else ()),
            *(("planner_options",) if same("members_sha1") and _without_members(header) == _without_members(recorded)
              else ()))


def _log_lines(path: Path) -> list[str]:
    """The lines of game log ``path``."""
    try:
        return path.read_text().splitlines()
    except FileNotFoundError:
        raise UsageError(f"{path.parent} holds no game log ({path.name})") from None
    except (OSError, UnicodeDecodeError):
        raise UsageError(f"{path} is not a gantree evaluation's game log; remove it or pass --overwrite") from None


def log_settings(path: Path, lines: list[str] | None = None) -> dict[str, Any]:
    """The settings line at the head of game log ``path`` (``lines``: its lines, already read)."""
    lines = _log_lines(path) if lines is None else lines
    try:
        header = json.loads(lines[0])["settings"] if lines else None
    except (ValueError, KeyError, TypeError):
        header = None
    if not isinstance(header, dict):
        raise UsageError(f"{path} is not a gantree evaluation's game log; remove it or pass --overwrite")
    header.setdefault("blend", 1.0 if header.get("planner") == "tree" else None)  # logs from before the blend
    return _normalised_header(header)


POOL_IGNORABLE = ("agent_path", "dynamics")
"""The game-log settings a pool may be told to ignore: the files' paths, for one file at two paths in logs from
before their digests were recorded (the seed always differs; digests, the rule, the env settings, epsilon and
the no-op limit never may: those games were not played alike)."""


def pool_evaluations(folders: list[str | Path], ignore: tuple[str, ...] = ()) -> dict[str, Any]:
    """One result (as evaluation.json holds) from the games of several finished evaluations of one agent
    with one rule, played on different games (e.g. ``--seed 0 --episodes 6`` and ``--seed 6 --episodes
    24``): their game logs' records pooled in game order. Refused where the logs' settings differ (apart
    from the seed, and the settings named in ``ignore``, e.g. ``dynamics`` for one model file at two
    paths where the evaluations predate its digest) or two folders played the same game (env seed = seed
    + game number), or the agent or model files' digests differ (one path, retrained in between). Agent and
    model paths may differ where both evaluations recorded the same file digest. With
    epsilon 0 the pooled games are those of one evaluation from the lowest seed (game k of ``--seed s`` is
    env seed s + k); with epsilon > 0 the random actions of game k are drawn from (s, k), so they are other
    draws on the same env seeds."""
    if len(folders) < 2:
        raise UsageError("pooling needs at least two evaluation folders")
    unknown = sorted(set(ignore) - set(POOL_IGNORABLE))
    if unknown:
        raise UsageError(f"--ignore {', '.join(unknown)}: not a setting that may differ in a pool (only the files' "
                         f"paths may: {', '.join(POOL_IGNORABLE)})")
    pooled: dict[int, dict[str, Any]] = {}
    results: list[dict[str, Any]] = []
    first, first_header = None, None
    for folder in map(Path, folders):
        if not (folder / "evaluation.json").is_file():
            raise UsageError(f"{folder} holds no finished evaluation (evaluation.json)")
        result = json.loads((folder / "evaluation.json").read_text())
        results.append(result)
        lines = _log_lines(folder / "episodes.jsonl")
        header = log_settings(folder / "episodes.jsonl", lines)
        games = _played_games(folder / "episodes.jsonl", header, lines)
        if sorted(games) != list(range(result["episodes"])):
            raise UsageError(f"{folder}: its game log holds games {_span(games)}, its evaluation.json "
                             f"{result['episodes']} (games 0-{result['episodes'] - 1})")
        if first is None:
            first, first_header = result, header
        mine, theirs = _with_digests(header, result), _with_digests(first_header, first)
        for key in DIGEST_KEYS:  # digests differ: other files, whatever their paths
            if mine.get(key) and theirs.get(key) and mine[key] != theirs[key]:
                raise UsageError(f"cannot pool {folder} with {folders[0]}: played with another model file "
                                 f"({key} {mine[key]} vs {theirs[key]})")
        # the digests are checked above; one file at two paths is one file
        allowed = ("seed", *DIGEST_KEYS, *ignore, *_moved_files(mine, theirs))
        differ = sorted(k for k in set(header) | set(first_header) if k not in allowed
                        and header.get(k) != first_header.get(k)
                        and not (k in UNRECORDED_BEFORE and None in (header.get(k), first_header.get(k))))
        if differ:
            raise UsageError(f"cannot pool {folder} with {folders[0]}: played with other settings ({', '.join(differ)})")
        for number, record in games.items():
            game = header["seed"] + number
            if game in pooled:
                raise UsageError(f"cannot pool {folder}: game {game} (env seed) is also in another folder")
            pooled[game] = record
    stats = game_statistics([pooled[game] for game in sorted(pooled)])
    kept = {k: v for k, v in first.items() if k not in stats and k not in ("command", "git_revision", "search")}
    kept["planner"], kept["model"] = planner_and_model(first)  # an older file's names as summarise_games writes them
    recorded = {result.get("dynamics_precision") for result in results} - {None}  # logs before it match any
    kept["dynamics_precision"] = recorded.pop() if len(recorded) == 1 else first.get("dynamics_precision")
    return {**kept, **stats, "seed": min(pooled), "games": sorted(pooled),
            "pooled_from": [str(folder) for folder in folders], "pooled_ignoring": list(ignore),
            "commands": [result.get("command") for result in results],
            "git_revisions": [result.get("git_revision") for result in results],
            "game_revisions": game_revisions([pooled[game] for game in sorted(pooled)])}


def _without_members(header: dict[str, Any]) -> dict[str, Any]:
    """A game log's planner options but the consensus's member paths."""
    return {k: v for k, v in (header.get("planner_options") or {}).items() if k != "members"}


def _span(games: dict[int, Any]) -> str:
    """``0-5`` for games 0..5, else the numbers."""
    numbers = sorted(games)
    if numbers and numbers == list(range(numbers[0], numbers[-1] + 1)):
        return f"{numbers[0]}-{numbers[-1]}"
    return ", ".join(map(str, numbers)) or "none"


_WORKER: dict[str, Any] = {}
"""A worker process's agent and env (``evaluate --workers``)."""


class _WorkerProgress:
    """A worker's game in progress, sent to the parent (``evaluate --workers``) at most every ``every_s``
    seconds; the parent counts the finished games itself, as it writes them."""

    def __init__(self, steps, every_s: float):
        self.steps, self.every_s = steps, every_s
        self.sent = time.monotonic()

    def step(self, episode: int, agent_steps: int, score: float) -> None:
        now = time.monotonic()
        if now - self.sent >= self.every_s:
            self.sent = now
            self.steps.put((episode, agent_steps, score))

    def game_done(self, record: dict[str, Any]) -> None:
        pass


def _init_worker(loader: dict[str, Any], steps=None, every_s: float | None = None) -> None:
    die_with_parent()  # a killed evaluate leaves no worker playing on
    torch.set_num_threads(1)  # workers run side by side, one per core
    env = AtariEnv(loader["settings"])
    agent = _load_evaluated_agent(loader, env)
    agent.epsilon = float(loader["epsilon"])
    progress = None if steps is None or every_s is None else _WorkerProgress(steps, every_s)
    _WORKER.update(batch=AgentBatch(agent, 1, rngs=[agent.rng]), env=env, progress=progress)


def _worker_game(episode: int, seed: int, video: Path | None) -> dict[str, Any]:
    env, batch, progress = _WORKER["env"], _WORKER["batch"], _WORKER.get("progress")
    if video is None or episode != 0:
        return play_games(batch, [env], [episode], seed, progress=progress)[episode]
    with VideoWriter(video, fps=60 / env.settings.frameskip) as screens:
        return play_games(batch, [env], [episode], seed, screens=screens, progress=progress)[episode]

