"""The prediction figures of the paper: every scale (Figure 3), every action (Figure 4), rollouts (GIF).

Time convention (the dataset's): ``actions[t]`` is taken on seeing ``frames[t]`` and produces
``frames[t+1]``, so a model given ``frames[t-i+1..t]`` and ``actions[t-j+1..t]`` predicts ``frames[t+1]``.
Here ``t`` is called the *start*: the last frame of the true history.

- :func:`figure_scales` (Figure 3): the input frames, the generator's prediction at every scale (coarse to
  fine, each at its own resolution) and the true next frame.
- :func:`figure_actions` (Figure 4): from one history, the next frame predicted for every action ``a_t``,
  and each prediction minus the prediction for action 0 (NOOP in every ALE game), which shows what the
  action changes (in Breakout and Pong: where the paddle goes). Its JSON gives the mean absolute pixel
  difference of each action's prediction to the NOOP one: 0 for every action means the model ignores actions.
- :func:`rollout` (one episode; :func:`gantree.models.dynamics.open_loop_rollout` for a batch): open-loop rollouts with the true actions (the model is fed its
  own predictions); also meant for evaluation. :func:`rollout_gif` animates one: truth | prediction | |difference|.
- :func:`make_prediction_figures`: all of them for a model and a dataset.

Frames are uint8 gray ``[H, W]`` or colour ``[C, H, W]`` (numpy arrays or torch tensors). Figures are drawn
with matplotlib's Agg renderer (``matplotlib.figure.Figure``, no pyplot state) at a fixed size, so the pixel
size of a PNG depends only on its layout; small frames are shown with nearest-neighbour upscaling.
"""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.figure import Figure
from PIL import Image, ImageDraw, ImageFont

from ..errors import UsageError
from ..files import atomic_write, atomic_write_text
from ..models.dynamics import Dynamics, as_uint8_tensor, check_fits_dataset, open_loop_rollout, to_uint8
from ..progress import progress_bar
from ..video import VideoWriter
from .plots import draw_plan

DPI = 100
PANEL_INCHES = 2.0
"""Width of one image panel of a PNG figure; its height follows the frame's aspect ratio."""
PAD_INCHES = 0.05
"""Margin on each side of an image within its panel."""
LABEL_INCHES = 0.3
"""Room above each row of images for the panel titles."""
TITLE_INCHES = 0.55
"""Room at the top of a figure for its two-line title."""
MIN_COLUMNS = 4
"""The narrowest figure, in panels (the title needs about that width)."""
GIF_MIN_HEIGHT = 240
"""GIF panels are upscaled by the smallest integer factor that makes them at least this tall."""
GIF_GAP = 6
"""White pixels between the panels of a GIF frame."""
GIF_HEADER = 40
"""Pixels above the panels of a GIF frame for its two lines of text."""


@dataclass(frozen=True)
class ActionFigure:
    """What :func:`figure_actions` wrote and measured."""

    png: Path
    json: Path
    differences: dict[str, float]
    """Per action meaning: mean absolute pixel difference (0..255) of its prediction to action 0's."""


def _int_actions(actions, name: str) -> torch.Tensor:
    """A sequence, numpy array or tensor of integer actions -> torch int64 (floats are refused)."""
    tensor = actions if isinstance(actions, torch.Tensor) else torch.as_tensor(np.asarray(actions))
    if tensor.numel() == 0:  # an empty list arrives as float64; there is no value to misread
        tensor = tensor.to(torch.int64)
    if tensor.dtype.is_floating_point or tensor.dtype.is_complex or tensor.dtype == torch.bool:
        raise UsageError(f"{name} must be integers, got {tensor.dtype}")
    return tensor.to(torch.int64)


def _history(dynamics: Dynamics, frames, name: str = "frames") -> torch.Tensor:
    """The last ``dynamics.history`` frames of a history ``[n, H, W]`` or ``[n, C, H, W]``."""
    frames = as_uint8_tensor(frames, name)
    if frames.ndim not in (3, 4):
        raise UsageError(f"{name} must be a history [n, H, W] or [n, C, H, W], got shape {tuple(frames.shape)}")
    if len(frames) < dynamics.history:
        raise UsageError(f"{name} holds {len(frames)} frames, the model needs a history of {dynamics.history}")
    return frames[len(frames) - dynamics.history:]


def _true_next(true_next, frame_shape: tuple[int, ...]) -> torch.Tensor | None:
    """The optional true next frame, checked to be one frame like those of the history."""
    if true_next is None:
        return None
    true_next = as_uint8_tensor(true_next, "true_next")
    if tuple(true_next.shape) != frame_shape:
        raise UsageError(f"true_next must be one frame {frame_shape}, got {tuple(true_next.shape)}")
    return true_next


def _last(actions: torch.Tensor, count: int) -> torch.Tensor:
    """The last ``count`` entries of the last axis (``x[..., -0:]`` would be all of them)."""
    return actions[..., actions.shape[-1] - count:]


def _model_name(dynamics) -> str:
    return getattr(dynamics, "name", type(dynamics).__name__)


def _span(symbol: str, first: int, last: int = 0) -> str:
    """``symbol`` at times t-first..t-last as plain text, e.g. ``a_(t-1..t)``, ``x_t``."""
    def time(back):
        return "t" if back == 0 else f"t-{back}"
    if first == last:
        return f"{symbol}_t" if first == 0 else f"{symbol}_({time(first)})"
    return f"{symbol}_({time(first)}..{time(last)})"


def _action_names(actions, meanings: list[str] | None) -> str:
    return ", ".join(meanings[a] if meanings is not None else str(a) for a in actions.tolist())


# --- drawing --------------------------------------------------------------------------------------
def _figure_inches(rows: int, cols: int, frame_shape: tuple[int, ...]) -> tuple[float, float]:
    """(width, height) of a figure of ``rows`` x ``cols`` image panels; PNGs are this times ``DPI`` pixels.

    Figures are at least ``MIN_COLUMNS`` panels wide so that their two-line title fits.
    """
    height, width = frame_shape[-2:]
    image_height = (PANEL_INCHES - 2 * PAD_INCHES) * height / width
    return max(cols, MIN_COLUMNS) * PANEL_INCHES, TITLE_INCHES + rows * (image_height + LABEL_INCHES) + PAD_INCHES


def _panels(rows: int, cols: int, frame_shape: tuple[int, ...], title: str):
    """A figure with a grid of axis-free image panels and a title, every box placed in fixed inches.

    Explicit positions (rather than subplots) keep images at the panel width whatever their aspect ratio,
    so titles never overlap images and no space is wasted.
    """
    width, height = _figure_inches(rows, cols, frame_shape)
    image_width = PANEL_INCHES - 2 * PAD_INCHES
    image_height = image_width * frame_shape[-2] / frame_shape[-1]
    figure = Figure(figsize=(width, height), dpi=DPI)
    axes = np.empty((rows, cols), dtype=object)
    for r in range(rows):
        top = height - TITLE_INCHES - r * (image_height + LABEL_INCHES) - LABEL_INCHES
        for c in range(cols):
            box = (c * PANEL_INCHES + PAD_INCHES) / width, (top - image_height) / height
            axes[r, c] = figure.add_axes((*box, image_width / width, image_height / height))
            axes[r, c].set_axis_off()
    figure.suptitle(title, y=1 - 0.1 / height, va="top", fontsize=9)
    return figure, axes


def _show(ax, frame: torch.Tensor, label: str) -> None:
    """A uint8 gray [h, w] or colour [C, h, w] frame, nearest-neighbour so that pixels stay visible."""
    image = frame.cpu().numpy()
    if image.ndim == 3:
        image = image[0] if image.shape[0] == 1 else np.moveaxis(image, 0, -1)
    ax.imshow(image, cmap="gray" if image.ndim == 2 else None, vmin=0, vmax=255, interpolation="nearest")
    ax.set_title(label, fontsize=8)
    ax.set_axis_on()  # a thin frame around each panel separates black backgrounds
    ax.set_xticks([])
    ax.set_yticks([])


def _show_difference(ax, difference: np.ndarray, limit: float, label: str) -> None:
    """A signed difference image [h, w]: red where the frame got brighter, blue where darker."""
    ax.imshow(difference, cmap="bwr", vmin=-limit, vmax=limit, interpolation="nearest")
    ax.set_title(label, fontsize=8)
    ax.set_axis_on()
    ax.set_xticks([])
    ax.set_yticks([])


def _save(figure: Figure, out_png) -> Path:
    return atomic_write(out_png, lambda handle: figure.savefig(handle, dpi=DPI, format="png"))


# --- Figure 3 -------------------------------------------------------------------------------------
def figure_scales(dynamics: Dynamics, frames, actions, out_png, true_next=None,
                  action_meanings: list[str] | None = None) -> Path:
    """Figure 3: the inputs ``x_{t-i+1..t}``, the prediction at every scale and the true ``x_{t+1}``.

    ``frames``: uint8 ``[n, H, W]`` or ``[n, C, H, W]`` ending at ``x_t`` (the last ``dynamics.history`` are
    used); ``actions``: ``a_{..t}`` (the last ``dynamics.action_history`` are used); ``true_next``: the real
    ``x_{t+1}``, drawn last when given. Models without ``predict_scales`` (copy-last) show their one
    prediction. Returns the PNG's path.
    """
    history = _history(dynamics, frames)
    actions = _int_actions(actions, "actions")
    j = dynamics.action_history
    if actions.ndim != 1 or len(actions) < j:
        raise UsageError(f"actions must be a 1-d sequence of at least {j} actions, got shape {tuple(actions.shape)}")
    actions = _last(actions, j)
    frame_shape = tuple(history.shape[1:])
    true_next = _true_next(true_next, frame_shape)
    if hasattr(dynamics, "predict_scales"):
        scales = [to_uint8(p[0].cpu()) for p in dynamics.predict_scales(history[None], actions[None])]
    else:
        scales = [dynamics.step(history[None], actions[None]).next_frame[0]]
    i, n = len(history), len(scales)
    bottom = n + (true_next is not None)
    acted = f"actions {_span('a', j - 1)} = [{_action_names(actions, action_meanings)}]" if j else "no actions (j = 0)"
    title = (f"Figure 3 - {_model_name(dynamics)}: prediction of x_(t+1) at each of {n} scale(s), coarse to fine\n"
             f"top: input frames {_span('x', i - 1)}; {acted}")
    figure, axes = _panels(2, max(i, bottom), frame_shape, title)
    for k, frame in enumerate(history):
        offset = i - 1 - k
        _show(axes[0, k], frame, "$x_{t}$" if offset == 0 else f"$x_{{t-{offset}}}$")
    for k, prediction in enumerate(scales):
        h, w = prediction.shape[-2:]
        _show(axes[1, k], prediction, f"scale {k + 1}/{n}: $Y_{k + 1}$ ({h}x{w})")
    if true_next is not None:
        _show(axes[1, n], true_next, "true $x_{t+1}$")
    return _save(figure, out_png)


# --- Figure 4 -------------------------------------------------------------------------------------
def _check_action_inputs(dynamics: Dynamics, past: torch.Tensor, count: int, true_action: int | None) -> None:
    """Figure 4's inputs: one meaning per model action, j - 1 past actions, a true action in range."""
    j = dynamics.action_history
    model_actions = getattr(dynamics, "num_actions", count)
    if count < 1 or model_actions != count:
        raise UsageError(f"action_meanings lists {count} actions, the model has {model_actions}")
    if past.ndim != 1 or len(past) < max(j - 1, 0):
        raise UsageError(f"past_actions must be a 1-d sequence of at least j - 1 = {j - 1} actions (those before "
                         f"a_t), got shape {tuple(past.shape)}")
    if true_action is not None and not 0 <= true_action < count:
        raise UsageError(f"true_action {true_action} is not an action (0..{count - 1})")


def figure_actions(dynamics: Dynamics, frames, past_actions, out_png, action_meanings: list[str],
                   true_next=None, true_action: int | None = None) -> ActionFigure:
    """Figure 4: from one history, the next frame predicted for every action, and what each action changes.

    ``frames``: uint8 history ending at ``x_t``; ``past_actions``: the actions before ``a_t``, ending at
    ``a_{t-1}`` (the last ``j - 1`` are used, so for ``j <= 1`` they may be empty). Each action ``a`` in turn
    is appended as ``a_t``. The top row shows ``x_t`` and each prediction; the bottom row the true ``x_{t+1}``
    (when given) and each prediction minus the prediction for action 0 (NOOP), on one colour scale for all
    actions. ``true_action`` (``a_t`` actually taken) is marked when given.

    Writes ``out_png`` and a JSON next to it (same name, ``.json``) with, per action, the mean absolute pixel
    difference (0..255, over all pixels) of its prediction to the NOOP one.
    """
    history = _history(dynamics, frames)
    past = _int_actions(past_actions, "past_actions")
    j = dynamics.action_history
    count = len(action_meanings)
    _check_action_inputs(dynamics, past, count, true_action)
    frame_shape = tuple(history.shape[1:])
    true_next = _true_next(true_next, frame_shape)

    # One batch of `count` identical histories whose last action runs over every action.
    candidates = torch.arange(count)[:, None]
    actions = torch.cat([_last(past, max(j - 1, 0)).expand(count, -1), candidates], dim=1)
    predictions = dynamics.step(history.expand(count, *history.shape), _last(actions, j)).next_frame.cpu()
    signed = predictions.to(torch.int16) - predictions[:1].to(torch.int16)
    per_action = signed.abs().float().reshape(count, -1).mean(dim=1).tolist()
    differences = dict(zip(action_meanings, per_action))
    # Colour frames: the mean signed change over channels, so one diverging map fits all games.
    shown = (signed.float().mean(dim=1) if signed.ndim == 4 else signed.float()).numpy()
    largest = float(np.abs(shown).max())
    limit = max(largest, 1.0)  # all-equal predictions still need a valid colour range

    reference = action_meanings[0]
    context = f"{_span('a', j - 1, 1)} = [{_action_names(_last(past, j - 1), action_meanings)}], " if j > 1 else ""
    ignored = " (the model takes no actions: j = 0)" if j == 0 else ""
    scale = f"red brighter, blue darker, scale +-{limit:.0f}" if largest else "identical for every action"
    title = (f"Figure 4 - {_model_name(dynamics)}: next frame predicted for every action a_t{ignored}\n"
             f"{context}bottom: prediction minus prediction for {reference} ({scale})")
    figure, axes = _panels(2, count + 1, frame_shape, title)
    _show(axes[0, 0], history[-1], "last input $x_t$")
    if true_next is not None:
        taken = f" (a_t = {action_meanings[true_action]})" if true_action is not None else ""
        _show(axes[1, 0], true_next, f"true $x_{{t+1}}${taken}")
    for a, meaning in enumerate(action_meanings):
        mark = " (taken)" if a == true_action else ""
        _show(axes[0, a + 1], predictions[a], f"a_t = {meaning}{mark}")
        _show_difference(axes[1, a + 1], shown[a], limit, f"vs {reference}: mean |d| = {per_action[a]:.3f}")
    png = _save(figure, out_png)
    json_path = png.with_suffix(".json")
    atomic_write_text(json_path, json.dumps({
        "model": _model_name(dynamics),
        "reference_action": reference,
        "mean_abs_difference_to_reference": differences,
        "units": "pixel values 0..255, mean over all pixels (and channels) of the predicted x_(t+1)",
        "past_actions": [action_meanings[a] for a in _last(past, max(j - 1, 0)).tolist()],
        "true_action": action_meanings[true_action] if true_action is not None else None,
    }, indent=2) + "\n")
    return ActionFigure(png=png, json=json_path, differences=differences)


# --- rollouts -------------------------------------------------------------------------------------
def rollout(dynamics: Dynamics, episode_frames, episode_actions, start: int, steps: int
            ) -> tuple[np.ndarray, np.ndarray]:
    """Open-loop rollout in one episode from the true history ending at ``frames[start]``, true actions.

    ``episode_frames`` uint8 ``[T+1, ...]`` and ``episode_actions`` ``[T]`` are an episode's arrays. Needs
    ``max(i, j) - 1 <= start <= T - steps``. Returns ``(predicted, true)``, both uint8 numpy
    ``[steps, *frame]``: the predicted and the real ``frames[start+1..start+steps]``.
    """
    frames = as_uint8_tensor(np.asarray(episode_frames), "episode_frames")
    actions = _int_actions(episode_actions, "episode_actions")
    i, j = dynamics.history, dynamics.action_history
    if actions.ndim != 1 or len(frames) != len(actions) + 1:
        raise UsageError(f"an episode has one frame more than actions, got {len(frames)} frames "
                         f"and actions of shape {tuple(actions.shape)}")
    first, last = max(i, j, 1) - 1, len(actions) - steps
    if steps < 1 or not first <= start <= last:
        raise UsageError(f"a {steps}-step rollout of this model (history {i}, action history {j}) in an episode of "
                         f"{len(actions)} steps needs {first} <= start <= {last}, got start {start}")
    history = frames[start - i + 1:start + 1]
    context = actions[start - j + 1:start + steps]  # a_(t-j+1..t) and the steps - 1 actions after a_t
    predicted = open_loop_rollout(dynamics, history[None], context[None], steps)[0]
    return predicted.numpy(), frames[start + 1:start + steps + 1].numpy()


def _rgb(frame: np.ndarray) -> np.ndarray:
    """One uint8 frame, gray [H, W] or colour [C, H, W] (C = 1 or 3) -> [H, W, 3]."""
    if frame.ndim == 2:
        frame = frame[None]
    return np.moveaxis(np.repeat(frame, 3, axis=0) if len(frame) == 1 else frame, 0, -1)


def rollout_gif(dynamics: Dynamics, episode_frames, episode_actions, start: int, steps: int, out_gif,
                fps: int = 10, action_meanings: list[str] | None = None) -> Path:
    """A GIF of an open-loop :func:`rollout`: per step, truth | prediction | |difference| side by side.

    The header of each GIF frame gives the step number and the (true) action that led to it; the difference
    is the absolute pixel difference (mean over channels) in the ``magma`` colour map, black = exact.
    """
    predicted, truth = rollout(dynamics, episode_frames, episode_actions, start, steps)
    actions = np.asarray(episode_actions)
    difference = np.abs(predicted.astype(np.int16) - truth.astype(np.int16))
    difference = (difference.mean(axis=1) if difference.ndim == 4 else difference).astype(np.uint8)
    heat = (colormaps["magma"](difference)[..., :3] * 255).astype(np.uint8)
    height, width = truth.shape[-2:]
    zoom = max(1, math.ceil(GIF_MIN_HEIGHT / height))
    gap, header = GIF_GAP, GIF_HEADER
    font = ImageFont.load_default(size=13)
    images = []
    for step in range(steps):
        panels = [_rgb(truth[step]), _rgb(predicted[step]), heat[step]]
        canvas = np.full((header + height * zoom, 3 * width * zoom + 2 * gap, 3), 255, np.uint8)
        for k, panel in enumerate(panels):
            x = k * (width * zoom + gap)
            canvas[header:, x:x + width * zoom] = panel.repeat(zoom, axis=0).repeat(zoom, axis=1)
        image = Image.fromarray(canvas)
        draw = ImageDraw.Draw(image)
        action = int(actions[start + step])
        name = action_meanings[action] if action_meanings is not None else str(action)
        draw.text((4, 2), f"{_model_name(dynamics)} open loop: step {step + 1}/{steps} (t+{step + 1}), "
                          f"after a = {name}", fill=(0, 0, 0), font=font)
        for k, label in enumerate(("truth", "prediction", "|difference|")):
            draw.text((k * (width * zoom + gap) + 4, 21), label, fill=(0, 0, 0), font=font)
        images.append(image)
    return atomic_write(out_gif, lambda handle: images[0].save(handle, format="GIF", save_all=True,
                                                               append_images=images[1:], duration=round(1000 / fps),
                                                               loop=0))


# --- all of them ----------------------------------------------------------------------------------
def movement_start(frames: np.ndarray, first: int, last: int) -> int:
    """The ``t`` in ``first..last`` whose next frame differs from ``frames[t]`` in the most pixels (earliest on ties)."""
    if not 0 <= first <= last < len(frames) - 1:
        raise UsageError(f"need 0 <= first <= last < {len(frames) - 1}, got {first}, {last}")
    now, following = frames[first:last + 1], frames[first + 1:last + 2]
    changed = now != following
    if changed.ndim == 4:  # a colour pixel changed if any channel did
        changed = changed.any(axis=1)
    return first + int(changed.reshape(len(changed), -1).sum(axis=1).argmax())


FIGURE_FILES = ("figure3.png", "figure4.png", "figure4.json", "rollout.gif")
"""What :func:`make_prediction_figures` writes into its folder."""


def make_prediction_figures(model, data_path, out_dir, split: str = "test", seed: int = 0,
                            steps: int = 30) -> dict[str, Path]:
    """figure3.png, figure4.png (+ figure4.json) and rollout.gif for a model on one episode of ``split``.

    ``model``: a checkpoint path (see :func:`gantree.load_dynamics`) or a ``Dynamics``. ``seed`` picks the
    episode among those of ``split`` with room for a prediction; the start ``t`` is the one with the most
    changed pixels from ``x_t`` to ``x_{t+1}`` in the first half of the starts from which a ``steps``-step
    rollout fits (all starts, and a shorter rollout, in episodes too short for one). Returns
    ``{"figure3", "figure4", "figure4_json", "rollout"}`` -> path.
    """
    from ..data.episodes import open_dataset
    from ..envs import check_seed
    from ..models.learned import load_dynamics

    if steps < 1:
        raise UsageError(f"steps must be >= 1, got {steps}")
    check_seed(seed)
    dynamics = model if hasattr(model, "step") else load_dynamics(model)
    dataset = open_dataset(data_path)
    check_fits_dataset(dynamics, dataset, str(model) if dynamics is not model else getattr(model, "name", "given"))
    meanings = list(dataset.meta["action_meanings"])
    i, j = dynamics.history, dynamics.action_history
    first = max(i, j, 1) - 1
    episodes = [e for e in dataset.episode_indices(split) if dataset.episode_lengths[e] > first]
    if not episodes:
        raise UsageError(f"{data_path}: no {split} episode is longer than the model's context of {first + 1} frames")
    index = episodes[int(np.random.default_rng(seed).integers(len(episodes)))]
    episode = dataset.episode(index)
    total = episode.steps
    last = total - steps if total - steps >= first else total - 1
    start = movement_start(episode.frames, first, first + (last - first) // 2)
    frames, actions = episode.frames, episode.actions
    history, true_next = frames[start - i + 1:start + 1], frames[start + 1]
    out = Path(out_dir)
    figure3 = figure_scales(dynamics, history, actions[:start + 1], out / "figure3.png", true_next=true_next,
                            action_meanings=meanings)
    figure4 = figure_actions(dynamics, history, actions[:start], out / "figure4.png", meanings,
                             true_next=true_next, true_action=int(actions[start]))
    gif = rollout_gif(dynamics, frames, actions, start, min(steps, total - start), out / "rollout.gif",
                      action_meanings=meanings)
    return {"figure3": figure3, "figure4": figure4.png, "figure4_json": figure4.json, "rollout": gif}


def _widest_decision(agent, env, seed: int, decisions: int, screens=None,
                     progress: bool = False) -> tuple[float, int, object]:
    """Play up to ``decisions`` agent steps of game ``seed``; the (spread, agent step, plan) of the decision
    whose root values differ most. ``screens``: a VideoWriter given the RGB screen of every agent step;
    ``progress``: a bar over the decisions on stderr."""
    observation, _ = env.reset(seed=seed)
    agent.reset()
    best = None
    for step in progress_bar(decisions, "plan", "decision", enabled=progress, iterable=range(decisions)):
        if screens is not None:
            screens.append(env.render())
        plan = agent.plan(observation)
        spread = float(plan.root_values.max() - plan.root_values.min())
        if best is None or spread > best[0]:
            best = (spread, step, plan)
        observation, _, terminated, truncated, _ = env.step(plan.action)
        if terminated or truncated:
            break
    return best


@dataclass(frozen=True)
class TreeChoice:
    """The tree an agent plans with in :func:`draw_decision`; ``None``: the model checkpoint's planning
    default, else the project's (:data:`~gantree.planning.rule.PLANNING_DEFAULTS`)."""

    dynamics: str = "copy"
    """copy, oracle (the real emulator) or a dynamics checkpoint."""
    depth: int | None = None
    """Agent steps looked ahead."""
    tie_tolerance: float | None = None
    """tau, in value units: root scores within it of the best are ties, which go to the DQN's action."""
    blend: float | None = None
    """w in [0, 1]: the tree's weight against the DQN's Q in each first action's score."""
    device: str = "auto"
    """Where the Q-network and a learned model run (auto, cpu, cuda)."""


def draw_decision(agent_path: str | Path, out: str | Path, tree: TreeChoice = TreeChoice(), decisions: int = 300,
                  seed: int = 0, info: dict | None = None, progress: bool = True,
                  video: str | Path | None = None) -> Path:
    """Draw one decision of an agent's tree search: ``out/plan.png`` and ``out/plan.json``.

    Plays one game (``env.reset(seed=seed)``) with the agent planning with ``tree``, for up to ``decisions``
    agent steps, and draws the decision whose root values (best leaf value per first action) differ most:
    one where the choice mattered. ``info``: more details for plan.json; ``progress``: a bar over the
    decisions on stderr; ``video``: also write the game played as this video (``.mp4`` or ``.gif``; the
    emulator's RGB screen at every agent step, encoded as it plays). Returns the PNG's path."""
    from ..agents import load_agent
    from ..envs import AtariEnv

    if decisions < 1:
        raise UsageError(f"--decisions must be >= 1, got {decisions}")
    settings = load_agent(agent_path).settings
    if settings is None:
        raise UsageError(f"{agent_path}: the agent checkpoint records no env settings")
    env = AtariEnv(settings)
    agent = load_agent(agent_path, planner="tree", depth=tree.depth, dynamics=tree.dynamics, env=env,
                       tie_tolerance=tree.tie_tolerance, blend=tree.blend, device=tree.device)
    depth = agent.planner.config.depth
    with contextlib.ExitStack() as stack:
        screens = None if video is None else stack.enter_context(VideoWriter(video, fps=60 / settings.frameskip))
        spread, step, plan = _widest_decision(agent, env, seed, decisions, screens, progress)
    details = {"game": settings.game, "agent": str(agent_path), "dynamics": str(tree.dynamics), "model": plan.model,
               "depth": depth, "tie_tolerance": agent.planner.config.tie_tolerance,
               "blend": agent.planner.config.blend, "agent_step": step, "seed": seed, "value_mode": plan.value_mode,
               "greedy_action": settings.action_meanings[plan.greedy_action],
               "root_q": [round(float(v), 4) for v in plan.root_q], "seconds": round(plan.seconds, 4),
               "picked": f"the largest spread of root values ({spread:.4f}) in up to {decisions} "
                         "decisions", **(info or {})}
    return draw_plan(plan.first_frames, plan.root_values, plan.action, list(settings.action_meanings),
                     Path(out) / "plan.png", details)
