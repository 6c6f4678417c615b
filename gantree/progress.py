"""Progress of long work on stderr. :class:`GameProgress`: games being played (games done of all, the
current game's agent steps and score, and the time left: tqdm's estimate from the games done so far).
:func:`progress_bar`: any other count (training iterations, states labelled, windows scored). Where stderr
is not a terminal (a log file) both write plain lines, at most one a minute, instead of a redrawn bar."""

from __future__ import annotations

import sys
import time
from typing import IO, Any

from tqdm import tqdm

LOG_EVERY_S = 60.0
"""Seconds between the status lines written where stderr is not a terminal."""


class _LogLines:
    """A file for tqdm that turns its redraws (``\\r`` + the bar, padded) into one plain line each."""

    def __init__(self, stream: IO[str]):
        self.stream = stream

    def write(self, text: str) -> None:
        line = text.replace("\r", "").rstrip()
        if line:
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(total: int | None = None, desc: str = "", unit: str = "it", enabled: bool = True,
                 stream: IO[str] | None = None, **options: Any) -> tqdm:
    """A tqdm bar over ``total`` ``unit`` on ``stream`` (default stderr); ``options`` are tqdm's own
    (``initial``, ``smoothing``). On a terminal it redraws in place (in a notebook it is tqdm's widget);
    elsewhere, a log file, it writes a plain line at most every :data:`LOG_EVERY_S` seconds and one when
    closed. ``enabled=False`` shows nothing."""
    from tqdm.auto import tqdm as auto_tqdm

    stream = sys.stderr if stream is None else stream
    in_notebook = any(base.__module__ == "tqdm.notebook" for base in auto_tqdm.__mro__)
    if in_notebook and stream is sys.stderr:  # its widget
        return auto_tqdm(total=total, desc=desc, unit=unit, disable=not enabled, **options)
    if stream.isatty():
        return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True, file=stream,
                    **options)
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=_LogLines(stream), ncols=100,
                mininterval=LOG_EVERY_S, maxinterval=LOG_EVERY_S, **options)


class GameProgress:
    """A progress bar over ``games`` games (``done`` of them already played); ``enabled=False`` shows nothing.

    ``step`` is called by the game loop at every agent step and redraws at most every ``every_s`` seconds,
    so a long game is never silent; ``game_done`` advances the bar by one game. On a ``stream`` that is not
    a terminal the bar becomes lines: a status line at most every :data:`LOG_EVERY_S` seconds and one line
    per finished game."""

    def __init__(self, games: int, done: int = 0, enabled: bool = True, what: str = "evaluate",
                 every_s: float = 1.0, stream: IO[str] | None = None):
        self.stream = sys.stderr if stream is None else stream
        self.lines = enabled and not self.stream.isatty()
        self.bar = tqdm(total=games, initial=done, unit="game", desc=what, disable=not enabled or self.lines,
                        dynamic_ncols=True, mininterval=every_s, file=self.stream)
        self.enabled = enabled
        self.every_s = max(every_s, LOG_EVERY_S) if self.lines else every_s
        self.games, self.done, self.what = games, done, what
        self._shown = time.monotonic() if self.lines else 0.0
        self.last_game = ""

    def step(self, episode: int, agent_steps: int, score: float) -> None:
        """Game ``episode`` has run ``agent_steps`` agent steps and scored ``score`` so far."""
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._shown >= self.every_s:
            self._shown = now
            status = f"game {episode}: step {agent_steps:,}, score {score:g}"
            if self.lines:
                self._line(f"{self.done} of {self.games} games done; {status}")
            else:
                self.bar.set_postfix_str(f"{self.last_game}{status}")

    def game_done(self, record: dict[str, Any]) -> None:
        """One more game finished (``record`` as ``play_episode`` returns it)."""
        self.done += 1
        self.last_game = f"game {record['episode']} scored {record['score']:g} in {record['length']:,} steps; "
        if self.lines:
            self._line(f"{self.done} of {self.games} games done; {self.last_game.rstrip('; ')}")
            return
        self.bar.set_postfix_str(self.last_game.rstrip("; "), refresh=False)
        self.bar.update(1)

    def _line(self, text: str) -> None:
        print(f"{self.what}: {text}", file=self.stream, flush=True)

    def close(self) -> None:
        self.bar.close()

    def __enter__(self) -> GameProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
