"""The options of gantree's commands that train, evaluate and report, as plain dataclasses.

Their docstrings are the command-line help. They live here, apart from the code that runs them,
because ``gantree`` builds its parser from them at start-up: this module imports neither torch
nor matplotlib (tests/test_cli.py checks), so ``gantree --help`` starts fast. Each is also
importable from the module that runs it (``gantree.training.dqn.TrainAgentConfig``, ...).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from .models.kinds import ModelKindName
from .planning.registry import PlannerName
from .planning.rule import DEFAULT_TIE_TOLERANCE

# --- gantree train-agent (gantree.training.dqn) --------------------------------------------------
# Options that change what a run computes: a resumed run must have the same ones.
RESUME_MUST_MATCH = (
    "game", "protocol", "seed", "frame_size", "noop_max", "buffer_agent_steps", "learning_starts_agent_steps",
    "train_every_agent_steps", "target_update_every_agent_steps", "batch_size", "lr", "gamma", "epsilon_start",
    "epsilon_end", "epsilon_fraction", "double_dqn", "n_step", "loss", "max_grad_norm", "clip_rewards",
    "end_of_life_terminal", "planner", "depth", "dynamics", "tie_tolerance", "simulations", "bf16", "init_agent",
    "envs", "eval_episodes", "eval_epsilon",  # the last two: one learning curve measures one thing
)

RESUME_DEFAULTS = {"n_step": 1, "tie_tolerance": 1e-6, "simulations": None, "envs": 1}
"""The value of a RESUME_MUST_MATCH option in runs saved before the option existed."""


def mismatched_options(saved: dict, config, keys: tuple[str, ...], defaults: dict | None = None) -> list[str]:
    """The options of ``keys`` whose value in ``config`` differs from the saved run's config (``defaults``:
    the value in runs saved before an option existed)."""
    defaults = defaults or {}
    def text(value):  # a tuple option reads back from config.json as a list
        return str(list(value)) if isinstance(value, tuple) else str(value)

    return [key for key in keys if text(saved.get(key, defaults.get(key))) != text(getattr(config, key))]


@dataclass
class TrainAgentConfig:
    """``gantree train-agent``: train a DQN on an Atari game, optionally with the tree planner acting."""

    out: Path
    """Run folder: config.json, metrics.jsonl, TensorBoard events, checkpoints/, model.pt, summary.json,
    provenance.jsonl (command and git revision of each start)."""
    game: str = "pong"
    """Game: short name (pong, breakout, ms_pacman, beam_rider, ...) or an ALE id (ALE/Pong-v5)."""
    protocol: Literal["paper", "machado"] = "paper"
    """paper: frameskip 4, no sticky actions; machado: frameskip 4, sticky actions 0.25. Training and
    evaluation both use it."""
    seed: int = 0
    """Seeds the weights, exploration, replay sampling, the training env and the evaluation episodes."""
    agent_steps: int = 10_000_000
    """Training length in agent steps (env steps; 1 agent step = 4 frames)."""
    frame_size: str = "84"
    """Frame size: N (NxN), HxW (e.g. 105x80), or full (native 210x160). Gray frames."""
    noop_max: int = 30
    """Up to this many random no-op frames at each episode start (training and evaluation), so the
    paper protocol's deterministic emulator does not replay one game."""
    buffer_agent_steps: int = 1_000_000
    """Replay capacity in agent steps: 7,064 bytes each at 84x84 (1M = 7.06 GB)."""
    learning_starts_agent_steps: int = 80_000
    """Agent steps of experience (epsilon-greedy) before the first gradient step."""
    train_every_agent_steps: int = 4
    """One gradient step every this many agent steps."""
    target_update_every_agent_steps: int = 1_000
    """Copy the online net into the target net every this many agent steps."""
    batch_size: int = 32
    """Transitions per gradient step."""
    lr: float = 1e-4
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount per agent step."""
    epsilon_start: float = 1.0
    """Exploration epsilon at agent step 0."""
    epsilon_end: float = 0.01
    """Exploration epsilon after the decay."""
    epsilon_fraction: float = 0.1
    """Fraction of --agent-steps over which epsilon decays linearly from start to end (of the run's first
    --agent-steps: a run resumed with a larger one keeps its schedule)."""
    double_dqn: bool = True
    """Double DQN targets (the online net picks the next action, the target net scores it)."""
    n_step: int = 1
    """Bootstrap after this many agent steps (n-step returns, as in Rainbow; 1 is Nature DQN). The
    path stops early at a terminal step or an episode's end."""
    loss: Literal["huber", "mse"] = "huber"
    """TD loss: Huber (smooth L1, as SB3 and Nature DQN's error clipping) or squared error."""
    max_grad_norm: float = 10.0
    """Clip the gradient norm to this; 0 disables clipping."""
    clip_rewards: bool = True
    """Train on sign(reward) (targets only; reported returns stay raw)."""
    end_of_life_terminal: bool = True
    """A lost life is terminal for training targets only (episodes and scores are full games)."""
    eval_every_agent_steps: int = 250_000
    """Evaluate every this many agent steps (and always at the end); 0: only at the end."""
    eval_episodes: int = 10
    """Full games per evaluation (raw scores); 0 disables evaluation."""
    eval_epsilon: float = 0.001
    """Epsilon of evaluation games."""
    planner: PlannerName = "none"
    """tree: the tree planner picks the greedy actions (training and evaluation), as in the paper; mcts:
    MCTS does, with --simulations per decision and --depth its maximum depth."""
    depth: int = 1
    """Tree depth with --planner tree (the paper used 1)."""
    dynamics: str = "copy"
    """The tree's model with --planner tree: copy (copy-last-frame), oracle (the emulator), or a
    dynamics checkpoint (model.pt of gantree train-model)."""
    simulations: int | None = None
    """With --planner mcts: simulations per decision (default 64)."""
    envs: int = 1
    """Training environments stepped side by side (env i reset with --seed + i; the replay buffer split
    between them): each agent step of all of them is one planner call over all their roots (a learned
    model: one model call per depth for all N). Gradient steps and target updates stay per agent step
    counted over all envs; evaluation plays min(N, --eval-episodes) games at a time."""
    tie_tolerance: float = DEFAULT_TIE_TOLERANCE
    """With --planner tree: root values within this of the best are ties, and ties go to the DQN's
    greedy action (0: the paper's strict argmax; see gantree.planning.rule.DEFAULT_TIE_TOLERANCE)."""
    bf16: bool | None = None
    """bf16 autocast for the gradient steps; default: where the device computes bf16 natively (AMX,
    AVX512-BF16 or FEAT_BF16 on CPU, compute capability >= 8 on GPU), else fp32. Acting stays fp32."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the Q-networks run."""
    checkpoint_minutes: float = 10.0
    """Minutes between checkpoints (also written at each evaluation and at the end)."""
    keep_checkpoints: int = 2
    """Checkpoints kept in checkpoints/ (the newest)."""
    save_replay: bool = False
    """Save the replay buffer in checkpoints (needed for an exact resume; 1M steps = 7 GB)."""
    init_agent: str | None = None
    """Start from this agent's Q-network (a model.pt such as pretrained/pong/dqn.pt, or a train-agent
    checkpoint) instead of random weights: fine-tuning. Only the weights are taken (the target net
    starts as a copy, Adam and the counters start fresh); its game, frame size and actions must match."""
    resume: bool = False
    """Continue the run in --out from its latest checkpoint (a larger --agent-steps trains on; the options
    that change training or what the learning curve measures must match the run's)."""
    progress: bool = True
    """Show a progress bar; without one (--no-progress), a status line on stdout every 5 minutes."""
    tensorboard: bool = True
    """Write TensorBoard events to the run folder's tensorboard/."""
    log_every_agent_steps: int = 1_000
    """Agent steps between training-loss records in metrics.jsonl."""


# --- gantree train-model (gantree.training.dynamics) ----------------------------------------------
MODEL_RESUME_MUST_MATCH = ("data", "model", "preset", "history", "action_history", "horizon", "seed", "batch_size",
                           "crop", "movement", "movement_threshold", "lr_generator", "lr_discriminator",
                           "adversarial_weight", "l2_weight", "gdl_weight", "gdl_start",
                           "value_weight", "value_agent", "sibling_pixel_weight", "sibling_horizon", "refine_maps")
"""train-model's options that change what a run computes: a resumed run must have the same ones."""
MODEL_RESUME_DEFAULTS = {"value_weight": 0.0, "value_agent": None, "sibling_pixel_weight": 0.0, "sibling_horizon": 1,
                         "refine_maps": []}
"""The value of a MODEL_RESUME_MUST_MATCH option in runs saved before the option existed."""


@dataclass
class TrainModelConfig:
    """``gantree train-model``: train a dynamics model on a dataset."""

    data: Path
    """Dataset folder (from ``gantree collect``)."""
    out: Path
    """Run folder: config.json, metrics.jsonl, TensorBoard events, checkpoints/, model.pt,
    provenance.jsonl (command and git revision of each start)."""
    model: ModelKindName = "gan"
    """gan: action-conditional GAN; mathieu: the same GAN without action planes; l2: G with L2 (+GDL) only;
    oh: Oh et al. 2015's encoder / multiplicative action transform / decoder, L2 (+GDL) only."""
    preset: Literal["cpu", "fast", "paper", "tiny"] = "cpu"
    """cpu: a small net for a 2-core CPU (bf16); fast: cpu with a smaller generator, for the tree
    planner's latency (a depth-2 decision on Pong: 16 GFLOP with the Q-network instead of 63); paper:
    the Mathieu-size net for a GPU; tiny: for tests."""
    refine_maps: tuple[int, ...] = ()
    """A larger generator than the preset's (gan, mathieu, l2): the hidden channels of one more full-resolution
    scale after the preset's finest (3x3 convolutions; e.g. --refine-maps 32 64 32), which adds a further
    correction to the predicted change (eq. 1 at factor 1) and gets its own discriminator scale, a copy of
    the finest one's sizes. Its last layer starts at zero, so with --init-from a model of the preset's sizes
    the run starts at exactly that model's predictions. Empty: the preset's generator."""
    iterations: int | None = None
    """Iterations (one D step + one G step each); default: the preset's."""
    batch_size: int | None = None
    """Windows per iteration; default: the preset's."""
    history: int = 4
    """i: input frames."""
    action_history: int = 2
    """j: input actions (the paper found j >= 2 necessary); ignored by --model mathieu."""
    horizon: int = 1
    """Multi-step training: feed the model its own predictions for this many steps (Oh et al.)."""
    crop: int | None = None
    """Train on random square crops of this size (the net is fully convolutional); default: the preset's."""
    movement: bool = True
    """Sample windows "with movement" (Mathieu et al.)."""
    movement_threshold: float | None = None
    """Summed squared frame differences (on [-1, 1] frames) a clip needs to count as moving; default: the preset's."""
    lr_generator: float | None = None
    lr_discriminator: float | None = None
    adversarial_weight: float = 0.05
    """alpha of the generator loss alpha * L_adv + beta * L2 (+ gdl_weight * GDL)."""
    l2_weight: float = 1.0
    """beta."""
    gdl_weight: float = 1.0
    """Weight of the gradient difference loss (Mathieu et al.); 0 disables it."""
    value_weight: float = 0.0
    """Weight of the value-consistency loss (with --value-agent; 0: off): per sample, the squared
    differences, summed over actions, between the frozen Q-network's Q of the history ending in the
    predicted frame and of the history ending in the true frame (:func:`value_consistency_loss`), so
    that the planner's leaf values over predicted frames match those over real ones."""
    value_agent: Path | None = None
    """The agent checkpoint (a DQN) whose Q-network the value-consistency loss uses, frozen; its frame
    size and game must be the dataset's."""
    sibling_pixel_weight: float = 0.0
    """Weight of the counterfactual pixel loss (0: off; needs a dataset from ``collect --counterfactual``):
    at each step every window is also predicted under one other action, drawn uniformly, and that
    prediction's L2 (+ GDL) against the emulator's frame for that action is added, so the model learns
    how actions differ, not only the action taken. One more generator pass per step."""
    sibling_horizon: int = 1
    """Steps of the counterfactual pixel loss: 1, or 2 (needs a dataset from ``collect --counterfactual-pairs
    K``): the other first action is one of a stored pair (a1, a2), and the prediction under a1 is fed back
    to predict the frame after a2, scored against the emulator's (pairs whose a1 ended the game score step 1
    only): the two predicted frames of a depth-2 leaf off the path taken. One more generator pass again."""
    gdl_start: int | None = None
    """Iteration from which the GDL is on; default: the preset's. GDL acts like an L1 penalty on the
    gradients of the predicted change, and at the copy-last start of a ``predict_change`` net it
    holds the change at exactly zero (measured: with weight 0.1 a small net's L2 did not move in
    200 iterations; with 0 it fell 16%), so the cpu preset switches it on once L2 has taught the
    net where things move."""
    bf16: bool | None = None
    """bf16 autocast; default: the preset's where the device computes bf16 natively (AMX, AVX512-BF16 or
    FEAT_BF16 on CPU, compute capability >= 8 on GPU), else fp32 (emulated bf16 is many times slower)."""
    device: str = "auto"
    """cpu, cuda, or auto."""
    seed: int = 0
    """Seeds weights, window sampling and everything else."""
    eval_every: int = 500
    """Iterations between validation metrics."""
    eval_windows: int = 512
    """Validation windows (fixed) per evaluation."""
    checkpoint_minutes: float = 5.0
    """Minutes between checkpoints (also written at each evaluation and at the end)."""
    keep_checkpoints: int = 3
    """Checkpoints kept in checkpoints/ (the newest; raise it to benchmark several iterations of one run)."""
    resume: bool = False
    """Continue the run in --out from its latest checkpoint."""
    init_from: Path | None = None
    """Start from another run's weights (fine-tuning, e.g. on an agent's own data: ``collect
    --policy agent``): a train-model run folder (its latest checkpoint: generator and
    discriminator), a ``ckpt-*.pt``, or an exported ``model.pt`` (generator only; the
    discriminator starts fresh). Its model kind and architecture must be what this run builds;
    optimisers, iteration count and RNG start fresh."""
    progress: bool = True
    """Show a progress bar; without one (--no-progress), a status line on stdout every 5 minutes."""


# --- gantree train-reward (gantree.training.reward) ----------------------------------------------
@dataclass
class TrainRewardConfig:
    """``gantree train-reward``: add a reward and termination head to a dynamics checkpoint."""

    data: Path
    """Dataset folder (the one the dynamics model was trained on, or any of the same game and frames)."""
    dynamics: Path
    """Dynamics checkpoint (a train-model run's model.pt, or its run folder) to add the head to."""
    out: Path
    """Run folder for model.pt (the dynamics checkpoint plus the head), metrics.jsonl and summary.json."""
    iterations: int = 10_000
    """Adam steps (Pong, 120k random steps: recall of reward steps 0.49 at 2,000, 0.85 at 6,000)."""
    batch_size: int = 64
    """Windows per step; a quarter of them with a reward or a game over."""
    lr: float = 1e-3
    """Adam learning rate (at 3e-4 the head had learned nothing after 3,000 steps on Pong)."""
    eval_every: int = 2_000
    """Iterations between validation metrics (and at the end)."""
    seed: int = 0
    """Seeds the head's weights and the batches."""
    bf16: bool | None = None
    """bf16 autocast; default: where the device computes bf16 natively (AMX, AVX512-BF16 or FEAT_BF16 on CPU,
    compute capability >= 8 on GPU), else fp32."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the head trains: auto takes a CUDA GPU when present, else the CPU."""
    checkpoint_minutes: float = 10.0
    """Minutes between checkpoints (also written at each validation and at the end)."""
    resume: bool = False
    """Continue the run in --out from its latest checkpoint (a larger --iterations trains on)."""
    progress: bool = True
    """Show a progress bar; without one (--no-progress), a status line on stdout every 5 minutes."""
    tensorboard: bool = True
    """Write TensorBoard events."""


# --- gantree eval-model (gantree.evaluation) -----------------------------------------------------
@dataclass
class TrainValueReaderConfig:
    """``gantree train-value-reader``: distil an agent's Q-network into one that reads a dynamics model's
    predicted frames, stored with the model."""

    agent: Path
    """The agent (model.pt, run folder or checkpoint) whose Q-values on real frames are the targets; the
    reader starts as a copy of its Q-network."""
    dynamics: Path
    """The dynamics checkpoint (model.pt or run folder) whose predictions the reader learns to read."""
    data: Path
    """Dataset of the game (best: the agent's own play, ``collect --policy agent``): real histories and what
    followed them."""
    out: Path
    """Run folder for model.pt (the dynamics checkpoint plus the reader), metrics.jsonl and summary.json."""
    iterations: int = 2_000
    """Adam steps."""
    batch_size: int = 32
    """Windows per step (each costs ``horizon`` model predictions at most)."""
    horizon: int = 1
    """Model steps in a training stack: iteration k predicts 1 + k % horizon frames open loop from a real
    history, so stacks end in 1..horizon predicted frames (a depth-d tree's leaves hold d)."""
    real_weight: float = 1.0
    """Weight of the loss on real stacks (the reader's Q there against the agent's), beside the loss on
    predicted stacks (weight 1)."""
    sibling_weight: float = 0.0
    """Weight of the sibling loss (needs data from ``collect --counterfactual``): from each real history the
    model predicts every action's next frame, and the reader's state values max_b Q of those siblings,
    centred over the actions, are fitted to the agent's on the true sibling frames, centred: the value
    differences between actions that a depth-1 tree compares. 0: off."""
    lr: float = 1e-4
    """Adam learning rate."""
    eval_every: int = 500
    """Iterations between validation metrics (and at the end)."""
    eval_windows: int = 512
    """Validation windows (fixed) per evaluation."""
    seed: int = 0
    """Seeds the batches."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the model and the networks run: auto takes a CUDA GPU when present, else the CPU."""
    checkpoint_minutes: float = 10.0
    """Minutes between checkpoints (also written at each validation and at the end)."""
    resume: bool = False
    """Continue the run in --out from its latest checkpoint (a larger --iterations trains on)."""
    progress: bool = True
    """Show a progress bar; without one (--no-progress), a status line on stdout every 5 minutes."""
    tensorboard: bool = True
    """Write TensorBoard events."""


@dataclass
class EvalModelConfig:
    """``gantree eval-model``: open-loop prediction metrics of dynamics models against copy-last."""

    checkpoint: list[Path]
    """One or more dynamics checkpoints (a run's model.pt); all are scored on the same windows."""
    data: Path
    """Dataset folder."""
    out: Path
    """Folder for metrics.json and metrics.md (refuses to overwrite them unless --overwrite)."""
    names: list[str] | None = None
    """A row name per checkpoint (default: each model's kind: gan, mathieu, l2, oh)."""
    split: Literal["train", "val", "test"] = "test"
    """Dataset split: train, val or test."""
    horizon: int = 10
    """Open-loop steps: metrics are reported at horizons 1..horizon."""
    windows: int = 1000
    """Windows to evaluate (a fixed random subset of the split, by --seed); 0 = all."""
    batch_size: int = 100
    seed: int = 0
    action_shuffle: bool = False
    """Also score each action-conditioned model with every window given another window's actions (a fixed
    derangement of the batch), and report the true actions' PSNR gain over those (dB): how much the
    model uses the action."""
    bf16: bool | None = None
    """bf16 autocast for the models; default: where the device computes bf16 natively, else fp32 (metrics.json
    records it per model: info.precision)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the models run: auto takes a CUDA GPU when present, else the CPU."""
    overwrite: bool = False
    progress: bool = True


# --- gantree evaluate (gantree.agent_evaluation.evaluate_to_folder) ----------------------------------------
@dataclass
class EvaluateConfig:
    """``gantree evaluate``: play full games with an agent (the DQN alone, or a planner over a model) and
    report raw scores."""

    agent: Path
    """Agent run folder, its model.pt, or a checkpoint."""
    out: Path
    """Folder for evaluation.json and evaluation.md (refuses to overwrite them unless --overwrite)."""
    episodes: int = 10
    """Full games to play."""
    planner: PlannerName = "none"
    """none: the DQN alone; tree: breadth-first tree to --depth (Algorithm 1); mcts: pUCT Monte Carlo tree
    search, --simulations per decision; consensus: a tree over --dynamics and over each of --members, each
    with its own stored rule, overriding the DQN only where all choose the same action
    (gantree.planning.PLANNERS)."""
    depth: int | None = None
    """Tree depth d (with --planner tree; default: the dynamics checkpoint's planning default, else 1), or
    MCTS's maximum depth (default 8)."""
    simulations: int | None = None
    """With --planner mcts: simulations per decision, each one model prediction (default 64)."""
    dynamics: str = "copy"
    """With --planner tree or mcts: copy, oracle (the real emulator: an upper bound), or a dynamics checkpoint
    (a planning.pt carries its fitted depth, --blend and --tie-tolerance as defaults)."""
    protocol: Literal["agent", "paper", "machado"] = "agent"
    """Protocol of the evaluation games; agent = the one the agent was trained under."""
    noop_max: int = 30
    """Up to this many random no-op frames at each reset (varies the games of the deterministic paper protocol)."""
    epsilon: float = 0.0
    """Probability of a random action at each decision."""
    seed: int = 0
    """Episode k starts from env.reset(seed=seed + k)."""
    overwrite: bool = False
    """Replace an existing evaluation.json in --out."""
    video: bool = False
    """Also write the first game as OUT/episode0.mp4 (the emulator's RGB screen, every agent step, in real
    time: 15 frames/s), encoded as it plays."""
    tie_tolerance: float | None = None
    """With a planner: tau, root scores within this of the best are ties, which go to the DQN's
    greedy action (0: the paper's strict argmax); default: the checkpoint's, else 0.02."""
    blend: float | None = None
    """With a planner: w, each first action is scored w * planner value + (1 - w) * the DQN's Q
    (1: the planner alone, Algorithm 1); default: the checkpoint's, else 1."""
    max_episode_steps: int | None = None
    """Cap each game at this many agent steps (default: the protocol's 27,000 = 108k frames); capped
    games are counted and marked in the table."""
    resume: bool = False
    """Finish an evaluation stopped part way, or extend a finished one to more --episodes: every
    finished game is kept in OUT/episodes.jsonl, and only the missing ones are played (same options
    required; each game depends only on --seed and its number). Each game keeps the git revision it was
    played under; evaluation.json counts the games per revision (game_revisions)."""
    workers: int = 1
    """Play the games in this many processes at once (one thread each; e.g. one per core). Games are
    the same as with one process up to floating-point near-ties, which can differ with thread counts."""
    envs: int = 1
    """Play this many games at a time in one process, the planner searching all their roots together (a
    learned model: one model call per depth for all of them). Same games as --envs 1 up to float
    near-ties; decision times are the batch's time shared by its games."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the Q-network and a learned model run: auto takes a CUDA GPU when present, else the CPU."""
    quiet: bool = False
    """No progress bar (games done, the current game's agent steps and score, time left) on stderr."""
    members: list[str] | None = None
    """With --planner consensus: the further models (checkpoints or shipped names) beside --dynamics."""
    bf16: bool | None = None
    """With a learned model (and --members): bf16 autocast for its predictions; default: where the device
    computes bf16 natively (AMX, AVX512-BF16 or FEAT_BF16 on CPU), else fp32. Recorded with the games (a row is
    not resumed in another precision): pass it to continue a row begun on another kind of CPU. Refused where the
    planner has no learned model (the DQN alone, the oracle, copy)."""


# --- gantree eval-planner (gantree.planner_benchmark) -------------------------------------------
@dataclass
class EvalPlannerConfig:
    """``gantree eval-planner``: the offline planning benchmark of planners (tree, MCTS) over learned models."""

    states: Path
    """A state set folder (states.npz + meta.json); made first, from --agent's play, when it does not exist."""
    out: Path
    """Folder for benchmark.json and benchmark.md (a stopped run resumes from its partial/ subfolder: run the
    same command again)."""
    dynamics: list[str] = field(default_factory=lambda: ["copy"])
    """Models to plan over: dynamics checkpoints, or copy (copy-last-frame)."""
    depth: list[int] = field(default_factory=lambda: [1])
    """Tree depths (MCTS: maximum depths); each must be labelled in the state set, whose oracle tree at that
    depth judges every planner."""
    planner: PlannerName = "tree"
    """The planner over each model: tree (Algorithm 1) or mcts (gantree.planning.PLANNERS)."""
    simulations: int | None = None
    """With --planner mcts: simulations per decision, each one model prediction (default 64)."""
    unvisited: Literal["zero", "q"] | None = None
    """With --planner mcts: the value an unvisited child counts with in the search, zero (MuZero's, the
    default) or q (the DQN's Q(parent, a))."""
    agent: Path | None = None
    """The agent whose Q-network plans (default: the one the state set was made with)."""
    num_states: int | None = None
    """When making the state set: states to keep (default 2000). Every option for making the state set
    shapes a new set only; given for an existing set, it must match what that set was made with."""
    state_protocol: str | None = None
    """When making the state set: agent (the one the agent was trained under; the default), paper or machado."""
    state_seed: int | None = None
    """When making the state set: game k is env.reset(seed=state_seed + k), default 1000, away from
    the evaluation seeds 0-29."""
    state_epsilon: float | None = None
    """When making the state set: probability of a random action at each agent step (default 0.05)."""
    label_depths: list[int] | None = None
    """When making the state set: depths the oracle tree labels, with --depth added (default 1 2)."""
    state_stride: int | None = None
    """When making the state set: keep every N-th agent step's state (default 8)."""
    state_per_game: int | None = None
    """When making the state set: at most this many states of one game (default 0: --num-states / 8)."""
    state_behaviour: str | None = None
    """When making the state set: visit the states of the agent planning (tree, epsilon-greedy) over this
    model (a dynamics checkpoint with its planning defaults, copy or oracle) instead of the DQN's own
    play: the states a planner's own games reach (e.g. a Breakout serve it stalls at)."""
    every: int = 1
    """Plan from every N-th state of the set only (a faster, coarser benchmark: a depth-2 tree over the cpu
    GAN costs ~63 GFLOP per decision)."""
    min_override: float = 0.0
    """The fitted rule must override the DQN in at least this share of the fit states."""
    rule: tuple[float, ...] = ()
    """Also score these decision rules, given as pairs W TAU (blend weight in [0, 1], trust margin in Q
    units), e.g. --rule 0.5 0.001 0.8 0: a rule fitted on another model or state set, measured here."""
    values_from: Path | None = None
    """An earlier benchmark's --out on the same state set and --every: take the root values of each model
    and depth it planned (same file by digest, planner, options and precision) from its values.npz instead of
    planning again, e.g. to score more --rule pairs in seconds; the others are planned."""
    export: Path | None = None
    """Write the first --dynamics checkpoint here with its rules stored as planning defaults (e.g.
    pretrained/pong/planning.pt): the first --depth and its (w, tau) by default, and (w, tau) per depth; the
    rules fitted here, or the first --rule with --export-rule given."""
    export_rule: Literal["fitted", "given"] = "fitted"
    """The rule --export stores: the one fitted here, or the first --rule pair (a rule fitted elsewhere, e.g. on
    another model, with its figures measured here) at every depth."""
    bf16: bool | None = None
    """bf16 autocast for the learned models' predictions; default: where the device computes bf16 natively
    (AMX, AVX512-BF16 or FEAT_BF16 on CPU), else fp32. Each row records its precision. Refused where no
    --dynamics is a learned model."""
    overwrite: bool = False
    """Replace an existing benchmark.json in --out (and an existing --export file)."""
    quiet: bool = False
    """No progress bars."""


# --- gantree report (gantree.report.html) -------------------------------------------------------
@dataclass
class ReportConfig:
    """One self-contained HTML page (tables, plots, figures) from results and run folders, readable offline."""

    inputs: tyro.conf.Positional[list[Path]]
    """Results folders, run folders or single result files (metrics.json, evaluation.json, ...); folders are
    scanned recursively and any mix may be given."""
    out: Path = Path("report.html")
    """The HTML file to write; its images are embedded, so this one file is the whole report."""
    title: str | None = None
    """Page title; by default 'gantree report' and the games found."""
    overwrite: bool = False
    """Replace --out if it exists (otherwise an existing file is refused)."""


# --- gantree dream (gantree.dream.compare) -------------------------------------------------------
@dataclass
class DreamConfig:
    """The real game and a model's dream of it side by side in a video, from the same start under the same
    actions, with the agent step where they part marked (docs/dream.md)."""

    dynamics: str
    """The model to dream in: a dynamics checkpoint (a train-model run's model.pt, e.g.
    pretrained/pong/gan.pt), or copy (copy-last-frame, with --game)."""
    out: Path = Path("dream.mp4")
    """The video, .mp4 (or .gif); the per-step PSNR and the parting step go beside it as OUT with .json.
    Refuses existing files unless --overwrite."""
    agent: Path | None = None
    """The agent that plays, on the real frames (a DQN checkpoint, e.g. pretrained/pong/dqn.pt); default:
    uniformly random actions seeded by --seed."""
    game: str | None = None
    """The game; default: the model's (or the agent's)."""
    agent_steps: int = 300
    """Agent steps to play after the start (1 agent step = 4 frames); fewer when the real game ends or the
    model predicts a game over."""
    seed: int = 0
    """The real game is env.reset(seed=seed); it seeds the random actions and the agent's epsilon too."""
    epsilon: float = 0.0
    """With --agent: probability of a random action at each agent step."""
    protocol: Literal["paper", "machado"] = "paper"
    """Protocol of the real game."""
    noop_max: int = 0
    """Up to this many random no-op frames at the real game's reset (with --seed, varies the start)."""
    part_psnr: float = 40.0
    """The two part at the first agent step whose PSNR of the dreamt frame against the real one (uint8,
    the model's frame size) is below this, in dB (one-step predictions of the shipped GANs: ~48 dB)."""
    scale: int = 3
    """Each frame pixel is drawn as a scale x scale square in the video."""
    overwrite: bool = False
    """Replace an existing --out video and its .json."""
    serve: bool = False
    """Instead of a video: serve a local web page (http://127.0.0.1:PORT/) where a person plays inside the
    model with the keyboard, and can switch to the real emulator (key M); until Ctrl-C."""
    port: int = 8000
    """With --serve: the local port (0: any free one)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the model and the agent run: auto takes a CUDA GPU when present, else the CPU."""
