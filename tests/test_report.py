"""The HTML report: built from small inputs in the formats the commands write, checked as text and in Chromium.

The inputs are made with the producers' own code where it is cheap (eval-model's ``PredictionReport`` and
metric functions, train-agent's config dataclass and env settings), and by hand in the exact shape of the
records ``gantree evaluate`` and ``train_agent`` write where running them would take minutes.
"""

import base64
import io
import json
import re
import subprocess
import sys
from dataclasses import asdict
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import torch
import tyro
from PIL import Image

from gantree import __version__
from gantree.envs import env_settings
from gantree.errors import UsageError
from gantree.evaluation import EvalModelConfig, PredictionReport
from gantree.metrics import frame_metrics, psnr, sharpness_difference, summarise
from gantree.report.html import ReportConfig, build_report
from gantree.report.plots import draw_plan
from gantree.report.scan import ORACLE, scan
from gantree.training.dqn import TrainAgentConfig

CHROMIUM = Path("/usr/bin/chromium")


# --- inputs in the commands' formats ---------------------------------------------------------------------
def write_metrics_json(folder: Path, game="pong", horizon=10) -> dict:
    """A metrics.json as ``run_eval_model`` writes it: per model and horizon, ``summarise`` of frame metrics."""
    generator = torch.Generator().manual_seed(0)
    truth = torch.randint(0, 256, (6, horizon, 84, 84), generator=generator, dtype=torch.uint8)
    last = torch.randint(0, 256, (6, 84, 84), generator=generator, dtype=torch.uint8)
    truth[:2, 0] = last[:2]  # two windows whose next frame is the last input: no changed pixel at h = 1
    metrics = {}
    for k, model in enumerate(("gan", "mathieu", "copy_last")):
        noise = torch.randint(-20 * (k + 1), 20 * (k + 1) + 1, truth.shape, generator=generator)
        predicted = (truth.to(torch.int64) + noise).clamp(0, 255).to(torch.uint8)
        metrics[model] = {}
        for h in range(horizon):
            values = frame_metrics(predicted[:, h], truth[:, h], last)
            values["psnr_paper"] = psnr(predicted[:, h], truth[:, h], convention="paper")
            values["sharp_diff_paper"] = sharpness_difference(predicted[:, h], truth[:, h], convention="paper")
            metrics[model][h + 1] = summarise(values)
    report = PredictionReport(models=list(metrics), metrics=metrics, windows=len(truth), split="test", game=game)
    config = EvalModelConfig(checkpoint=[Path("runs/gan/model.pt"), Path("runs/mathieu/model.pt")], data=Path("d"),
                             out=folder)
    report.info = {"command": f"gantree eval-model --checkpoint runs/gan/model.pt --out {folder}",
                   "config": json.loads(json.dumps(asdict(config), default=str)),
                   "checkpoints": {"gan": "runs/gan/model.pt", "mathieu": "runs/mathieu/model.pt"},
                   "git_revision": "abc1234", "seconds": 1.5}
    folder.mkdir(parents=True)
    text = json.dumps(asdict(report), indent=2) + "\n"
    (folder / "metrics.json").write_text(text)
    return json.loads(text)


def write_evaluation_json(folder: Path, planner="none", depth=0, dynamics=None, scores=(-21.0, -19.0),
                          **extra) -> None:
    """An evaluation.json with the keys of ``evaluate_agent`` plus those ``gantree evaluate`` adds
    (``extra``: more, or others)."""
    folder.mkdir(parents=True)
    result = {"episodes": len(scores), "seed": 0, "epsilon": 0.0, "planner": planner, "depth": depth,
              "scores": list(scores), "lengths": [800] * len(scores), "score_mean": float(np.mean(scores)),
              "score_std": float(np.std(scores)), "truncated_episodes": 0, "decisions": 1600,
              "latency_ms": {"mean": 1.2, "p50": 1.1, "p95": 2.5}, "game": "pong", "protocol": "paper",
              "noop_max": 30, "dynamics": dynamics, "agent_path": "runs/dqn0",
              "command": f"gantree evaluate --agent runs/dqn0 --out {folder}", "git_revision": "def5678", **extra}
    (folder / "evaluation.json").write_text(json.dumps(result, indent=2) + "\n")


def write_agent_run(folder: Path, seed: int, scores: list[float], planner="none", dynamics="copy",
                    finished=True, protocol="paper") -> None:
    """A train-agent run folder: config.json as ``train_agent`` writes it and metrics.jsonl records."""
    cfg = TrainAgentConfig(out=folder, game="pong", seed=seed, agent_steps=1000 * len(scores), planner=planner,
                           dynamics=dynamics, eval_every_agent_steps=1000, protocol=protocol)
    settings = env_settings("pong", protocol=protocol)
    folder.mkdir(parents=True)
    config = {**asdict(cfg), "env_settings": settings.to_dict(), "qnet": {"channels": [32, 64, 64]},
              "gantree_version": __version__}
    (folder / "config.json").write_text(json.dumps(config, indent=2, default=str) + "\n")
    lines = []
    for k, score in enumerate(scores):
        steps = 1000 * (k + 1)
        stamp = {"agent_steps": steps, "frames": 4 * steps, "gradient_steps": steps // 4, "seconds": float(k)}
        lines.append({"event": "episode", **stamp, "episode": k + 1, "return": score, "length": 900,
                      "truncated": False, "epsilon": 0.5})
        lines.append({"event": "train", **stamp, "loss": 0.01, "q_mean": 0.1, "epsilon": 0.5,
                      "agent_steps_per_second": 200.0})
        lines.append({"event": "eval", **stamp, "score_mean": score, "score_std": 1.0, "scores": [score - 1, score + 1],
                      "lengths": [900, 900], "latency_ms_mean": 1.0, "latency_ms_p95": 2.0})
    text = "".join(json.dumps(line) + "\n" for line in lines)
    (folder / "metrics.jsonl").write_text(text + ('{"event": "ev' if not finished else ""))  # a record cut short
    if finished:
        (folder / "summary.json").write_text(json.dumps({"game": "pong", "final_eval": None}) + "\n")


def tiny_png(path: Path, colour=(200, 40, 40)) -> None:
    Image.new("RGB", (40, 30), colour).save(path)


def tiny_gif(path: Path) -> None:
    frames = [Image.new("RGB", (40, 30), (k * 60, 0, 0)) for k in range(3)]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=100, loop=0)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """A results tree with every part but Figure 4 and the planning decision, plus files the report must skip."""
    root = tmp_path_factory.mktemp("report")
    results = root / "results" / "pong"
    metrics = write_metrics_json(results / "prediction")
    figures = results / "figures"
    figures.mkdir()
    tiny_png(figures / "figure3.png")
    tiny_gif(figures / "rollout.gif")
    write_evaluation_json(results / "eval" / "dqn", scores=(-21.0, -19.0))
    write_evaluation_json(results / "eval" / "oracle", planner="oracle", depth=1, dynamics="oracle",
                          scores=(15.0, 17.0))
    write_evaluation_json(results / "eval" / "gan-machado", planner="tree", depth=2, dynamics="runs/gan/model.pt",
                          scores=(5.0, 9.0, 9.0), model="gan", protocol="machado", blend=0.5, tie_tolerance=0.0,
                          override_rate=0.4, effective_override_rate=0.3, distinct_games=2)
    runs = root / "runs"
    write_agent_run(runs / "dqn0", 0, [-21.0, -18.0, -15.0])
    write_agent_run(runs / "dqn1", 1, [-20.0, -16.0, -11.0], finished=False)
    (runs / "dqn1" / "provenance.jsonl").write_text("".join(json.dumps(
        {"agent_steps": steps, "started": "2026-12-17T10:00:00+00:00", "command": "gantree train-agent --game pong",
         "git_revision": revision, "gantree_version": __version__}) + "\n" for steps, revision in
        ((0, "aaa1111"), (2000, "bbb2222"))))
    write_agent_run(runs / "oracle0", 0, [-10.0, 5.0, 12.0], planner="tree", dynamics="oracle")
    # A dynamics training run has metrics.jsonl and config.json too; a broken metrics.json must not crash.
    (runs / "dyn").mkdir()
    (runs / "dyn" / "config.json").write_text(json.dumps({"model": "gan", "data": "d"}))
    (runs / "dyn" / "metrics.jsonl").write_text(json.dumps({"iteration": 1, "loss/l2": 0.1}) + "\n")
    (runs / "broken").mkdir()
    (runs / "broken" / "metrics.json").write_text("{not json")
    out = root / "report.html"
    build_report([root / "results", runs], out)
    return {"root": root, "out": out, "html": out.read_text(encoding="utf-8"), "metrics": metrics}


# --- reading the page ------------------------------------------------------------------------------------
class Links(HTMLParser):
    """Every src and href of the page, and the ids it defines."""

    def __init__(self):
        super().__init__()
        self.urls, self.ids = [], set()

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if name in ("src", "href"):
                self.urls.append(value)
            if name == "id":
                self.ids.add(value)


def rows(page: str) -> list[str]:
    """The table rows' text, tags stripped."""
    return [re.sub(r"<[^>]+>", " ", row) for row in re.findall(r"<tr>(.*?)</tr>", page, flags=re.S)]


def row_with(page: str, *needles: str) -> str:
    matches = [r for r in rows(page) if all(n in r for n in needles)]
    assert matches, f"no table row holds {needles}"
    return matches[0]


# --- the page's contents ---------------------------------------------------------------------------------
def test_sections_table_of_contents_and_footer(results):
    page = results["html"]
    links = Links()
    links.feed(page)
    for anchor in ("table1", "figures", "scores", "curves", "plan", "skipped"):
        assert anchor in links.ids and f"#{anchor}" in links.urls, anchor
    assert "<title>gantree report: Pong</title>" in page
    assert "generated at" in page.lower() and f"gantree {__version__}" in page
    assert "oracle</b> is the real emulator" in page and "not a learned model" in page


def test_table1_puts_the_papers_numbers_beside_ours(results):
    page, metrics = results["html"], results["metrics"]["metrics"]
    gan, mathieu = metrics["gan"]["1"], metrics["mathieu"]["1"]
    action = row_with(page, "Pong action", "13.7", "15.0")
    assert f"{gan['psnr_paper']:.2f}" in action and f"{gan['sharp_diff_paper']:.2f}" in action
    non_action = row_with(page, "Pong non-action", "22.5", "17.2")
    assert f"{mathieu['psnr_paper']:.2f}" in non_action
    assert "not measured" in row_with(page, "Breakout action", "14.5", "12.8")
    assert "not measured" in row_with(page, "BeamRider non-action", "3.0", "12.3")
    # The per-game table: every metric in both conventions at horizons 1, 3, 5, 10, the paper's at h = 1.
    one = row_with(page, "gan", f"{gan['psnr']:.2f}", f"{gan['psnr_changed']:.2f}", f"{gan['ssim']:.4f}")
    assert "13.7" in one and "15.0" in one
    ten = metrics["copy_last"]["10"]
    assert row_with(page, "copy_last", f"{ten['psnr']:.2f}", f"{ten['sharp_diff']:.2f}")
    assert sum("13.7" in r for r in rows(page)) == 2  # the side-by-side row and gan at h = 1, nowhere else
    assert "At h = 1, PSNR changed is over the 4 of 6 windows whose true frame changed" in page
    assert "abc1234" in page and "gantree eval-model --checkpoint runs/gan/model.pt" in page  # provenance
    assert 'alt="Pong PSNR changed vs horizon"' in page


def test_figures_scores_curves_and_missing_parts(results):
    page = results["html"]
    assert "<b>Figure 3.</b>" in page and "<b>Rollout.</b>" in page
    assert "not available: Figure 4 (figure4.png)" in page and "gantree figures --checkpoint" in page
    assert "not available: a planning decision (plan.json + plan.png)" in page
    # Scores: DQN and the oracle labelled as the real emulator, with p50 / p95 latency.
    assert row_with(page, "Pong", "DQN", "-20.0 \u00b1 1.0", "1.10 / 2.50")
    assert row_with(page, f"DQN + tree d=1 over {ORACLE}", "16.0 \u00b1 1.0")
    # A learned model's row names its file, the protocol, the standard error, distinct games and overrides.
    learned = row_with(page, "DQN + tree d=2 over gan (w 0.5, strict argmax)", "runs/gan/model.pt", "machado")
    assert "7.7 \u00b1 1.9" in learned and " 1.3 " in learned and "3 (2 distinct)" in learned
    assert "40.0% (30.0% effective)" in learned
    assert row_with(page, "Pong", "DQN", "paper", "-20.0 \u00b1 1.0", " 1.0 ", "\u2014")
    assert "def5678" in page
    # Curves: two DQN seeds (mean of their last evals -13.0, std 2.0), one oracle-tree run; the cut line is ignored.
    assert "Figure 5 (Pong)" in page and "band = its 95% stratified-bootstrap" in page
    dqn = row_with(page, "DQN", "3,000", "-13.0 \u00b1 2.0; IQM -13.0 [-15.0, -11.0]")
    assert "seed 0: -15.0" in dqn and "seed 1: -11.0" in dqn and "1 of 2" in dqn
    assert row_with(page, f"DQN + tree d=1 over {ORACLE}", "12.0 (one seed)")
    assert "1 agent step = 4 emulator frames" in page
    assert "rebuilt from config.json" in page  # runs without provenance.jsonl
    assert "aaa1111 (from agent step 0, 2026-12-17T10:00:00+00:00), bbb2222 (from agent step 2,000" in page
    # What was found but not used is said, with why.
    assert "not an agent run" in page and "not a gantree eval-model metrics.json" in page


def test_page_is_self_contained(results):
    links = Links()
    links.feed(results["html"])
    images = [u for u in links.urls if u.startswith("data:")]
    assert all(u.startswith(("data:", "#")) for u in links.urls), [u[:40] for u in links.urls]
    assert "<script" not in results["html"]
    assert len(images) == 4  # Figure 3, the GIF, the horizon plot and Figure 5
    for uri in images:
        data = base64.b64decode(uri.split(",", 1)[1])
        Image.open(io.BytesIO(data)).verify()  # every embedded image decodes


def test_empty_folder_gives_a_page_of_notes(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    page = build_report([tmp_path / "empty"], tmp_path / "r.html", title="Nothing yet").read_text()
    assert "no results found under" in capsys.readouterr().err  # said on the terminal too, not only in the page
    (tmp_path / "empty" / "metrics.json").write_text("{not json")
    build_report([tmp_path / "empty"], tmp_path / "r3.html")
    said = capsys.readouterr().err
    assert "1 file(s) could not be used" in said and "metrics.json" in said
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(UsageError, match="notes.txt: not a file the report reads"):
        build_report([tmp_path / "notes.txt"], tmp_path / "r4.html")
    assert not (tmp_path / "r4.html").exists()
    assert "<h1>Nothing yet</h1>" in page
    for what in ("prediction metrics", "prediction figures", "agent evaluations", "agent learning curves",
                 "a planning decision"):
        assert f"not available: {what}" in page
    with pytest.raises(UsageError, match="no such file"):
        build_report([tmp_path / "absent"], tmp_path / "r2.html")


def test_odd_and_partial_files_do_not_crash(tmp_path):
    """Files with the right names but missing or odd fields give dashes and notes, never an exception."""
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "metrics.json").write_text(json.dumps(
        {"game": "breakout", "metrics": {"gan": {"1": {"psnr": "x", "psnr_changed": float("nan")}, "best": {}}}}))
    (tmp_path / "a" / "evaluation.json").write_text(json.dumps({"game": "breakout", "score_mean": "high"}))
    tiny_png(tmp_path / "a" / "figure4.png")  # no figure4.json beside it
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"planner": "tree", "depth": 2, "dynamics": "gone/l2_run/model.pt",
                                                 "game": "breakout", "seed": 3}))
    (run / "metrics.jsonl").write_text(json.dumps({"event": "eval", "agent_steps": 10, "score_mean": 2.0}) + "\n"
                                       + json.dumps({"event": "eval", "agent_steps": 20, "score_mean": "?"}) + "\n")
    page = build_report([tmp_path], tmp_path / "r.html").read_text()
    assert row_with(page, "Breakout action", "14.5", "\u2014")
    assert "not available: Breakout PSNR on changed pixels" in page
    assert "not available: the per-action differences of Figure 4 (figure4.json)" in page
    assert row_with(page, "Breakout", "DQN", "\u2014 \u00b1 \u2014")
    assert row_with(page, "DQN + tree d=2 over l2_run", "2.0 (one seed)")


def test_fields_of_another_type_skip_their_file_and_a_cut_without_its_cap_still_renders(tmp_path):
    """A curves.json whose scores are a string and a metrics.json whose models hold a list are listed as files
    not used (the rest of the page is built); an evaluation.json with cut games but no step cap renders."""
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "curves.json").write_text(json.dumps([{"game": "pong", "agent": "DQN", "seed": 0, "folder": "x",
                                                             "finished": True, "evaluations": [
                                                                 {"agent_steps": 10, "score_mean": 1.0, "scores": "abc"}]}]))
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "metrics.json").write_text(json.dumps({"game": "pong", "models": [["gan"]],
                                                             "metrics": {"gan": {"1": {"psnr": 30.0}}}}))
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / "evaluation.json").write_text(json.dumps({"game": "pong", "score_mean": 3.0, "episodes": 2,
                                                                "scores": [2.0, 4.0], "truncated_episodes": 1}))
    for name, fields in (("s", {"scores": "ab"}), ("n", {"episodes": "2", "distinct_games": 1})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "evaluation.json").write_text(json.dumps({"game": "pong", "score_mean": 3.0, "episodes": 2,
                                                                     "scores": [2.0, 4.0], **fields}))
    half = [{"game": "pong", "agent": "DQN", "seed": s, "folder": f"x{s}", "finished": True,
             "evaluations": [{"agent_steps": 10, "score_mean": 1.0, "scores": [1.0] if s == 0 else "abc"}]} for s in (0, 1)]
    (tmp_path / "h").mkdir()
    (tmp_path / "h" / "curves.json").write_text(json.dumps(half))
    found = scan([tmp_path])
    assert sorted(path.parent.name for path, _ in found.skipped) == ["c", "h", "m", "n", "s"]
    assert all("malformed field" in why for _, why in found.skipped)
    assert not found.runs  # a curves.json is used whole or not at all
    page = build_report([tmp_path], tmp_path / "r.html").read_text()
    assert "1 cut at the step cap" in page


def test_figure4_provenance_is_what_figures_json_records(tmp_path):
    """The command, git revision and inputs `gantree figures` wrote into figures.json show beside Figure 4."""
    tiny_png(tmp_path / "figure4.png")
    (tmp_path / "figure4.json").write_text(json.dumps({"mean_abs_difference_to_reference": {"NOOP": 0.0, "FIRE": 2.5},
                                                       "reference_action": "NOOP"}))
    (tmp_path / "figures.json").write_text(json.dumps({"command": "gantree figures --checkpoint g.pt --data d --out f",
                                                       "git_revision": "0a1b2c3", "checkpoint": "g.pt", "seed": 4}))
    page = build_report([tmp_path], tmp_path / "r.html").read_text()
    assert "gantree figures --checkpoint g.pt --data d --out f" in page and "0a1b2c3" in page
    assert "not recorded" not in page.split("Figure 4 in numbers")[1].split("</details>")[0]


def test_draw_plan_pair_is_embedded(tmp_path):
    frames = [np.full((21, 16), 40 * k, np.uint8) for k in range(4)]
    png = draw_plan(frames, [0.1, 0.5, 0.3, 0.2], 1, ["NOOP", "FIRE", "RIGHT", "LEFT"], tmp_path / "plan.png",
                    info={"command": "python plan.py", "git_revision": "fff0000"})
    assert png.exists() and json.loads(png.with_suffix(".json").read_text())["chosen"] == "FIRE"
    page = build_report([tmp_path], tmp_path / "r.html").read_text()
    assert "One decision of the tree search" in page and "fff0000" in page
    assert "chosen" in row_with(page, "FIRE", "0.500")
    with pytest.raises(ValueError, match="one frame and one value per action"):
        draw_plan(frames[:3], [0.1, 0.5, 0.3, 0.2], 1, ["NOOP", "FIRE", "RIGHT", "LEFT"], tmp_path / "p.png")


def test_report_config_parses_and_refuses_to_overwrite(results, tmp_path, capsys):
    out = tmp_path / "r.html"
    cfg = tyro.cli(ReportConfig, args=[str(results["root"] / "results"), str(results["root"] / "runs"),
                                       "--out", str(out)])
    assert len(cfg.inputs) == 2 and cfg.overwrite is False
    assert cfg.run() == 0 and out.exists() and "wrote" in capsys.readouterr().out
    with pytest.raises(UsageError, match="already exists"):
        cfg.run()
    cfg.overwrite = True
    assert cfg.run() == 0


def test_report_records_its_title_and_sources(results, tmp_path):
    """A page says what it was built from (``gantree experiment`` compares it): a title with quotes and ``<``
    survives the attribute; a page of someone else's, or no page, is not a gantree report."""
    from gantree.report.html import report_settings

    sources = [results["root"] / "results", results["root"] / "runs"]
    page = build_report(sources, tmp_path / "r.html", title='Pong "v2" <draft> & more')
    from gantree.report.scan import report_inputs

    assert report_settings(page) == {"title": 'Pong "v2" <draft> & more', "sources": [str(p) for p in sources],
                                     "files": len(report_inputs(sources))}
    old_page = tmp_path / "old.html"
    old_page.write_text(re.sub(r'<meta name="gantree-report" content="[^"]*">\n', "", page.read_text(), count=1))
    assert "gantree-report" not in old_page.read_text()
    assert report_settings(old_page) == {}  # a gantree page from before the record: one to remake
    mine = tmp_path / "mine.html"
    mine.write_text("<html><title>notes</title></html>")
    assert report_settings(mine) is None
    assert report_settings(tmp_path / "absent.html") is None


# --- in a browser ----------------------------------------------------------------------------------------
def chromium(url: str, profile: Path, *flags: str) -> subprocess.CompletedProcess:
    """Headless Chromium on ``url``, logging to stderr; as root it needs --no-sandbox. Nothing goes on the net."""
    command = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0", *flags, url]
    return subprocess.run(command, capture_output=True, text=True, timeout=90)


def console_lines(stderr: str, url: str) -> list[str]:
    """Chromium's log lines for console messages of the page (errors, uncaught exceptions, warnings, logs).

    Chromium logs each console message as ``...:INFO:CONSOLE:<line>] "<text>", source: <url> (<line>)``, one
    level for all of them, so any console line from a page that has no script at all counts as a failure.
    """
    return [line for line in stderr.splitlines() if ":CONSOLE" in line and url in line]


@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium missing (Debian package chromium; "
                    ".ci/run installs it)")
def test_renders_in_chromium_without_console_errors(results, tmp_path):
    # The check must be able to fail: a page with a console error and an uncaught exception is caught by it.
    control = tmp_path / "control.html"
    control.write_text('<!DOCTYPE html><html><head><meta charset="utf-8"><title>c</title></head><body>'
                       '<script>console.error("control-error"); not_defined();</script></body></html>')
    found = console_lines(chromium(control.as_uri(), tmp_path / "p0", "--dump-dom").stderr, control.as_uri())
    assert any("control-error" in line for line in found) and any("Uncaught" in line for line in found), found

    url = results["out"].as_uri()
    loaded = chromium(url, tmp_path / "p1", "--dump-dom")
    assert loaded.returncode == 0, loaded.stderr[-2000:]
    assert console_lines(loaded.stderr, url) == []
    assert "<h1>gantree report: Pong</h1>" in loaded.stdout and 'id="curves"' in loaded.stdout

    screenshot = tmp_path / "report.png"
    shot = chromium(url, tmp_path / "p2", f"--screenshot={screenshot}", "--window-size=1280,2000",
                    "--hide-scrollbars")
    assert shot.returncode == 0 and screenshot.exists(), shot.stderr[-2000:]
    assert console_lines(shot.stderr, url) == []
    image = Image.open(screenshot).convert("RGB")
    assert image.size == (1280, 2000)
    colours = image.getcolors(maxcolors=1 << 20)
    assert colours is not None and len(colours) > 50  # text, tables and plots, not a blank page


def test_table1_shows_one_row_per_paper_row_and_the_legend_says_what_each_model_is(tmp_path):
    """With several eval-model results for Pong's gan, the side-by-side row is the one in a prediction/ folder,
    then the shipped model's (then the result that scored the most models); the legend names each row's kind and where its weights came from."""
    from gantree.report.html import model_description, table1_source
    from gantree.report.scan import Found, Prediction

    def prediction(name, models, checkpoints):
        metrics = {m: {1: {"psnr_paper": 30.0 + k, "sharp_diff_paper": 20.0}} for k, m in enumerate(models)}
        return Prediction(tmp_path / name / "metrics.json", "pong", "test", 10, models, metrics,
                          {"checkpoints": checkpoints})

    main = prediction("main", ["gan", "gan_2000", "mathieu", "copy_last"],
                      {"gan": "runs/pong-gan/model.pt", "gan_2000": "runs/pong-gan/checkpoints/ckpt-00002000.pt",
                       "mathieu": "pretrained/pong/mathieu.pt"})
    shipped = prediction("fast", ["gan", "gan_fast", "copy_last"],
                         {"gan": "pretrained/pong/gan.pt", "gan_fast": "pretrained/pong/gan-fast.pt"})
    found = Found(predictions=[main, shipped])
    assert table1_source(found, "pong", "gan") is shipped and table1_source(found, "pong", "mathieu") is main
    assert table1_source(found, "breakout", "gan") is None
    # each game's main comparison (a folder named prediction, as gantree experiment writes) comes first: the
    # shipped model scored elsewhere may be on other data (the agent's play)
    canonical = prediction("prediction", ["gan", "copy_last"], {"gan": "runs/pong-gan/model.pt"})
    assert table1_source(Found(predictions=[main, shipped, canonical]), "pong", "gan") is canonical
    page = (tmp_path / "r.html")
    from gantree.report.html import build_report

    (tmp_path / "in").mkdir()
    for p in (main, shipped):
        p.path.parent.mkdir(parents=True)
        p.path.write_text(json.dumps({"game": "pong", "split": "test", "windows": 10, "models": p.models,
                                      "metrics": {m: {"1": v[1]} for m, v in p.metrics.items()}, "info": p.info}))
    html = build_report([tmp_path / "main", tmp_path / "fast"], page).read_text()
    assert sum(1 for r in rows(html) if "Pong action" in r) == 1
    assert "the training checkpoint at iteration 2,000 of the run pong-gan" in model_description(
        "gan_2000", "runs/pong-gan/checkpoints/ckpt-00002000.pt")
    assert model_description("gan_fast", "pretrained/pong/gan-fast.pt").endswith("the shipped pong/gan-fast.pt")
    # A row named by the user whose file is model.pt: the kind from its run's config.json, else the run's name.
    run = tmp_path / "runs" / "beam_rider-crop32"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"model": "l2"}))
    assert model_description("crop32", str(run / "model.pt")).startswith("the GAN's generator without the adversarial loss")
    assert model_description("early", str(run / "checkpoints" / "ckpt-00000500.pt")).startswith("the GAN's generator")
    assert model_description("crop32", "runs/beam_rider-gan-crop32/model.pt").startswith("action-conditional")
    shuffled = model_description("crop32 (shuffled actions)", "runs/beam_rider-gan-crop32/model.pt")
    assert shuffled.startswith("action-conditional") and shuffled.endswith("(the action-shuffle test)")
    assert "a dynamics model" not in html


def test_shuffled_action_rows_sort_beside_their_model():
    """eval-model --action-shuffle's rows follow the model they shuffle, in the legend and the tables."""
    from gantree.report.scan import model_key

    names = ["crop32 (shuffled actions)", "copy_last", "gan (shuffled actions)", "crop32", "mathieu", "gan"]
    assert sorted(names, key=model_key) == ["gan", "gan (shuffled actions)", "mathieu", "copy_last", "crop32",
                                            "crop32 (shuffled actions)"]


def test_a_consensus_row_names_its_members():
    """An evaluation of the consensus planner is labelled by its members, not by the first member's rule."""
    from gantree.report.scan import Evaluation

    data = {"planner": "consensus", "model": "gan", "depth": 1, "search_label": "consensus of 2 trees d=1", "tie_tolerance": 0.0,
            "planner_options": {"members": [{"model": "gan", "blend": 0.7, "tie_tolerance": 0.0},
                                            {"model": "l2", "blend": 0.8, "tie_tolerance": 0.005}]}}
    assert Evaluation(Path("e"), data).label == ("DQN + consensus of 2 trees d=1 over gan, l2 "
                                                 "(gan w 0.7, strict argmax; l2 w 0.8, ties within 0.005)")
    tree = {"planner": "tree", "model": "gan", "depth": 1, "search_label": "tree d=1", "tie_tolerance": 0.0}
    assert Evaluation(Path("e"), tree).label == "DQN + tree d=1 over gan (strict argmax)"
    blended = {**tree, "blend": 0.5, "tie_tolerance": 0.02}  # two rules over one model: two labels
    assert Evaluation(Path("e"), blended).label == "DQN + tree d=1 over gan (w 0.5, ties within 0.02)"


def test_evaluations_of_every_schema_name_planner_and_model():
    """evaluation.json names the planner and its model under "planner" and "model"; files written before
    (the model's name under "planner", the planner under "search", or no planner at all: the tree) read the same."""
    from gantree.report.scan import Evaluation
    from gantree.results import planner_and_model

    rows = [({"planner": "mcts", "model": "gan", "depth": 2}, ("mcts", "gan")),
            ({"planner": "gan", "search": "mcts", "depth": 2}, ("mcts", "gan")),
            ({"planner": "gan", "depth": 2}, ("tree", "gan")),
            ({"planner": "none", "model": "none", "depth": 0}, ("none", "none")),
            ({"planner": "none", "search": "none", "depth": 0}, ("none", "none")),
            ({"planner": "none", "depth": 0}, ("none", "none"))]
    for data, expected in rows:
        evaluation = Evaluation(Path("e"), data)
        assert (evaluation.planner, evaluation.model) == expected, data
    assert Evaluation(Path("e"), rows[3][0]).label == Evaluation(Path("e"), rows[5][0]).label == "DQN"
    old = {"planner": "gan", "search": "tree", "scores": [1.0]}  # a pooled older file is written in today's names
    assert planner_and_model(old) == ("tree", "gan")


def test_figure5s_curves_json_stands_for_runs_no_longer_kept(tmp_path):
    """scripts/figure5.py's curves.json alone gives the same Figure 5 table as its run folders; given beside
    them, each run is shown once (from its folder)."""
    runs = tmp_path / "runs"
    write_agent_run(runs / "dqn0", 0, [-21.0, -18.0, -15.0])
    write_agent_run(runs / "dqn1", 1, [-20.0, -16.0, -11.0], finished=False)
    out = tmp_path / "figure5"
    script = Path(__file__).resolve().parents[1] / "scripts" / "figure5.py"
    done = subprocess.run([sys.executable, str(script), str(runs / "dqn0"), str(runs / "dqn1"), "--out", str(out)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]

    def figure5_rows(inputs):
        page = build_report(inputs, tmp_path / f"r{len(list(tmp_path.glob('r*.html')))}.html").read_text()
        section = page[page.index('id="curves"'):page.index('id="plan"')]
        return [r for r in rows(section) if "seed 0:" in r], section

    from_runs, _ = figure5_rows([runs])
    from_record, section = figure5_rows([out])
    assert from_record == from_runs and len(from_runs) == 1
    assert "-13.0 \u00b1 2.0; IQM -13.0 [-15.0, -11.0]" in from_record[0] and "1 of 2" in from_record[0]
    assert "1 agent step = 4 emulator frames" in section and "figure5.py kept this run" in section
    both, section = figure5_rows([runs, out])
    assert both == from_runs and "figure5.py kept this run" not in section


def test_figure5s_final_scores_compare_the_seeds_at_one_agent_step(tmp_path):
    """A seed still training holds the agent's final-score row at the last step every seed has reached."""
    runs = tmp_path / "runs"
    write_agent_run(runs / "dqn0", 0, [-21.0, -18.0, -15.0])
    write_agent_run(runs / "dqn1", 1, [-20.0, -16.0], finished=False)
    page = build_report([runs], tmp_path / "r.html").read_text()
    row = row_with(page[page.index('id="curves"'):page.index('id="plan"')], "DQN", "seed 0:")
    assert " 2  2,000 " in row and "-17.0 \u00b1 1.0" in row and "seed 0: -18.0" in row and "3,000" not in row


def test_figure5_keeps_a_recorded_run_beside_other_runs_and_never_pools_protocols(tmp_path):
    """A curves.json record gives way only to its own run folder, not to another run with the same agent
    and seed; a sticky-action run is another agent than a paper one; a seed given twice is said."""
    from gantree.report.scan import label_key, scan

    kept = tmp_path / "kept"
    write_agent_run(kept / "dqn0", 0, [-21.0, -18.0, -15.0])
    script = Path(__file__).resolve().parents[1] / "scripts" / "figure5.py"
    done = subprocess.run([sys.executable, str(script), str(kept / "dqn0"), "--out", str(tmp_path / "figure5")],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    import shutil

    shutil.rmtree(kept)  # only its record is left
    mine = tmp_path / "mine"
    write_agent_run(mine / "dqn0", 0, [-21.0, -21.0])  # another run of the same agent and seed
    write_agent_run(mine / "sticky0", 1, [-20.0, -19.0], protocol="machado")
    runs = scan([tmp_path / "figure5", mine]).runs
    assert sorted((r.label, r.config.get("seed"), len(r.evals)) for r in runs) == [
        ("DQN", 0, 2), ("DQN", 0, 3), ("DQN, machado protocol", 1, 2)]
    page = build_report([tmp_path / "figure5", mine], tmp_path / "r.html").read_text()
    section = page[page.index('id="curves"'):page.index('id="plan"')]
    assert "2 (seed 0 repeated: other runs of one seed)" in row_with(section, "DQN", "seed 0:")
    assert row_with(section, "DQN, machado protocol", "seed 1: -19.0")
    # figure5.py --keep-runs: each record and its kept copy are one run.
    kept_out = tmp_path / "kept-out"
    write_agent_run(tmp_path / "k" / "dqn0", 0, [-21.0, -18.0])
    write_agent_run(tmp_path / "k" / "dqn1", 1, [-20.0, -17.0])
    done = subprocess.run([sys.executable, str(script), str(tmp_path / "k" / "dqn0"), str(tmp_path / "k" / "dqn1"),
                           "--out", str(kept_out), "--keep-runs"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    assert sorted(r.config.get("seed") for r in scan([kept_out]).runs) == [0, 1]
    labels = ["DQN + tree d=1 over oracle (real emulator, upper bound) (ties within 0.02)",
              "DQN + tree d=1 over copy (ties within 0.02)", "DQN + tree d=2 over gan (w 0.5, strict argmax)",
              "DQN, machado protocol", "DQN"]
    assert sorted(labels, key=label_key) == [labels[4], labels[3], labels[2], labels[1], labels[0]]


def test_planner_benchmarks_are_found_by_content_and_tabled_as_their_markdown(tmp_path):
    """A benchmark.json of eval-planner, under any name, is a table of the report with the cells of its
    benchmark.md; other JSON files are left alone."""
    from gantree.benchmark_table import benchmark_cells, markdown_table

    source = Path(__file__).resolve().parents[1] / "results" / "ms_pacman" / "planner-benchmark" / "benchmark.json"
    data = json.loads(source.read_text())
    (tmp_path / "bench").mkdir()
    (tmp_path / "bench" / "d2-gan.json").write_text(json.dumps(data))
    (tmp_path / "bench" / "other.json").write_text(json.dumps({"rows": [1, 2]}))
    page = build_report([tmp_path / "bench"], tmp_path / "r.html").read_text()
    section = page[page.index('id="benchmark"'):]
    assert "Ms.Pacman" in section and "d2-gan.json" in section and "other.json" not in page
    cells = benchmark_cells(data)
    assert len(cells) == 8 and all(f"| {' | '.join(row)} |" in markdown_table(data) for row in cells)
    fitted = next(row for row in cells if row[0] == "gan" and row[2].startswith("fitted"))
    assert row_with(section, *fitted)
    assert fitted[2] == "fitted: w 0.5, tau 0" and fitted[4].endswith("(0.92x)")
    empty = build_report([tmp_path / "bench" / "other.json"], tmp_path / "r2.html").read_text()
    assert "not available: planner benchmarks (benchmark.json)" in empty


def test_figure5s_aggregate_compares_the_seeds_at_one_agent_step():
    """The curves.md aggregate's last-evaluation column averages the seeds at the last agent step every seed
    reached (as the plot and the report do), not a running seed's later evaluation with a finished one's; the
    committed curves.md files are the script's aggregate of their curves.json."""
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("figure5", root / "scripts" / "figure5.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)

    def record(seed, scores):
        return {"game": "pong", "agent": "DQN", "seed": seed, "evaluations": [
            {"agent_steps": 1000 * (k + 1), "score_mean": score} for k, score in enumerate(scores)]}

    row = script.aggregate_table([record(0, [-21.0, -18.0, -15.0]), record(1, [-20.0, -16.0])])[2]
    assert "| -17.0 at 2,000 agent steps (-18.0, -16.0) |" in row  # not (-15.0 + -16.0) / 2
    alike = script.aggregate_table([record(0, [-21.0, -18.0]), record(1, [-20.0, -16.0])])[2]
    assert "| -17.0 (-18.0, -16.0) |" in alike
    committed = sorted(root.glob("results/**/curves.md"))
    assert committed
    for md in committed:
        lines = script.aggregate_table(json.loads((md.parent / "curves.json").read_text()))
        assert all(line in md.read_text().splitlines() for line in lines), md


def test_the_report_modules_import_no_torch():
    """A report is built from JSON, JSONL and images alone: its modules (and the IQM interval they draw) load
    no torch."""
    code = ("import sys\nimport gantree.report.html, gantree.report.plots, gantree.report.scan\n"
            "print('torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"
