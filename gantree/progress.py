"""Progress of games being played, on stderr: games done of all, the current game's agent steps and score,
and the time left (tqdm's estimate from the games done so far)."""

from __future__ import annotations

import time
from typing import Any

from tqdm import tqdm


class GameProgress:
    """A progress bar over ``games`` games (``done`` of them already played); ``enabled=False`` shows nothing.

    ``step`` is called by the game loop at every agent step and redraws at most every ``every_s`` seconds,
    so a long game is never silent; ``game_done`` advances the bar by one game."""

    def __init__(self, games: int, done: int = 0, enabled: bool = True, what: str = "evaluate",
                 every_s: float = 1.0):
        self.bar = tqdm(total=games, initial=done, unit="game", desc=what, disable=not enabled, dynamic_ncols=True,
                        mininterval=every_s)
        self.enabled = enabled
        self.every_s = every_s
        self._shown = 0.0
        self.last_game = ""

    def step(self, episode: int, agent_steps: int, score: float) -> None:
        """Game ``episode`` has run ``agent_steps`` agent steps and scored ``score`` so far."""
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._shown >= self.every_s:
            self._shown = now
            self.bar.set_postfix_str(f"{self.last_game}game {episode}: step {agent_steps:,}, score {score:g}")

    def game_done(self, record: dict[str, Any]) -> None:
        """One more game finished (``record`` as ``play_episode`` returns it)."""
        self.last_game = f"game {record['episode']} scored {record['score']:g} in {record['length']:,} steps; "
        self.bar.set_postfix_str(self.last_game.rstrip("; "), refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()

    def __enter__(self) -> GameProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
