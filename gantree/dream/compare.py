"""The real game and a model's dream of it, side by side, in a video (``gantree dream``).

Both start from the same real history (:func:`~gantree.dream.env.start_from_env`) and then take the same
actions: the agent's, chosen on the *real* frames, or uniformly random ones. Each video frame shows the
real observation, the dreamt one and their absolute difference at the model's frame size, and each
agent step's PSNR of the dream against the real frame (uint8, full frame, in dB).

Where they part: the first agent step whose PSNR is below ``part_psnr`` (default
:data:`PART_PSNR_DB`). From that frame on the dream's panel has a red border and the status line says
"parted at step k". 40 dB is a mean squared error of 6.5 grey levels squared, less than one missing
Pong ball at 84x84 (a 2x4 ball 150 levels off is 34 dB): one-step predictions of the shipped GANs
score about 48 dB, and the copy-last-frame model about 38.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..checkpoints import load_checkpoint
from ..envs import resolve_game
from ..errors import UsageError
from ..files import atomic_write_json
from ..locks import file_lock
from ..shipped import model_file
from ..video import VideoWriter
from .env import DreamEnv, as_rgb, context_frames, real_game, start_from_env

PART_PSNR_DB = 40.0
"""Default threshold of parting, in dB (see the module docstring)."""

GAP, HEADER, FOOTER = 6, 22, 22
"""Pixels between panels, of the label band above them and the status band below."""
RED, WHITE, GREY = (230, 40, 40), (235, 235, 235), (150, 150, 150)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR of two uint8 frames in dB (inf when they are equal)."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0 ** 2 / mse)


def compose(real: np.ndarray, dream: np.ndarray, labels: tuple[str, str, str], status: str, parted: bool,
            scale: int) -> np.ndarray:
    """One video frame: the real frame, the dream and |real - dream| side by side (each pixel a ``scale``
    square), labels above, ``status`` below; the dream's panel framed in red once ``parted``."""
    from PIL import Image, ImageDraw, ImageFont

    panels = [as_rgb(real), as_rgb(dream), as_rgb(np.abs(real.astype(np.int16) - dream).astype(np.uint8))]
    height, width = panels[0].shape[0] * scale, panels[0].shape[1] * scale
    canvas = np.zeros((HEADER + height + FOOTER, 3 * width + 2 * GAP, 3), np.uint8)
    for k, panel in enumerate(panels):
        left = k * (width + GAP)
        canvas[HEADER:HEADER + height, left:left + width] = panel.repeat(scale, axis=0).repeat(scale, axis=1)
    if parted:
        left = width + GAP
        for edge in (slice(0, 3), slice(-3, None)):  # a 3-pixel red frame inside the dream's panel
            canvas[HEADER:HEADER + height, left:left + width][edge] = RED
            canvas[HEADER:HEADER + height, left:left + width][:, edge] = RED
    image = Image.fromarray(canvas)
    draw, font = ImageDraw.Draw(image), ImageFont.load_default(size=13)
    for k, label in enumerate(labels):
        draw.text((k * (width + GAP) + 4, 4), label, fill=WHITE, font=font)
    draw.text((4, HEADER + height + 4), status, fill=RED if parted else GREY, font=font)
    return np.asarray(image)


def random_policy(num_actions: int, seed: int):
    """Uniformly random actions from a generator seeded by ``seed`` (the observation is ignored)."""
    rng = np.random.default_rng(seed)
    return lambda observation: int(rng.integers(num_actions))


def dream_beside_real(model, config, game: str, policy=None, actions: dict | None = None,
                      stale: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Play the real ``game`` and dream it in ``model`` side by side into the video ``config.out`` (see the
    module docstring; ``config``: a :class:`gantree.configs.DreamConfig`, of which the real game's
    protocol, no-ops and seed, the agent steps, the parting PSNR and the video's scale are read); returns
    what happened (per-step PSNR, the parting step, scores).

    ``policy``: ``policy(real observation) -> action`` (e.g. an Agent's ``act``, reset); default uniformly
    random actions seeded by ``config.seed`` (the real game is ``reset(seed=config.seed)``). The game
    plays ``config.agent_steps`` steps after the start, fewer when the real game ends or the model predicts
    a game over. ``actions``: the action set's options of :func:`~gantree.dream.env.real_game` (the
    recorded ``action_meanings``, ``num_actions``, ``who``); default the game's minimal set, refused where
    the model takes another number of actions. ``stale``: files removed just before the finished video takes
    its name (:class:`~gantree.video.VideoWriter`'s).
    """
    agent_steps, seed, part_psnr, scale, video = (config.agent_steps, config.seed, config.part_psnr, config.scale,
                                                  config.out)
    if not (isinstance(agent_steps, int) and agent_steps >= 1):
        raise UsageError(f"--agent-steps must be an integer >= 1, got {agent_steps!r}")
    if not part_psnr > 0:
        raise UsageError(f"--part-psnr must be > 0 dB, got {part_psnr}")
    if not (isinstance(scale, int) and 1 <= scale <= 8):
        raise UsageError(f"--scale must be an integer in 1..8, got {scale!r}")
    real = real_game(model, game, config.protocol, config.noop_max, **(actions or {}))
    if policy is None:
        policy = random_policy(real.settings.num_actions, seed)
    observation, _ = real.reset(seed=seed)
    dream = DreamEnv(model, start=start_from_env(real, context_frames(model), policy), num_actions=real.settings.num_actions,
                     max_episode_steps=agent_steps)
    dreamt, _ = dream.reset(seed=seed)
    observation = real.observation
    name = getattr(model, "name", type(model).__name__)
    labels = (f"real {real.settings.game}", f"dream ({name})", "|real - dream|")
    record: dict[str, Any] = {"psnr_db": [], "actions": [], "parted_at_agent_step": None, "real_score": 0.0,
                              "dream_reward": 0.0, "ended": "agent steps"}
    with VideoWriter(video, fps=60 / real.settings.frameskip, stale=stale) as writer:
        step = 0
        while True:
            writer.append(_frame(record, step, observation, dreamt, labels, part_psnr, scale))
            if step == agent_steps or record["ended"] != "agent steps":
                break
            action = int(policy(observation))
            observation, reward, terminated, truncated, _ = real.step(action)
            dreamt, dream_reward, dream_over, _, _ = dream.step(action)
            record["actions"].append(action)
            record["real_score"] += reward
            record["dream_reward"] += dream_reward
            if terminated or truncated or dream_over:
                record["ended"] = ("real game over" if terminated else "real game cut" if truncated
                                   else "the model predicted game over")
            step += 1
    record.update(game=real.settings.game, action_meanings=list(real.settings.action_meanings), model=name,
                  agent_steps=len(record["actions"]), seed=seed, part_psnr_db=part_psnr, video=str(video),
                  frames=writer.frames)
    return record


def _frame(record: dict[str, Any], step: int, real: np.ndarray, dreamt: np.ndarray, labels, part_psnr: float,
           scale: int) -> np.ndarray:
    """Record step ``step``'s PSNR (and the parting) in ``record``; its video frame."""
    quality = psnr(real, dreamt)
    record["psnr_db"].append(round(quality, 2) if np.isfinite(quality) else None)
    if record["parted_at_agent_step"] is None and quality < part_psnr:
        record["parted_at_agent_step"] = step
    parted = record["parted_at_agent_step"]
    status = f"agent step {step}   PSNR {quality:.1f} dB"
    if parted is not None:
        status += f"   parted at step {parted} (PSNR < {part_psnr:g} dB)"
    return compose(real, dreamt, labels, status, parted is not None, scale)


def summary_path(video: str | Path) -> Path:
    """Where ``gantree dream`` records a video's numbers: beside it, ``.json`` for its suffix."""
    return Path(video).with_suffix(".json")


def run_dream(config) -> int:
    """``gantree dream`` (options: :class:`gantree.configs.DreamConfig`)."""
    import sys

    from ..provenance import git_revision

    if config.serve:
        return _serve(config)
    out, summary = Path(config.out), summary_path(config.out)
    if out.suffix.lower() not in (".mp4", ".gif"):
        raise UsageError(f"--out {out}: the video must end in .mp4 or .gif")
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder: name the video file")
    # Locked by the .json, the name a .mp4 and a .gif of one stem share; checked under the lock, so two
    # dreams of one video cannot both pass.
    with file_lock(summary, "dream", what=out):
        existing = [str(p) for p in (out, summary) if p.exists()]
        if existing and not config.overwrite:
            raise UsageError(f"{' and '.join(existing)} already exist{'s' if len(existing) == 1 else ''}; pass --overwrite or choose another --out")
        model, game, policy, actions = _model_and_policy(config)
        record = dream_beside_real(model, config, game, policy, actions, stale=(summary,))
        record.update(dynamics=str(config.dynamics), agent=None if config.agent is None else str(config.agent),
                      command="gantree " + " ".join(sys.argv[1:]), git_revision=git_revision())
        atomic_write_json(summary, record)
    parted = record["parted_at_agent_step"]
    print(f"video         {out} ({record['frames']} frames, {record['agent_steps']} agent steps, ended: "
          f"{record['ended']})\nparted        "
          + (f"at agent step {parted} (PSNR < {config.part_psnr:g} dB)" if parted is not None else "never")
          + f"\nnumbers       {summary}")
    return 0


def _serve(config) -> int:
    """``gantree dream --serve``: the play page (:mod:`gantree.dream.serve`) until Ctrl-C."""
    from .serve import serve

    if config.agent is not None:
        raise UsageError("--serve is played with the keyboard: --agent is for the video")
    if not 0 <= config.port <= 65535:
        raise UsageError(f"--port must be in 0..65535, got {config.port}")
    model, game, _, actions = _model_and_policy(config)
    serve(model, game, config.seed, config.port, actions)
    return 0


def recorded_action_meanings(dynamics) -> tuple[str, ...] | None:
    """The action names of the data a dynamics checkpoint (a path or shipped name) was trained on, as its
    dataset meta records them; None for copy, a model object, or a checkpoint that records none."""
    if not isinstance(dynamics, str | Path) or str(dynamics) in ("copy", "oracle"):
        return None
    names = (load_checkpoint(model_file(dynamics, "dynamics"), kind="dynamics").get("dataset") or {}).get(
        "action_meanings")
    return None if names is None else tuple(names)


def _model_and_policy(config):
    """The dream's model, the game, the policy (an agent's act, or random) of ``gantree dream`` and the
    options of the real game's action set (:func:`~gantree.dream.env.real_game`)."""
    from ..agents import load_agent, resolve_dynamics

    if str(config.dynamics) == "oracle":
        raise UsageError("--dynamics oracle: the emulator is the real game; dream in a model (a dynamics checkpoint, "
                         "a shipped model such as pong/gan, or copy)")
    model = resolve_dynamics(config.dynamics, device=config.device)
    agent = None if config.agent is None else load_agent(config.agent, epsilon=config.epsilon, seed=config.seed,
                                                         device=config.device)
    agent_game = agent.settings.game if agent is not None and agent.settings is not None else None
    game = resolve_game(config.game) if config.game else getattr(model, "game", None) or agent_game
    if game is None:
        raise UsageError("the copy model dreams no game of its own: pass --game")
    for what, other in (("the model dreams", getattr(model, "game", None)), ("the agent plays", agent_game)):
        if other is not None and other != game:
            raise UsageError(f"{what} {other}, not {game}")
    meanings = recorded_action_meanings(config.dynamics)
    if agent is None:
        return model, game, None, {"action_meanings": meanings}
    agent_meanings = agent.settings.action_meanings if agent.settings is not None else None
    if meanings is not None and agent_meanings is not None and tuple(agent_meanings) != meanings:
        raise UsageError(f"the agent plays the actions {list(agent_meanings)}, the model was trained on "
                         f"{list(meanings)}")
    shape, actions = getattr(model, "frame_shape", None), getattr(model, "num_actions", None)
    if shape is not None and tuple(agent.frame_shape) != tuple(shape):
        raise UsageError(f"the agent sees frames {tuple(agent.frame_shape)}, the model predicts {tuple(shape)}")
    if actions is not None and agent.num_actions != actions:
        raise UsageError(f"the agent has {agent.num_actions} actions, the model {actions}")
    agent.reset()
    real = {"action_meanings": agent_meanings or meanings}
    if actions is None:  # a model of no action count (copy): the agent's must be the real game's
        real.update(num_actions=agent.num_actions, who="the agent")
    return model, game, agent.act, real
