"""The offline planning benchmark: how well a planner over a model decides, judged by the tree over the emulator.

A **state set** is a stored sample of the DQN's own epsilon-greedy play (or, with ``behaviour``, of the
DQN planning over a model: the states that planner's own play visits) on game seeds no evaluation
uses (``seed`` 1000 and up by default; evaluations use 0-29), each state labelled once with the
Q-network's root values Q(s, .) and, for every labelled depth d, the *oracle tree's* per-action root
values at that depth with the same Q-network (the emulator's clipped path rewards plus gamma^d max Q
at its leaves). States of even-numbered games form the ``fit`` split, odd ones the ``test`` split:
decision-rule settings are fitted on one and reported on the other. A model that carries a rule (a
``planning.pt`` fitted on another state set) is also scored with that *stored* rule, on both splits.

For a model and depth the benchmark plans from every state with the planner alone (w = 1, tau = 0) once,
stores its per-action root values, and scores any decision rule from them without planning again. The
values planned so far are kept in ``out/partial/`` every few minutes: a stopped benchmark, run again with
the same command, plans only the states it had not reached. The
planner is any model-based one of the registry (:mod:`gantree.planning.registry`): the tree to depth d,
or MCTS to at most d steps down; either is judged by the oracle *tree* at depth d:

- the rule's action is ``choose_actions(decision_scores(Q, V, w, c), greedy, tau)`` (the planner's
  own functions, so the benchmark scores exactly what an agent would do);
- *agreement*: the share of states where it takes the oracle tree's action;
- *regret*: oracle value of the oracle's best action minus oracle value of the chosen one (>= 0),
  its mean, and its ratio to the DQN alone's (< 1: the rule decides better than the DQN);
- the *opportunity* set (the oracle tree and the DQN disagree: where planning can gain) and the
  *risk* set (they agree: where it can lose): agreement on each;
- *override rate* (the rule leaves the DQN's action) and *override precision* (overrides the oracle
  rates above the DQN's action); the *neutral* overrides, to an action the oracle values exactly as the
  DQN's (a twin such as Pong's FIRE for NOOP), and the precision of the others (*effective* precision);
  the opportunity and risk sets judged by value as well (the chosen action has zero regret: the oracle's
  action or its twin);
- *value-difference error*: the mean |.| of the model's centred per-action values minus the
  oracle's (the part of the tree's signal that is model error);
- ms per decision of the planner alone.

The emulator only labels the states here: it never feeds a learned model's decisions.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import sys
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .agents import (
    Agent,
    build_planner,
    check_value_reader,
    load_agent,
    qnet_from_state,
    resolve_dynamics,
    trained_gamma,
)
from .benchmark_table import markdown_table
from .checkpoints import CheckpointError, load_checkpoint, save_checkpoint
from .configs import EvalPlannerConfig
from .envs import AtariEnv
from .errors import UsageError
from .files import (
    ARCHIVE_READ_ERRORS,
    atomic_write,
    atomic_write_json,
    atomic_write_text,
    file_digest,
    make_folder,
    read_json,
)
from .locks import LOCK_FILE, writer_lock
from .models.kinds import BUILT_IN_DYNAMICS, refuse_bf16_without_learned
from .models.learned import load_dynamics, stored_planning_defaults
from .planning.planner import Planner
from .planning.registry import planner_entry
from .planning.rule import FLOAT_TIE, stored_rule_at
from .planning.tree import check_depth, choose_actions, decision_scores
from .playing import evaluation_settings
from .precision import resolve_bf16
from .progress import progress_bar
from .provenance import git_revision
from .shipped import model_file, model_file_digest

STATES_FORMAT = 1
BLENDS = tuple(round(0.1 * k, 1) for k in range(11))
"""The blend weights w the fit tries."""
TOLERANCES = (0.0, 0.001, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.1, 0.2)
"""The trust margins tau the fit tries (value units)."""
PAST_ACTIONS = 3
"""Past actions stored per state (models that see up to 4 actions, the one taken included)."""


# ---------------------------------------------------------------------------------------------
# State sets
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StateSetConfig:
    """How a state set is made (stored in its meta.json, so the same settings regenerate it)."""

    agent: str
    """The agent checkpoint whose epsilon-greedy play visits the states and whose Q labels them."""
    count: int = 2000
    """States to keep."""
    depths: tuple[int, ...] = (1, 2)
    """Depths the oracle tree labels every state at."""
    protocol: str = "agent"
    """agent (the one the agent was trained under), paper or machado."""
    epsilon: float = 0.05
    """Probability of a random action at each agent step of the play."""
    seed: int = 1000
    """Game k is env.reset(seed=seed + k) (evaluations use seeds 0-29: keep this away from them)."""
    stride: int = 8
    """Keep every stride-th agent step's state (neighbouring states are nearly alike)."""
    states_per_game: int = 0
    """Keep at most this many states of one game, then start the next (0: count // 8, so the set
    spans at least 8 games and both splits hold several)."""
    noop_max: int = 30
    """Up to this many random no-op frames at each reset."""
    max_game_steps: int = 5000
    """Cut a game after this many agent steps (Breakout's trees can stall without serving)."""
    gamma: float | None = None
    """Discount of the oracle tree's path rewards and leaves (``None``: the agent's own, from its train
    config; recorded resolved in the set's meta.json, and every planner scored on the set plans at it)."""
    behaviour: str | None = None
    """The play that visits the states: ``None``, the agent's epsilon-greedy DQN; or a model (a dynamics
    checkpoint, ``copy`` or ``oracle``) the agent plans over with the tree at that model's planning
    defaults (e.g. ``pretrained/breakout/planning.pt``), epsilon-greedily: the states a planner's own
    play reaches, such as a Breakout serve it stalls at. The labels are the same either way."""

    def __post_init__(self):
        if self.count < 2:
            raise UsageError(f"--num-states must be >= 2, got {self.count}")
        if not self.depths:
            raise UsageError("a state set needs at least one labelled depth")
        for depth in self.depths:
            check_depth(depth)
        if not 0.0 <= self.epsilon <= 1.0:
            raise UsageError(f"--state-epsilon must be in [0, 1], got {self.epsilon}")
        for name, value, least in (("--state-stride", self.stride, 1), ("--state-per-game", self.states_per_game, 0),
                                   ("max_game_steps", self.max_game_steps, 1)):
            if value < least:
                raise UsageError(f"{name} must be >= {least}, got {value}")


@dataclass
class StateSet:
    """A labelled state set (see the module docstring)."""

    frames: np.ndarray
    """uint8 [S, K, H, W] (or [S, K, C, H, W]): each state's last K frames, oldest first."""
    actions: np.ndarray
    """int64 [S, PAST_ACTIONS]: the actions taken before each state, oldest first (NOOP before the start)."""
    q: np.ndarray
    """float32 [S, A]: the agent's Q(s, .)."""
    oracle: dict[int, np.ndarray]
    """depth -> float64 [S, A]: the oracle tree's root values at that depth."""
    game: np.ndarray
    """int64 [S]: the game each state comes from (its number k: env seed = seed + k)."""
    step: np.ndarray
    """int64 [S]: the agent step of the game at which the state was seen."""
    meta: dict[str, Any]
    """How it was made (StateSetConfig, the agent's digest, game, protocol, git revision)."""

    def __len__(self) -> int:
        return len(self.q)

    @property
    def greedy(self) -> np.ndarray:
        """int64 [S]: the DQN's own action in each state."""
        return self.q.argmax(axis=1)

    def subset(self, index: np.ndarray) -> StateSet:
        """The states at ``index``, in that order."""
        return StateSet(self.frames[index], self.actions[index], self.q[index],
                        {depth: values[index] for depth, values in self.oracle.items()}, self.game[index],
                        self.step[index], self.meta)

    def split(self, name: str) -> np.ndarray:
        """Indices of the ``fit`` (even games), ``test`` (odd games) or ``all`` states."""
        if name == "all":
            return np.arange(len(self))
        if name not in ("fit", "test"):
            raise UsageError(f"split must be fit, test or all, got {name!r}")
        return np.flatnonzero(self.game % 2 == (0 if name == "fit" else 1))


def _label_game(cfg: StateSetConfig, game: int, env: AtariEnv, qnet, planners: dict[int, Planner],
                records: dict[str, list], labels: dict[int, list], behaviour: Agent | None = None) -> None:
    """Play game ``game`` epsilon-greedily (the DQN, or ``behaviour``'s planner) and append every
    ``stride``-th state (up to the set's share per game, or until the set is full) to ``records``, with its
    oracle labels per depth to ``labels``."""
    per_game = cfg.states_per_game or max(1, cfg.count // 8)
    game_states = 0
    rng = np.random.default_rng([cfg.seed, game])
    observation, _ = env.reset(seed=cfg.seed + game)
    frames = np.repeat(observation[None], qnet.cfg.history, axis=0)
    actions = np.zeros(PAST_ACTIONS, np.int64)
    if behaviour is not None:
        behaviour.reset()
    for step in range(cfg.max_game_steps):
        q = qnet.q_values(frames[None])[0].float().numpy()
        if step % cfg.stride == 0:
            for depth, planner in planners.items():
                labels[depth].append(planner.plan(frames).root_values.numpy())
            for name, value in (("frames", frames.copy()), ("actions", actions.copy()), ("q", q),
                                ("game", game), ("step", step)):
                records[name].append(value)
            game_states += 1
            if len(records["q"]) == cfg.count or game_states == per_game:
                return
        explore = rng.random() < cfg.epsilon
        if behaviour is None:
            action = int(rng.integers(qnet.cfg.num_actions)) if explore else int(q.argmax())
        elif explore:
            action = int(rng.integers(qnet.cfg.num_actions))
            behaviour.history.observe(observation)
            behaviour.history.taken(action)
        else:
            action = behaviour.plan(observation).action
        observation, _, terminated, truncated, _ = env.step(action)
        frames = np.concatenate([frames[1:], observation[None]])
        actions = np.concatenate([actions[1:], [action]])
        if terminated or truncated:
            return


def make_states(cfg: StateSetConfig, out: Path, progress: bool = True) -> StateSet:
    """Play the agent's epsilon-greedy games and label every kept state with the oracle tree (see the
    module docstring); writes ``out``/states.npz and ``out``/meta.json and returns the set."""
    out = Path(out)
    if (out / "states.npz").exists():
        raise UsageError(f"{out} already holds a state set (states.npz): use it, or choose another folder")
    _refuse_other_meta(out)
    greedy_agent = load_agent(cfg.agent)
    if greedy_agent.settings is None:
        raise UsageError(f"{cfg.agent}: the agent checkpoint records no env settings")
    if cfg.gamma is None:
        cfg = replace(cfg, gamma=trained_gamma(load_checkpoint(model_file(cfg.agent, "agent"), kind="agent")))
    settings = evaluation_settings(greedy_agent.settings, cfg.protocol, cfg.max_game_steps, cfg.noop_max)
    env = AtariEnv(settings)
    qnet = greedy_agent.qnet
    oracle = resolve_dynamics("oracle", env, qnet.cfg, settings.game)
    planners = {d: build_planner(qnet, "tree", d, oracle, gamma=cfg.gamma, tie_tolerance=0.0, blend=1.0)
                for d in cfg.depths}
    behaviour = None
    if cfg.behaviour is not None:
        # An oracle behaviour plans on the same env: every plan restores the emulator's state, as labelling does.
        behaviour = load_agent(cfg.agent, planner="tree", dynamics=cfg.behaviour, env=env, gamma=cfg.gamma)
    records: dict[str, list] = {"frames": [], "actions": [], "q": [], "game": [], "step": []}
    labels: dict[int, list] = {d: [] for d in cfg.depths}
    bar = progress_bar(cfg.count, "labelling states", "state", enabled=progress)
    game, started = 0, time.perf_counter()
    while len(records["q"]) < cfg.count:
        _label_game(cfg, game, env, qnet, planners, records, labels, behaviour)
        bar.update(len(records["q"]) - bar.n)
        game += 1
    bar.close()
    arrays = {name: np.stack(values) for name, values in records.items()}
    arrays["q"] = arrays["q"].astype(np.float32)
    for depth, values in labels.items():
        arrays[f"oracle_d{depth}"] = np.stack(values).astype(np.float64)
    agent_file = model_file(cfg.agent, "agent")
    meta = {"format": STATES_FORMAT, "config": {**asdict(cfg), "depths": list(cfg.depths)},
            "agent_sha1": file_digest(agent_file), "game": settings.game, "protocol": settings.protocol,
            "action_meanings": list(settings.action_meanings), "games_played": game, "states": cfg.count,
            "label_seconds": round(time.perf_counter() - started, 1), "git_revision": git_revision()}
    if behaviour is not None:
        meta["behaviour_planner"] = behaviour.planner.settings()
        if Path(cfg.behaviour).is_file():
            meta["behaviour_sha1"] = file_digest(cfg.behaviour)
    make_folder(out)
    # meta.json first: a set is complete once states.npz is there.
    atomic_write_json(out / "meta.json", meta)
    atomic_write(out / "states.npz", lambda handle: np.savez_compressed(handle, **arrays))
    return load_states(out)


def _refuse_other_meta(out: Path) -> None:
    """A UsageError where ``out`` holds a meta.json that is not a state set's (a dataset's, say): making a set
    there would replace it. A state set's own meta.json without states.npz (a stopped labelling) may go."""
    path = out / "meta.json"
    if not path.exists():
        return
    meta = read_json(path)
    if not (isinstance(meta, dict) and meta.get("format") == STATES_FORMAT and "agent_sha1" in meta):
        raise UsageError(f"{out} holds a meta.json that is not a state set's (a dataset?): a state set there would "
                         "replace it; choose another --states")


def load_states(folder: str | Path) -> StateSet:
    """A state set written by :func:`make_states`."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / "meta.json").read_text())
        with np.load(folder / "states.npz") as data:
            arrays = {name: data[name] for name in data.files}
        oracle = {int(name.removeprefix("oracle_d")): arrays[name] for name in arrays if name.startswith("oracle_d")}
        states = StateSet(arrays["frames"], arrays["actions"], arrays["q"], oracle, arrays["game"], arrays["step"],
                          meta)
    except ARCHIVE_READ_ERRORS as error:
        raise UsageError(f"{folder}: not a readable state set ({type(error).__name__}: {str(error)[:120]})") from None
    if meta.get("format") != STATES_FORMAT:
        raise UsageError(f"{folder}: state set format {meta.get('format')!r}, expected {STATES_FORMAT}")
    return states


def select_states(states: StateSet, every: int, depths: Iterable[int], folder: str | Path) -> StateSet:
    """Every ``every``-th state of ``states`` (read from ``folder``), checked to be labelled at ``depths``."""
    if every < 1:
        raise UsageError(f"--every must be >= 1, got {every}")
    if every > 1:
        states = states.subset(np.arange(0, len(states), every))
    missing = [d for d in depths if d not in states.oracle]
    if missing:
        raise UsageError(f"{folder} is labelled at depths {sorted(states.oracle)}, not {missing}: make a state "
                         "set with those depths in --label-depths")
    return states


# ---------------------------------------------------------------------------------------------
# Planning from the states, and the metrics of a decision rule
# ---------------------------------------------------------------------------------------------


@dataclass
class PlannerValues:
    """A planner's root values over one model on every state of a set, at one depth."""

    model: str
    depth: int
    values: np.ndarray
    """float64 [S, A]: the planner's root values (w = 1, tau = 0)."""
    q_scale: float
    """What Q is divided by in a blended score (the tree's gamma**d in ``q`` value mode, else 1)."""
    value_mode: str
    ms_per_decision: float
    """The median wall time of one decision of the planner alone."""
    planner: str = "tree"
    """Its registry name (``tree``, ``mcts``)."""
    settings: dict[str, Any] = field(default_factory=dict)
    """What the planner records of itself (``Planner.settings()``: depth, then its own options)."""
    precision: str | None = None
    """A learned model's: ``bf16`` or ``fp32`` (``None``: copy-last, no network)."""


BENCHMARK_DEVICE = "cpu"
"""Where the benchmark's learned models plan (``resolve_dynamics`` loads a checkpoint path there too)."""


def benchmark_precision(bf16: bool | None) -> str:
    """The precision a learned model plans in on the benchmark: ``bf16`` as given, else the native one of
    :data:`BENCHMARK_DEVICE` (not of a GPU the machine may also have: the rows' labels name what ran)."""
    return "bf16" if resolve_bf16(bf16, BENCHMARK_DEVICE) else "fp32"


@dataclass(frozen=True)
class BenchmarkedSearch:
    """A search the benchmark scores: planner ``planner`` alone (w = 1, tau = 0) over ``dynamics`` (a
    checkpoint path, ``copy`` or a Dynamics; never the oracle) to ``depth`` (MCTS: at most ``depth``)."""

    dynamics: Any
    depth: int
    planner: str = "tree"
    options: dict[str, Any] | None = None
    """The planner's own options (MCTS: ``simulations``, ...)."""
    bf16: bool | None = None
    """A learned model's precision (default: :data:`BENCHMARK_DEVICE`'s native one)."""


def benchmark_planner(states: StateSet, qnet, searched: BenchmarkedSearch,
                      agent_file: Path | None = None) -> tuple[str, Any, Planner]:
    """The model's name, the model, and the planner of ``searched`` over it, as :func:`plan_states` plans,
    checked against the state set (the past actions the model sees) and, with ``agent_file`` (the agent
    behind ``qnet``), against a model's value reader."""
    dynamics, depth, planner, options, bf16 = (searched.dynamics, searched.depth, searched.planner,
                                               searched.options, searched.bf16)
    if str(dynamics) == "oracle":
        raise UsageError("the oracle labels the states; it is not a model to benchmark")
    if not planner_entry(planner).needs_model:
        raise UsageError(f"planner {planner!r} plans over no model; the benchmark's DQN-alone row is the DQN")
    if not isinstance(dynamics, str | Path):  # a Dynamics object
        name = getattr(dynamics, "name", type(dynamics).__name__)
    else:
        name = "copy" if str(dynamics) == "copy" else Path(dynamics).stem
        if bf16 is not None and name != "copy":
            dynamics = load_dynamics(dynamics, bf16=bf16, device=BENCHMARK_DEVICE)
    model = resolve_dynamics(dynamics, None, qnet.cfg, states.meta["game"], planner, device=BENCHMARK_DEVICE)
    if agent_file is not None:
        check_value_reader(model, agent_file)
    search = build_planner(qnet, planner, depth, model, game=states.meta["game"], gamma=states.meta["config"]["gamma"],
                           tie_tolerance=0.0, blend=1.0, **(options or {}))
    if search.actions_kept > states.actions.shape[1]:
        raise UsageError(f"the {name} model sees {search.model.action_history} actions; the state set keeps "
                         f"{states.actions.shape[1]} past ones")
    return name, model, search


class PartialValues:
    """The root values planned so far by one :func:`plan_states` call, kept in a file every
    ``every_seconds`` so that a stopped benchmark resumes where it stopped. The file is matched by a key of
    everything the values depend on (the states, the model's digest, depth, planner, options, precision);
    one made with another key is planned again from the start."""

    def __init__(self, path: str | Path, key: dict[str, Any], every_seconds: float = 300.0):
        self.path, self.key, self.every_seconds = Path(path), json.dumps(key, sort_keys=True, default=str), every_seconds
        self.saved_at = time.monotonic()

    def load(self) -> tuple[list[np.ndarray], list[float], str]:
        """(root values, seconds per decision, value mode) of the states planned before, in state order."""
        try:
            with np.load(self.path) as data:
                if str(data["key"]) != self.key:
                    print(f"{self.path}: planned with other settings; planning again", file=sys.stderr)
                    return [], [], "q"
                return list(data["values"]), [float(x) for x in data["seconds"]], str(data["mode"])
        except FileNotFoundError:
            return [], [], "q"
        except ARCHIVE_READ_ERRORS as error:
            print(f"{self.path}: unreadable ({type(error).__name__}); planning again", file=sys.stderr)
            return [], [], "q"

    def save(self, values: list[np.ndarray], seconds: list[float], mode: str, force: bool = False) -> None:
        if not values or not (force or time.monotonic() - self.saved_at >= self.every_seconds):
            return
        make_folder(self.path.parent)
        atomic_write(self.path, lambda handle: np.savez_compressed(
            handle, key=self.key, values=np.stack(values), seconds=np.asarray(seconds), mode=mode))
        self.saved_at = time.monotonic()


def states_digest(states: StateSet) -> str:
    """A digest of which states these are (their games, steps and Q-values): a subset differs from its set."""
    digest = hashlib.sha1()
    for array in (states.game, states.step, states.q):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()[:16]


def plan_states(states: StateSet, qnet, searched: BenchmarkedSearch, agent_file: Path | None = None,
                progress: bool = True, partial: PartialValues | None = None) -> PlannerValues:
    """Run the search ``searched`` from every state, discounting as the oracle labels were (the state set's
    gamma). ``agent_file``: the agent behind ``qnet``, checked against a model's value reader; ``partial``:
    where the values planned so far are kept (and resumed from)."""
    name, model, search = benchmark_planner(states, qnet, searched, agent_file)
    values, seconds, mode = partial.load() if partial is not None else ([], [], "q")
    bar = progress_bar(len(states), f"{name} {search.describe()}", "state", enabled=progress)
    bar.update(len(values))
    for s in range(len(values), len(states)):
        actions = states.actions[s, states.actions.shape[1] - search.actions_kept:] if search.actions_kept else None
        plan = search.plan(states.frames[s], actions)
        values.append(plan.root_values.numpy())
        seconds.append(plan.seconds)
        mode = plan.value_mode
        bar.update(1)
        if partial is not None:
            partial.save(values, seconds, mode)
    bar.close()
    if partial is not None:
        partial.save(values, seconds, mode, force=True)  # a later row's stop keeps this one whole
    # The median: the first searches also pay for allocation and kernel selection.
    bf16 = getattr(model, "bf16", None)
    return PlannerValues(name, searched.depth, np.stack(values), search.q_scale(mode), mode,
                         1e3 * float(np.median(seconds)), searched.planner, search.settings(),
                         None if bf16 is None else "bf16" if bf16 else "fp32")


def model_digest(dynamics: str | Path) -> str | None:
    """A learned model's file digest (what a reuse of its values is matched by); ``None`` for a built-in."""
    return None if str(dynamics) in BUILT_IN_DYNAMICS else model_file_digest(dynamics, "dynamics")


class EarlierValues:
    """The root values an earlier benchmark (``--values-from``) planned on the same state set."""

    def __init__(self, folder: str | Path, states: StateSet, every: int):
        self.folder = Path(folder)
        try:
            self.result = json.loads((self.folder / "benchmark.json").read_text())
            self.arrays = dict(np.load(self.folder / "values.npz"))
        except FileNotFoundError as missing:
            raise UsageError(f"--values-from {folder}: no {Path(missing.filename).name} there (values.npz is written "
                             "by eval-planner from this version on)") from None
        except ARCHIVE_READ_ERRORS as error:
            raise UsageError(f"--values-from {folder}: unreadable ({error})") from None
        if self.result.get("state_meta") != states.meta or self.result.get("every") != every:
            raise UsageError(f"--values-from {folder} was measured on another state set or --every "
                             f"({self.result.get('states')}, every {self.result.get('every')})")

    def find(self, dynamics: str | Path, digest: str | None, depth: int, planner: str, options: dict[str, Any],
             precision: str | None) -> PlannerValues | None:
        """The earlier values of this model file (by its ``digest``, :func:`model_digest`; a built-in by name),
        depth, planner, options and precision, or ``None``."""
        for row in self.result["rows"]:
            same_model = row.get("dynamics_sha1") == digest if digest else row["dynamics"] == str(dynamics)
            if (same_model and row["depth"] == depth and row.get("planner", "tree") == planner
                    and row.get("planner_options", {}) == options and row.get("precision") == precision
                    and row.get("values") in self.arrays and "q_scale" in row):
                name = "copy" if str(dynamics) == "copy" else Path(dynamics).stem
                return PlannerValues(name, depth, self.arrays[row["values"]], row["q_scale"], row["value_mode"],
                                     row["ms_per_decision"], planner, row["planner_settings"], row["precision"])
        return None


def rule_actions(states: StateSet, tree: PlannerValues, blend: float, tie_tolerance: float) -> np.ndarray:
    """int64 [S]: the actions the decision rule (w, tau) takes in every state."""
    scores = decision_scores(states.q.astype(np.float64), tree.values, blend, tree.q_scale)
    return choose_actions(scores, states.greedy, tie_tolerance)


def decision_metrics(chosen: np.ndarray, greedy: np.ndarray, oracle: np.ndarray) -> dict[str, float]:
    """The benchmark's figures of actions ``chosen`` (int [S]) against the oracle tree's values
    (float [S, A]) and the DQN's actions ``greedy`` (int [S]) (see the module docstring)."""
    rows = np.arange(len(chosen))
    best = choose_actions(oracle, greedy, 0.0)  # the oracle's action (ties, to float noise, the DQN's)
    regret = oracle.max(axis=1) - oracle[rows, chosen]
    dqn_regret = oracle.max(axis=1) - oracle[rows, greedy]
    opportunity, override = best != greedy, chosen != greedy
    # An override to an action the oracle values exactly as the DQN's (Pong's FIRE for NOOP: a twin) is
    # neither right nor wrong: it changes nothing the oracle can see (to a few fp32 units of rounding).
    # Equal to the float tie of choose_actions, so the oracle's own action always has zero regret: without
    # AVX512 the values of two identical successors can differ by a few fp32 units in the last place.
    equal = FLOAT_TIE * np.maximum(1.0, np.abs(oracle.max(axis=1)))
    neutral = override & (np.abs(oracle[rows, chosen] - oracle[rows, greedy]) <= equal)
    better = oracle[rows, chosen] > oracle[rows, greedy]
    mean = float(regret.mean())
    dqn_mean = float(dqn_regret.mean())

    def share(mask: np.ndarray, among: np.ndarray) -> float | None:
        return float(mask[among].mean()) if among.any() else None

    return {
        "states": int(len(chosen)),
        "agreement": float((chosen == best).mean()),
        "regret": mean,
        "dqn_regret": dqn_mean,
        "regret_ratio": mean / dqn_mean if dqn_mean > 0 else None,
        "opportunity_states": int(opportunity.sum()),
        "opportunity_agreement": share(chosen == best, opportunity),
        "risk_keep": share(chosen == best, ~opportunity),
        "override_rate": float(override.mean()),
        "override_precision": share(better, override),
        "neutral_override_rate": float(neutral.mean()),
        # The same two sets judged by value: an action the oracle values as its best (a twin of it) counts.
        "opportunity_zero_regret": share(regret <= equal, opportunity),
        "risk_zero_regret": share(regret <= equal, ~opportunity),
        "effective_override_precision": share(better, override & ~neutral),
    }


def value_difference_error(values: np.ndarray, q_scale: float, oracle: np.ndarray) -> float:
    """Mean |.| of a model tree's centred per-action values ``values`` [S, A] (in the oracle's units)
    minus the oracle's ``oracle`` [S, A]."""
    model = values * q_scale  # q mode: gamma^d max Q(leaf), what the oracle's value holds besides rewards
    model = model - model.mean(axis=1, keepdims=True)
    truth = oracle - oracle.mean(axis=1, keepdims=True)
    return float(np.abs(model - truth).mean())


REGRET_DECIMALS = 6
"""fit_rule compares mean regrets to this many decimals: closer than that they differ by fp32 noise in the
leaf values (planning.rule.FLOAT_TIE), and the tie-breaks decide."""


def best_rule(candidates: Iterable[tuple[tuple[float, ...], np.ndarray]], greedy: np.ndarray, oracle: np.ndarray,
              min_override: float = 0.0) -> tuple[float, ...] | None:
    """The setting ``(w, tau, ...)`` among ``candidates`` (each setting with the actions int [S] it
    chooses) with the lowest mean regret against ``oracle`` among those overriding the DQN's ``greedy``
    actions in at least ``min_override`` of the states (regrets equal to :data:`REGRET_DECIMALS` decimals
    are ties: then the higher agreement, the larger w, the smaller later settings); ``None`` if none does."""
    best, best_key = None, None
    for setting, chosen in candidates:
        figures = decision_metrics(chosen, greedy, oracle)
        if figures["override_rate"] < min_override:
            continue
        key = (round(figures["regret"], REGRET_DECIMALS), -figures["agreement"], -setting[0], *setting[1:])
        if best_key is None or key < best_key:
            best, best_key = setting, key
    return best


def fit_rule(states: StateSet, tree: PlannerValues, oracle: np.ndarray, index: np.ndarray,
             min_override: float = 0.0) -> tuple[float, float]:
    """The (w, tau) of the grid (:data:`BLENDS` x :data:`TOLERANCES`) that :func:`best_rule` picks on the
    states ``index``."""
    greedy = states.greedy[index]

    def candidates():
        for blend in BLENDS:
            scores = decision_scores(states.q[index].astype(np.float64), tree.values[index], blend, tree.q_scale)
            for tau in TOLERANCES:
                yield (blend, tau), choose_actions(scores, greedy, tau)

    best = best_rule(candidates(), greedy, oracle[index], min_override)
    if best is None:
        raise UsageError(f"no decision rule of the grid overrides the DQN in >= {min_override:.0%} of the fit states")
    return best


# ---------------------------------------------------------------------------------------------
# gantree eval-planner
# ---------------------------------------------------------------------------------------------


def stored_rule(defaults: dict[str, Any] | None, depth: int, planner: str = "tree") -> tuple[float, float] | None:
    """The (w, tau) a model's planning defaults (a ``planning.pt`` of an earlier ``--export``) give planner
    ``planner`` at ``depth``, as an agent would play it, or ``None``: a rule fitted on one state set, measured
    on another. MCTS takes the rule of the defaults' own depth whatever its maximum depth (``mcts.build``)."""
    entry = stored_rule_at(defaults, None if planner == "mcts" else depth)
    return (entry["blend"], entry["tie_tolerance"]) if "blend" in entry else None


def given_rules(flat: tuple[float, ...]) -> list[tuple[float, float]]:
    """--rule W TAU [W TAU ...] as (w, tau) pairs, checked."""
    if len(flat) % 2:
        raise UsageError(f"--rule takes pairs W TAU, got {len(flat)} numbers")
    pairs = [(float(flat[i]), float(flat[i + 1])) for i in range(0, len(flat), 2)]
    for blend, tau in pairs:
        if not 0.0 <= blend <= 1.0:
            raise UsageError(f"--rule {blend:g} {tau:g}: the blend weight W must be in [0, 1]")
        if not tau >= 0:  # NaN too: no score would be tied and every choice would be action 0
            raise UsageError(f"--rule {blend:g} {tau:g}: the trust margin TAU must be a number >= 0")
    return pairs


def _rule_rows(states: StateSet, tree: PlannerValues, oracle: np.ndarray, fitted: tuple[float, float],
               split: np.ndarray, stored: tuple[float, float] | None = None,
               given: list[tuple[float, float]] = ()) -> dict[str, dict[str, Any]]:
    rules = {"dqn": (0.0, 0.0), "tree": (1.0, 0.0), "tree_ties_0.02": (1.0, 0.02), "fitted": fitted}
    if stored is not None:
        rules["stored"] = stored
    rules.update({f"given {i}": rule for i, rule in enumerate(given, 1)})
    greedy = states.greedy[split]
    rows = {}
    for name, (blend, tau) in rules.items():
        chosen = rule_actions(states, tree, blend, tau)[split]
        rows[name] = {"blend": blend, "tie_tolerance": tau, **decision_metrics(chosen, greedy, oracle[split])}
    return rows


def _benchmark_states(cfg: EvalPlannerConfig, depths: list[int]) -> StateSet:
    """The benchmark's state set (made first from ``cfg.agent``'s play where there is none), every
    ``cfg.every``-th state, checked to be labelled at ``depths``."""
    made_here = not (cfg.states / "states.npz").exists()
    if made_here:
        if cfg.agent is None:
            raise UsageError(f"{cfg.states} holds no state set; pass --agent to make one there")
        label = tuple(sorted(set(cfg.label_depths or StateSetConfig.depths) | set(depths)))
        given = {name: getattr(cfg, option) for option, name in _STATE_FLAGS.items() if getattr(cfg, option) is not None}
        # --states equal to --out: its folder is already locked by this run
        same = Path(cfg.states).resolve() == Path(cfg.out).resolve()
        with contextlib.nullcontext() if same else writer_lock(cfg.states, "eval-planner"):
            make_states(StateSetConfig(str(cfg.agent), depths=label, **given), cfg.states, progress=not cfg.quiet)
    states = load_states(cfg.states)
    if not made_here:
        _check_state_flags(cfg, states.meta)
    return select_states(states, cfg.every, depths, cfg.states)


_STATE_FLAGS = {"num_states": "count", "state_protocol": "protocol", "state_seed": "seed",
                "state_epsilon": "epsilon", "state_stride": "stride", "state_per_game": "states_per_game",
                "state_behaviour": "behaviour"}
"""eval-planner's options that shape a new state set -> the StateSetConfig field they set."""


def _same_behaviour(given: str, made_with: Any, meta: dict[str, Any]) -> bool:
    """Whether --state-behaviour names the play the set was made from: a model file by its digest (another
    spelling of its path is the same file, a changed file at the same path is not), else by name."""
    digest = meta.get("behaviour_sha1")
    if digest is not None and Path(given).is_file():
        return file_digest(given) == digest
    return given == made_with


def _check_state_flags(cfg: EvalPlannerConfig, meta: dict[str, Any]) -> None:
    """Refuse a state-set option given (None: not given) that the existing set (``meta``: its meta.json) was
    not made with: it would be ignored (a set is made once, then reused as it is)."""
    made_with = meta.get("config", {})
    for option, field_name in _STATE_FLAGS.items():
        given = getattr(cfg, option)
        if given is None or field_name not in made_with:
            continue
        same = (_same_behaviour(given, made_with[field_name], meta) if option == "state_behaviour"
                else made_with[field_name] == given)
        if not same:
            flag = "--" + option.replace("_", "-")
            changed = " (a file other than the one it was made with)" if option == "state_behaviour" and \
                Path(given).is_file() and "behaviour_sha1" in meta else ""
            raise UsageError(f"{cfg.states} holds a state set made with {flag} {made_with[field_name]}, not "
                             f"{given}{changed}: these options only shape a new set; drop {flag} or choose another "
                             "--states")
    labelled = made_with.get("depths")
    if cfg.label_depths is not None and labelled is not None:
        unlabelled = sorted(set(cfg.label_depths) - set(labelled))
        if unlabelled:
            raise UsageError(f"{cfg.states} holds a state set labelled at depths {sorted(labelled)}, not {unlabelled}: "
                             "--label-depths only shapes a new set; drop it or choose another --states")


def planner_options(cfg: EvalPlannerConfig) -> dict[str, Any]:
    """The planner's own options of ``cfg`` (MCTS: ``simulations``); refused for a planner without them."""
    if not planner_entry(cfg.planner).needs_model:
        raise UsageError(f"--planner {cfg.planner!r} plans over no model; the benchmark's DQN-alone row is the DQN")
    options = {"simulations": cfg.simulations, "unvisited": cfg.unvisited}
    if cfg.planner == "mcts":
        return {name: value for name, value in options.items() if value is not None}
    given = [name for name, value in options.items() if value is not None]
    if given:
        raise UsageError(f"--{given[0]} is an option of --planner mcts, not {cfg.planner!r}")
    return {}


def run_eval_planner(cfg: EvalPlannerConfig, command: str | None = None) -> dict[str, Any]:
    """Make or load the state set, plan over every model and depth, fit (w, tau) on the fit split, report
    every rule on the test split; write ``out``/benchmark.json, benchmark.md and values.npz (every row's root
    values, which a later ``values_from`` reuses), and ``export``."""
    git_revision()  # the code as it starts, not as the checkout is when the benchmark ends
    out = Path(cfg.out)
    _check_outputs(cfg)  # before the lock makes --out
    with writer_lock(out, "eval-planner"):  # one run per --out: its partial rows, its files and the export
        _check_outputs(cfg)  # again, held: a run that ended meanwhile may have written benchmark.json
        options = planner_options(cfg)
        given = given_rules(cfg.rule)
        depths = [check_depth(d) for d in cfg.depth]
        states = _benchmark_states(cfg, depths)
        agent_path = cfg.agent if cfg.agent is not None else Path(states.meta["config"]["agent"])
        agent_file = model_file(agent_path, "agent")
        if file_digest(agent_file) != states.meta["agent_sha1"]:
            raise UsageError(f"{agent_path} is not the agent that labelled {cfg.states} (its Q-values are the labels)")
        qnet = qnet_from_state(load_checkpoint(agent_file, kind="agent"), agent_file)
        fit_index, test_index = states.split("fit"), states.split("test")
        if not len(fit_index) or not len(test_index):
            raise UsageError(f"{cfg.states}: the fit and test splits need states of at least two games")
        earlier = None if cfg.values_from is None else EarlierValues(cfg.values_from, states, cfg.every)
        rows, values = _benchmark_rows(cfg, states, qnet, agent_file, earlier, depths, options, given)
        result = {"states": str(cfg.states), "every": cfg.every, "state_meta": states.meta, "agent": str(agent_path),
                  "fit_states": int(len(fit_index)), "test_states": int(len(test_index)), "rows": rows,
                  "command": command, "git_revision": git_revision()}
        _write_benchmark(cfg, out, result, values)
    return result


def _write_benchmark(cfg: EvalPlannerConfig, out: Path, result: dict[str, Any], values: dict[str, np.ndarray]) -> None:
    """values.npz, benchmark.md, then benchmark.json (a later --values-from pairs the two, so an old
    benchmark.json never stands beside new values), the export; then the partial rows go."""
    (out / "benchmark.json").unlink(missing_ok=True)
    atomic_write(out / "values.npz", lambda handle: np.savez_compressed(handle, **values))
    atomic_write_text(out / "benchmark.md", markdown_table(result))
    atomic_write_json(out / "benchmark.json", result)
    if cfg.export is not None:
        _export_fitted(cfg, result)
    partial = out / PARTIAL_FOLDER  # every row is in values.npz now; only our own files are removed
    # rows, a killed save's temporary file, and the lock file of older runs that locked this folder
    for path in [*partial.glob("row*.npz"), *partial.glob(".row*.npz.tmp-*"), partial / LOCK_FILE]:
        path.unlink(missing_ok=True)
    with contextlib.suppress(OSError):  # a folder of the user's own files stays
        partial.rmdir()


PARTIAL_FOLDER = "partial"
"""eval-planner's --out subfolder of the rows' values planned so far (removed when the benchmark is written)."""


def _benchmark_rows(cfg: EvalPlannerConfig, states: StateSet, qnet, agent_file: Path,
                    earlier: EarlierValues | None, depths: list[int], options: dict[str, Any],
                    given: list[tuple[float, float]]) -> tuple[list[dict[str, Any]], dict[str, np.ndarray]]:
    """Every model and depth's row of the benchmark and its root values (planned, resumed or reused)."""
    fit_index, test_index = states.split("fit"), states.split("test")
    rows, values = [], {}
    which = {"states": states_digest(states), "agent_sha1": file_digest(agent_file), "planner": cfg.planner,
             "options": options}
    for dynamics in cfg.dynamics:
        defaults = None if dynamics in BUILT_IN_DYNAMICS else stored_planning_defaults(dynamics)
        precision = None if dynamics in BUILT_IN_DYNAMICS else benchmark_precision(cfg.bf16)
        digest = model_digest(dynamics)  # once per file, not per depth
        for depth in depths:
            oracle = states.oracle[depth]
            tree = None if earlier is None else earlier.find(dynamics, digest, depth, cfg.planner, options, precision)
            reused = tree is not None
            if tree is None:
                partial = PartialValues(Path(cfg.out) / PARTIAL_FOLDER / f"row{len(rows)}.npz",
                                        {**which, "dynamics": str(dynamics), "dynamics_sha1": digest, "depth": depth,
                                         "precision": precision})
                tree = plan_states(states, qnet, BenchmarkedSearch(dynamics, depth, cfg.planner, options, cfg.bf16),
                                   agent_file, progress=not cfg.quiet, partial=partial)
            fitted = fit_rule(states, tree, oracle, fit_index, cfg.min_override)
            stored = stored_rule(defaults, depth, cfg.planner)
            values[f"row{len(rows)}"] = tree.values
            rows.append({"dynamics": dynamics, "dynamics_sha1": digest, "depth": depth,
                         "planner": cfg.planner, "planner_options": options,
                         "planner_settings": tree.settings, "values": f"row{len(rows)}", "q_scale": tree.q_scale,
                         "values_from": str(cfg.values_from) if reused else None,
                         "value_mode": tree.value_mode,
                         "ms_per_decision": round(tree.ms_per_decision, 2), "precision": tree.precision,
                         "value_difference_error": value_difference_error(tree.values[test_index], tree.q_scale,
                                                                          oracle[test_index]),
                         "fitted": {"blend": fitted[0], "tie_tolerance": fitted[1]},
                         "test": _rule_rows(states, tree, oracle, fitted, test_index, stored, given),
                         "fit": _rule_rows(states, tree, oracle, fitted, fit_index, stored, given)})
    return rows, values


def _check_outputs(cfg: EvalPlannerConfig) -> None:
    """Refuse a run that would overwrite a benchmark or export file unasked, or an --export it cannot write."""
    if (Path(cfg.out) / "benchmark.json").exists() and not cfg.overwrite:
        raise UsageError(f"{cfg.out} already holds benchmark.json; pass --overwrite or choose another --out")
    if cfg.export is not None and Path(cfg.export).exists() and not cfg.overwrite:
        raise UsageError(f"--export {cfg.export} exists; pass --overwrite to replace it")
    if cfg.export is not None and (not cfg.dynamics or cfg.dynamics[0] in BUILT_IN_DYNAMICS):
        raise UsageError("--export needs a dynamics checkpoint as the first --dynamics")
    if cfg.export is not None and cfg.export_rule == "given" and not cfg.rule:
        raise UsageError("--export-rule given stores the first --rule pair; give one (--rule W TAU)")
    if cfg.export is not None and cfg.planner != "tree":
        raise UsageError(f"--export stores the tree's planning defaults; it takes --planner tree, not {cfg.planner!r}")
    if cfg.export is not None:
        try:
            model_file(cfg.dynamics[0], "dynamics")  # found now, not after every row is planned
        except CheckpointError as error:
            raise UsageError(f"--export: {error}") from None
    if not (isinstance(cfg.every, int) and cfg.every >= 1):
        raise UsageError(f"--every must be an integer >= 1, got {cfg.every}")
    if not 0.0 <= cfg.min_override <= 1.0:  # NaN too: no rate is below it, so it would bound nothing
        raise UsageError(f"--min-override must be a share in [0, 1], got {cfg.min_override}")
    refuse_bf16_without_learned(cfg.bf16, cfg.dynamics, f"--dynamics {' '.join(map(str, cfg.dynamics))} has none")


def _export_fitted(cfg: EvalPlannerConfig, result: dict[str, Any]) -> None:
    """Write the first --dynamics to --export with its rules (per depth) as planning defaults: the ones fitted
    for it, or with ``--export-rule given`` the first --rule pair."""
    meta = result["state_meta"]
    first = [row for row in result["rows"] if row["dynamics"] == cfg.dynamics[0]]
    name = "fitted" if cfg.export_rule == "fitted" else "given 1"

    def rule(row: dict[str, Any]) -> dict[str, float]:
        return {key: row["test"][name][key] for key in ("blend", "tie_tolerance")}

    export_planning(first[0]["dynamics"], cfg.export, {
        "depth": first[0]["depth"], **rule(first[0]),
        "by_depth": {str(row["depth"]): rule(row) for row in first},
        "fitted_on": {"states": str(cfg.states), "agent": result["agent"], "agent_sha1": meta["agent_sha1"],
                      "game": meta["game"], "protocol": meta["protocol"],
                      **({} if name == "fitted" else {"rule": "given (--rule): not fitted on these states"}),
                      "test": {str(row["depth"]): row["test"][name] for row in first},
                      "git_revision": result["git_revision"]}})


def export_planning(dynamics: str | Path, out: str | Path, planning: dict[str, Any]) -> Path:
    """A copy of the dynamics checkpoint ``dynamics`` carrying ``planning`` (depth, blend, tie_tolerance
    and how they were fitted) as its planning defaults: ``load_agent(..., dynamics=out)`` uses them."""
    state = load_checkpoint(model_file(dynamics, "dynamics"), kind="dynamics")  # a shipped name or run folder too
    state.pop("format", None)
    state["planning"] = planning
    return save_checkpoint(state, Path(out))
