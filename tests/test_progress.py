"""The games' progress display: a bar on a terminal, plain lines in a log file."""

import io

import gantree.progress as progress_module
from gantree.progress import LOG_EVERY_S, GameProgress, progress_bar


class Clock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def test_progress_in_a_log_file_is_a_line_a_minute_and_one_per_game(monkeypatch):
    clock = Clock()
    monkeypatch.setattr(progress_module.time, "monotonic", clock)
    log = io.StringIO()  # not a terminal
    with GameProgress(3, done=1, stream=log) as progress:
        for step in range(1, 200):
            clock.now += 1.0  # one agent step a second: a status line every LOG_EVERY_S of them
            progress.step(1, step, score=step // 10)
        progress.game_done({"episode": 1, "score": 19, "length": 199})
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue()  # no redrawn bar
    status = [line for line in lines if "step" in line and "scored" not in line]
    assert len(status) == int(199 // LOG_EVERY_S)
    assert status[0] == f"evaluate: 1 of 3 games done; game 1: step {int(LOG_EVERY_S)}, score {int(LOG_EVERY_S) // 10}"
    assert lines[-1] == "evaluate: 2 of 3 games done; game 1 scored 19 in 199 steps"


def test_disabled_progress_writes_nothing():
    log = io.StringIO()
    with GameProgress(2, enabled=False, stream=log) as progress:
        progress.step(0, 1, 0.0)
        progress.game_done({"episode": 0, "score": 1, "length": 5})
    assert log.getvalue() == ""


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_bar_in_a_log_file_is_plain_lines_not_redraws():
    log = io.StringIO()
    bar = progress_bar(500, "labelling states", "state", stream=log)
    for _ in range(500):  # well within a minute: no line between the first and the last
        bar.update(1)
    bar.close()
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue()
    assert len(lines) == 2, lines
    assert lines[0].startswith("labelling states:   0%") and "0/500" in lines[0]
    assert lines[1].startswith("labelling states: 100%") and "500/500" in lines[1]


def test_a_bar_on_a_terminal_redraws_and_a_disabled_one_is_silent():
    terminal = Terminal()
    with progress_bar(3, "eval test", "window", stream=terminal) as bar:
        bar.update(3)
    assert "\r" in terminal.getvalue() and "3/3" in terminal.getvalue()
    log = io.StringIO()
    with progress_bar(3, "eval test", "window", enabled=False, stream=log) as bar:
        bar.update(3)
    assert log.getvalue() == ""
