"""Fault injection: second writers, kill -9, full and read-only disks, hostile files, dead parents.

Every test runs the real code on real ALE frames. The kill -9 tests (several seeded kill points per
command, then --resume, compared with the uninterrupted run) are marked slow; the rest run by default.
The full-disk tests mount a small tmpfs, which needs root: elsewhere they are skipped with the reason.
"""

import contextlib
import json
import os
import pickle
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from gantree.cli import main
from gantree.data.collect import CollectOptions, RandomPolicy, collect
from gantree.data.episodes import open_dataset
from gantree.envs import env_settings
from gantree.errors import DatasetError
from gantree.files import WriteError
from gantree.locks import LOCK_FILE, LockedError, output_lock, writer_lock
from gantree.training.checkpoint import CheckpointError, checkpoint_game, load_checkpoint

from .conftest import episode_bytes

ROOT = Path(__file__).resolve().parents[1]
PONG_DQN = ROOT / "pretrained" / "pong" / "dqn.pt"
PONG_GAN = ROOT / "pretrained" / "pong" / "gan.pt"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def run_cli(capsys, *args) -> tuple[int, str]:
    """``gantree ARGS`` in this process: (exit code, stderr)."""
    capsys.readouterr()
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


def assert_one_line(code: int, err: str, expected_code: int, *needles: str) -> None:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert code == expected_code, err
    assert len(lines) == 1 and lines[0].startswith("gantree: error: "), err
    for needle in needles:
        assert needle in err, err


@contextlib.contextmanager
def lock_held_elsewhere(folder: Path):
    """A separate process holding ``folder``'s writer lock (as a running collect would)."""
    code = ("import sys, time\nfrom gantree.locks import writer_lock\n"
            "with writer_lock(sys.argv[1], 'collect'):\n    print('held', flush=True)\n    time.sleep(120)\n")
    holder = subprocess.Popen([sys.executable, "-c", code, str(folder)], stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        assert holder.stdout.readline().strip() == "held"
        yield holder
    finally:
        holder.kill()
        holder.wait()


# --- two writers ------------------------------------------------------------------------------------


def test_a_second_writer_is_refused_naming_the_holder(tmp_path, breakout_dataset, capsys):
    run = tmp_path / "run"
    with lock_held_elsewhere(run) as holder:
        pid = f"PID {holder.pid}"
        with pytest.raises(LockedError, match=pid):
            settings = env_settings("breakout")
            collect(settings, run, 100, RandomPolicy(settings.num_actions), CollectOptions(progress=False))
        for args in (["train-model", "--data", breakout_dataset, "--out", run, "--preset", "tiny"],
                     ["train-agent", "--out", run, "--agent-steps", "100"],
                     ["train-reward", "--dynamics", PONG_GAN, "--data", breakout_dataset, "--out", run],
                     ["evaluate", "--agent", PONG_DQN, "--out", run, "--episodes", "1"],
                     # a run before its first checkpoint: the lock is named, not "no checkpoint yet"
                     ["train-model", "--data", breakout_dataset, "--out", run, "--preset", "tiny", "--resume"]):
            assert_one_line(*run_cli(capsys, *args), 1, pid, "being written by another gantree process")
        assert sorted(p.name for p in run.iterdir()) == [LOCK_FILE]  # nothing else was written
        # Readers never take the lock: a dataset being written can be read.
        with writer_lock(tmp_path / "other", "test"):
            pass
    # The holder is gone (killed): its lock went with it, whatever the file still says; a refused writer leaves
    # the file as it was.
    note = (run / LOCK_FILE).read_text()
    assert_one_line(*run_cli(capsys, "train-model", "--data", breakout_dataset, "--out", run, "--preset", "tiny",
                             "--resume"), 2, "holds no run to resume")
    assert (run / LOCK_FILE).read_text() == note
    with writer_lock(run, "test") as path:
        assert path.read_text().startswith(f"{os.getpid()} ")


def test_a_second_dream_of_one_video_is_refused_and_other_videos_are_not(tmp_path, capsys):
    """`gantree dream` writes a video and its .json: it locks that pair (by the .json, which a .mp4 and a .gif of one
    stem share), not the folder, names the video when it refuses, and leaves no lock behind."""
    video = tmp_path / "dream.mp4"
    code = ("import sys, time\nfrom gantree.locks import file_lock\n"
            "with file_lock(sys.argv[1], 'dream'):\n    print('held', flush=True)\n    time.sleep(120)\n")
    holder = subprocess.Popen([sys.executable, "-c", code, str(video.with_suffix(".json"))], stdout=subprocess.PIPE,
                              text=True, env=ENV)
    dream = ["dream", "--dynamics", "copy", "--game", "pong", "--agent-steps", "2"]
    try:
        assert holder.stdout.readline().strip() == "held"
        for refused in (video, video.with_suffix(".gif")):
            assert_one_line(*run_cli(capsys, *dream, "--out", refused), 1, f"{refused} is being written",
                            f"PID {holder.pid}")
        assert not video.exists() and not video.with_suffix(".json").exists()
        code, _ = run_cli(capsys, *dream, "--out", tmp_path / "other.mp4")  # the same folder, another video
        assert code == 0 and (tmp_path / "other.json").exists()
    finally:
        holder.kill()
        holder.wait()
    code, _ = run_cli(capsys, *dream, "--out", video)
    assert code == 0 and sorted(p.name for p in tmp_path.iterdir()) == ["dream.json", "dream.mp4", "other.json",
                                                                        "other.mp4"]


def test_a_dream_that_fails_part_way_leaves_the_earlier_video_and_its_numbers(tmp_path, capsys, monkeypatch):
    import gantree.video as video_module

    video = tmp_path / "dream.mp4"
    dream = ["dream", "--dynamics", "copy", "--game", "pong", "--agent-steps", "4", "--out", video]
    assert run_cli(capsys, *dream)[0] == 0
    before = {name: (tmp_path / name).read_bytes() for name in ("dream.mp4", "dream.json")}
    real_append = video_module.VideoWriter.append

    def append_then_fill_the_disk(writer, frame):
        if writer.frames == 3:
            raise WriteError("cannot write dream.mp4: No space left on device")
        real_append(writer, frame)

    monkeypatch.setattr(video_module.VideoWriter, "append", append_then_fill_the_disk)
    assert_one_line(*run_cli(capsys, *dream, "--overwrite"), 1, "No space left on device")
    assert {p.name for p in tmp_path.iterdir()} == set(before)  # no staged video, no lock file
    assert all((tmp_path / name).read_bytes() == data for name, data in before.items())


def test_a_failed_writer_removes_every_folder_it_made(tmp_path):
    with pytest.raises(RuntimeError):
        with writer_lock(tmp_path / "a" / "b" / "c", "test"):
            raise RuntimeError("refused")
    assert list(tmp_path.iterdir()) == []


def test_a_lock_file_removed_before_it_was_locked_is_locked_anew(tmp_path, monkeypatch):
    """A writer that opened the lock file just as a failed holder removed it locks the file by that name,
    so a third writer is refused instead of writing beside it."""
    import gantree.locks as locks

    run = tmp_path / "run"
    run.mkdir()
    (run / LOCK_FILE).write_text("")
    real_flock, calls = locks.fcntl.flock, []

    def flock_after_removal(descriptor, operation):
        if not calls:  # the holder's failed block unlinks the file between our open and our lock
            (run / LOCK_FILE).unlink()
        calls.append(operation)
        return real_flock(descriptor, operation)

    monkeypatch.setattr(locks.fcntl, "flock", flock_after_removal)
    with writer_lock(run, "test") as path:
        assert path.exists() and len(calls) == 2
        with pytest.raises(LockedError):
            with writer_lock(run, "other"):
                pass


def test_overwrite_removes_the_provenance_and_the_outputs_a_run_will_not_write_again(tmp_path):
    """`plan --overwrite` without --video: the earlier plan.mp4 goes with plan.json, never left beside a new
    plan it did not show; without --overwrite nothing is touched."""
    for name in ("plan.mp4", "plan.png", "plan.json"):
        (tmp_path / name).write_text("old")
    outputs = ("plan.mp4", "plan.png", "plan.json")
    with pytest.raises(ValueError, match="already holds plan.mp4, plan.png, plan.json"):
        with output_lock(tmp_path, "plan", outputs, overwrite=False, stale=("plan.mp4",)):
            pass
    assert all((tmp_path / name).exists() for name in outputs)
    with output_lock(tmp_path, "plan", outputs, overwrite=True, stale=("plan.mp4",)):
        assert sorted(p.name for p in tmp_path.iterdir() if p.name != LOCK_FILE) == ["plan.png"]


def test_readers_do_not_need_the_lock(tmp_path, breakout_dataset, capsys):
    with lock_held_elsewhere(breakout_dataset):
        assert len(open_dataset(breakout_dataset)) > 0
        code, _ = run_cli(capsys, "info", breakout_dataset)
        assert code == 0


def test_a_refused_writer_leaves_no_lock_file(tmp_path, capsys):
    """A command refused by its checks (here: a folder of the user's) creates nothing in it."""
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    code, err = run_cli(capsys, "train-agent", "--out", folder, "--agent-steps", "100")
    assert_one_line(code, err, 2, "holds no gantree run (it holds notes.txt)")
    assert "already holds a run" not in err
    code, err = run_cli(capsys, "collect", "--out", folder, "--steps", "100")
    assert_one_line(code, err, 2, "not a gantree dataset")
    assert sorted(p.name for p in folder.iterdir()) == ["notes.txt"]
    code, err = run_cli(capsys, "train-agent", "--out", tmp_path / "new", "--agent-steps", "0")
    assert code == 2 and not (tmp_path / "new").exists()


# --- unwritable, full and read-only disks ------------------------------------------------------------


@pytest.mark.parametrize("command", [["collect", "--steps", "100"], ["train-agent", "--agent-steps", "100"],
                                     ["evaluate", "--agent", PONG_DQN, "--episodes", "1"]])
def test_an_unwritable_out_is_one_line(capsys, command):
    code, err = run_cli(capsys, *command, "--out", "/proc/gantree-test/x")
    assert_one_line(code, err, 1, "cannot make the folder /proc/gantree-test")


@contextlib.contextmanager
def small_filesystem(path: Path, size: str):
    """A tmpfs of ``size`` at ``path`` (needs root, or a user namespace's; skips the test otherwise)."""
    path.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                            capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs to fill ({result.stderr.strip() or 'mount failed'}); "
                    f"the full-disk tests need root")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(folder: Path, leave: int) -> Path:
    """Fill ``folder``'s filesystem up to ``leave`` free bytes with one file."""
    stats = os.statvfs(folder)
    free = stats.f_bavail * stats.f_frsize
    filler = folder / "filler"
    filler.write_bytes(b"\0" * max(0, free - leave))
    return filler


def hidden_leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".*.tmp-*")]


def test_collect_on_a_full_disk_then_resume(tmp_path, breakout_dataset, capsys):
    """A full disk mid-collection: one line naming the file, no partial file, earlier episodes intact;
    once space is freed --resume gives exactly the dataset of an uninterrupted collection."""
    reference = episode_bytes(breakout_dataset)
    sizes = sorted(len(data) for data in reference.values())
    with small_filesystem(tmp_path / "disk", "1m") as disk:
        filler = fill(disk, leave=3 * 4096 + sum(sizes[:3]))  # room for meta.json, a lock and ~3 episodes
        out = disk / "data"
        args = ["collect", "--game", "breakout", "--steps", 2500, "--envs", 1, "--no-progress", "--out", out]
        code, err = run_cli(capsys, *args)
        assert_one_line(code, err, 1, "No space left on device", str(out / "episodes"))
        written = episode_bytes(out)
        assert 0 < len(written) < len(reference)
        assert all(reference[name] == data for name, data in written.items())
        assert not hidden_leftovers(out)
        filler.unlink()
        code, err = run_cli(capsys, *args, "--resume")
        assert code == 0, err
        assert episode_bytes(out) == reference


def tiny_model_args(data, out, iterations=20):
    return ["train-model", "--data", data, "--out", out, "--preset", "tiny", "--iterations", iterations,
            "--eval-every", 10, "--eval-windows", 64, "--no-progress"]


def model_weights(path):
    return load_checkpoint(path, kind="dynamics")["generator"]


def metrics(path: Path, drop=("seconds",)) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k not in drop} for line in path.read_text().splitlines()]


@pytest.mark.slow
def test_train_model_on_a_full_disk_then_resume(tmp_path, breakout_dataset, capsys):
    """The second checkpoint does not fit: one line, no partial file, the first checkpoint intact; freed,
    --resume ends with the uninterrupted run's model and metrics."""
    straight = tmp_path / "straight"
    assert run_cli(capsys, *tiny_model_args(breakout_dataset, straight))[0] == 0
    checkpoint_bytes = (straight / "checkpoints" / "ckpt-00000010.pt").stat().st_size
    with small_filesystem(tmp_path / "disk", "64m") as disk:
        filler = fill(disk, leave=checkpoint_bytes + checkpoint_bytes // 2 + 16 * 4096)
        out = disk / "run"
        code, err = run_cli(capsys, *tiny_model_args(breakout_dataset, out))
        assert_one_line(code, err, 1, "No space left on device", str(out / "checkpoints"))
        assert [p.name for p in (out / "checkpoints").iterdir()] == ["ckpt-00000010.pt"]
        assert not hidden_leftovers(out)
        load_checkpoint(out / "checkpoints" / "ckpt-00000010.pt", kind="dynamics")  # whole
        filler.unlink()
        code, err = run_cli(capsys, *tiny_model_args(breakout_dataset, out), "--resume")
        assert code == 0, err
        a, b = model_weights(straight / "model.pt"), model_weights(out / "model.pt")
        assert all(torch.equal(a[k], b[k]) for k in a)
        assert metrics(out / "metrics.jsonl") == metrics(straight / "metrics.jsonl")


def test_a_read_only_dataset_is_one_line(tmp_path, breakout_dataset, capsys):
    with small_filesystem(tmp_path / "disk", "4m") as disk:
        subprocess.run(["cp", "-r", str(breakout_dataset), str(disk / "data")], check=True)
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        code, err = run_cli(capsys, "collect", "--game", "breakout", "--steps", 5000, "--resume", "--no-progress",
                            "--out", disk / "data")
        assert_one_line(code, err, 1, "Read-only file system")
        assert run_cli(capsys, "info", disk / "data")[0] == 0  # still readable


# --- hostile and broken files ----------------------------------------------------------------------


class Payload:
    """Unpickling this runs code: it creates the marker file."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def hostile_checkpoints(folder: Path, marker: Path) -> dict[str, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    files = {}
    files["pickle"] = folder / "pickle.pt"
    with open(files["pickle"], "wb") as handle:
        pickle.dump({"format": 1, "kind": "agent", "x": Payload(marker)}, handle)
    files["torch-zip"] = folder / "torch-zip.pt"
    torch.save({"format": 1, "kind": "agent", "x": Payload(marker)}, files["torch-zip"])
    files["empty"] = folder / "empty.pt"
    files["empty"].write_bytes(b"")
    files["truncated"] = folder / "truncated.pt"
    files["truncated"].write_bytes(PONG_DQN.read_bytes()[:5000])
    files["text"] = folder / "text.pt"
    files["text"].write_text("not a checkpoint\n")
    files["tensor"] = folder / "tensor.pt"
    torch.save(torch.zeros(3), files["tensor"])
    files["incomplete"] = folder / "incomplete.pt"
    torch.save({"format": 1, "kind": "agent", "weights": {}}, files["incomplete"])
    return files


def test_hostile_and_broken_checkpoints_through_every_loader(tmp_path, breakout_dataset, capsys):
    """Each loader refuses each file in one line (exit 1), and no payload ever runs."""
    from gantree.agents import load_agent
    from gantree.models.learned import load_dynamics

    marker = tmp_path / "payload-ran"
    files = hostile_checkpoints(tmp_path / "files", marker)
    for name, path in files.items():
        for loader in (load_checkpoint, load_dynamics, load_agent):
            with pytest.raises(CheckpointError, match=str(path)):
                loader(path)
        commands = [
            ["eval-model", "--checkpoint", path, "--data", breakout_dataset, "--out", tmp_path / f"m-{name}"],
            ["evaluate", "--agent", path, "--out", tmp_path / f"e-{name}", "--episodes", "1"],
            ["train-agent", "--out", tmp_path / f"a-{name}", "--agent-steps", "100", "--init-agent", path],
            ["train-model", "--data", breakout_dataset, "--out", tmp_path / f"g-{name}", "--preset", "tiny",
             "--init-from", path],
            ["train-reward", "--dynamics", path, "--data", breakout_dataset, "--out", tmp_path / f"r-{name}"],
            ["collect", "--policy", "agent", "--agent", path, "--out", tmp_path / f"c-{name}", "--steps", "100"],
        ]
        for command in commands:
            code, err = run_cli(capsys, *command)
            assert_one_line(code, err, 1, str(path))
    # A resumed run whose checkpoint was replaced by a hostile file.
    run = tmp_path / "resumed"
    assert run_cli(capsys, *tiny_model_args(breakout_dataset, run, iterations=10))[0] == 0
    (run / "checkpoints" / "ckpt-00000010.pt").write_bytes(files["torch-zip"].read_bytes())
    code, err = run_cli(capsys, *tiny_model_args(breakout_dataset, run, iterations=20), "--resume")
    assert_one_line(code, err, 1, "ckpt-00000010.pt")
    assert not marker.exists()


def test_episode_files_with_wrong_dtypes_are_named(tmp_path, breakout_dataset, capsys):
    import shutil

    marker = tmp_path / "payload-ran"
    cases = {
        "float actions": lambda arrays: {**arrays, "actions": arrays["actions"].astype(np.float32)},
        "text rewards": lambda arrays: {**arrays, "rewards": arrays["rewards"].astype(str)},
        "scalar actions": lambda arrays: {**arrays, "actions": np.int64(1)},
        "negative actions": lambda arrays: {**arrays, "actions": -arrays["actions"] - 1},
        "object array": lambda arrays: {**arrays, "actions": np.array([Payload(marker)], dtype=object)},
    }
    for name, change in cases.items():
        data = tmp_path / name.replace(" ", "-")
        shutil.copytree(breakout_dataset, data)
        target = data / "episodes" / "000001.npz"
        with np.load(target) as arrays:
            np.savez_compressed(target, **change(dict(arrays)))
        with pytest.raises(DatasetError, match="000001.npz"):
            open_dataset(data)
        assert_one_line(*run_cli(capsys, "info", data), 1, "000001.npz")
    assert not marker.exists()


def test_corrupt_npz_members_are_named(tmp_path, breakout_dataset):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(breakout_dataset, data)
    target = data / "episodes" / "000002.npz"
    with zipfile.ZipFile(target, "w") as archive:  # a zip holding no arrays at all
        archive.writestr("readme.txt", "hello")
    with pytest.raises(DatasetError, match="000002.npz"):
        open_dataset(data)


# --- processes that outlive their parent ------------------------------------------------------------


def children_of(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError):
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                if int(fields[1]) == pid:
                    found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc (Linux)")
def test_collect_workers_die_with_a_killed_parent(tmp_path):
    """SIGKILL a collect with 2 spawn workers mid-episode: no process of it survives."""
    out = tmp_path / "data"
    command = [sys.executable, "-m", "gantree.cli", "collect", "--game", "breakout", "--steps", "100000", "--envs", "2",
               "--no-progress", "--out", str(out)]
    parent = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    try:
        deadline = time.monotonic() + 120
        while not list((out / "episodes").glob("*.npz")) and time.monotonic() < deadline:
            time.sleep(0.2)  # the workers are past their start-up once the first episode is written
        assert parent.poll() is None, "collect ended early"
        children = children_of(parent.pid)
        assert len(children) >= 2  # the workers (and the resource tracker)
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    survivors = [pid for pid in children if alive(pid)]
    for pid in survivors:  # a failing run must not leave them playing (as they did, for minutes)
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    assert not survivors, "workers outlived their SIGKILLed parent"


# --- kill -9 at seeded random points, then resume ----------------------------------------------------


def kill_when(command: list, ready, rng: np.random.Generator, timeout: float = 300.0) -> bool:
    """Start ``command``; once ``ready()`` holds, wait a random 0..1 s and SIGKILL it. Returns False
    when it finished before it could be killed."""
    process = subprocess.Popen([sys.executable, "-m", "gantree.cli", *map(str, command)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    deadline = time.monotonic() + timeout
    while not ready() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(float(rng.uniform(0, 1)))
    finished = process.poll() is not None
    process.kill()
    process.wait()
    return not finished


def run_killed(command: list, ready, points: int, seed: int, resume_flag="--resume") -> None:
    """Kill ``command`` at ``points`` seeded points (each after ``ready(k)``), resuming each time, then run
    it to its end. At least the first kill must land before the command ends."""
    rng = np.random.default_rng(seed)
    for k in range(points):
        killed = kill_when(command + ([resume_flag] if k else []), lambda k=k: ready(k, rng), rng)
        assert killed or k > 0, "the command ended before the first kill: nothing was tested"
        if not killed:
            return
    result = subprocess.run([sys.executable, "-m", "gantree.cli", *map(str, command), resume_flag],
                            capture_output=True, text=True, env=ENV)
    assert result.returncode == 0, result.stderr


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_collect_killed_at_random_points_resumes_exactly(tmp_path, breakout_dataset, seed):
    out = tmp_path / "data"
    command = ["collect", "--game", "breakout", "--steps", 2500, "--envs", 2, "--no-progress", "--out", out]

    def ready(k, rng):  # a few more episodes each time
        return len(list((out / "episodes").glob("*.npz"))) >= 1 + 3 * k + int(rng.integers(0, 2))

    run_killed(command, ready, points=3, seed=seed)
    assert episode_bytes(out) == episode_bytes(breakout_dataset)
    assert not hidden_leftovers(out)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_train_model_killed_at_random_points_resumes_exactly(tmp_path, breakout_dataset, capsys, seed):
    straight = tmp_path / "straight"
    assert run_cli(capsys, *tiny_model_args(breakout_dataset, straight, iterations=60))[0] == 0
    out = tmp_path / "killed"
    command = tiny_model_args(breakout_dataset, out, iterations=60)

    def ready(k, rng):  # past the k-th checkpoint (every 10 iterations), or a little more
        return len(list((out / "checkpoints").glob("ckpt-*.pt"))) >= min(3, k + 1)

    run_killed(command, ready, points=3, seed=seed)
    a, b = model_weights(straight / "model.pt"), model_weights(out / "model.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert metrics(out / "metrics.jsonl") == metrics(straight / "metrics.jsonl")


def agent_args(out):
    return ["train-agent", "--out", out, "--game", "breakout", "--seed", 1, "--agent-steps", 400,
            "--learning-starts-agent-steps", 100, "--target-update-every-agent-steps", 50,
            "--eval-every-agent-steps", 100, "--eval-episodes", 0, "--buffer-agent-steps", 2000, "--noop-max", 0,
            "--save-replay", "--epsilon-start", 0.3, "--epsilon-end", 0.3, "--no-progress", "--no-tensorboard",
            "--log-every-agent-steps", 50]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_train_agent_killed_at_random_points_resumes_exactly(tmp_path, capsys, seed):
    straight = tmp_path / "straight"
    assert run_cli(capsys, *agent_args(straight))[0] == 0
    out = tmp_path / "killed"

    def ready(k, rng):
        return len(list((out / "checkpoints").glob("ckpt-*.pt"))) >= 1 + min(k, 1)

    run_killed(agent_args(out), ready, points=3, seed=seed)
    a = load_checkpoint(straight / "model.pt", kind="agent")["weights"]
    b = load_checkpoint(out / "model.pt", kind="agent")["weights"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    drop = ("seconds", "agent_steps_per_second")
    assert metrics(out / "metrics.jsonl", drop) == metrics(straight / "metrics.jsonl", drop)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_evaluate_killed_at_random_points_resumes_exactly(tmp_path, capsys, seed):
    def args(out):
        return ["evaluate", "--agent", PONG_DQN, "--out", out, "--episodes", 4, "--max-episode-steps", 300, "--noop-max", 30]

    assert run_cli(capsys, *args(tmp_path / "straight"))[0] == 0
    out = tmp_path / "killed"

    def ready(k, rng):  # the settings line, then at least one more game each time
        log = out / "episodes.jsonl"
        return log.exists() and len(log.read_text().splitlines()) >= 2 + k

    run_killed(args(out), ready, points=2, seed=seed)

    def scores(folder):
        return json.loads((folder / "evaluation.json").read_text())["scores"]

    assert scores(out) == scores(tmp_path / "straight")


@pytest.mark.slow
def test_train_agent_on_a_full_disk_then_resume(tmp_path, capsys):
    straight = tmp_path / "straight"
    assert run_cli(capsys, *agent_args(straight))[0] == 0
    checkpoint_bytes = max(p.stat().st_size for p in (straight / "checkpoints").glob("*.pt"))
    with small_filesystem(tmp_path / "disk", "256m") as disk:
        filler = fill(disk, leave=checkpoint_bytes + checkpoint_bytes // 2)
        out = disk / "run"
        code, err = run_cli(capsys, *agent_args(out))
        assert_one_line(code, err, 1, "No space left on device")
        assert not hidden_leftovers(out)
        filler.unlink()
        assert run_cli(capsys, *agent_args(out), "--resume")[0] == 0
        a = load_checkpoint(straight / "model.pt", kind="agent")["weights"]
        b = load_checkpoint(out / "model.pt", kind="agent")["weights"]
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_write_errors_name_the_file_and_keep_the_old_one(tmp_path):
    """The atomic writer on a read-only file system: the old file stays and no temporary is left."""
    from gantree.files import atomic_write_text

    with small_filesystem(tmp_path / "disk", "1m") as disk:
        target = disk / "summary.json"
        atomic_write_text(target, "old\n")
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        with pytest.raises(WriteError, match="summary.json: Read-only file system"):
            atomic_write_text(target, "new\n")
        assert target.read_text() == "old\n"


def test_atomic_write_syncs_the_file_then_its_folder(tmp_path, monkeypatch):
    """The rename is made durable too: fsync on the written file, then on the folder that holds it."""
    import os
    import stat

    from gantree import files

    synced = []
    real_fsync = os.fsync

    def recording_fsync(descriptor):
        synced.append(stat.S_ISDIR(os.fstat(descriptor).st_mode))
        real_fsync(descriptor)

    monkeypatch.setattr(files.os, "fsync", recording_fsync)
    files.atomic_write_text(tmp_path / "sub" / "summary.json", "{}\n")
    assert synced == [False, True] and (tmp_path / "sub" / "summary.json").read_text() == "{}\n"


def test_the_recorded_game_of_a_checkpoint_is_read_from_its_kinds_section():
    root = Path(__file__).resolve().parents[1] / "pretrained"
    assert checkpoint_game(load_checkpoint(root / "pong" / "gan.pt", kind="dynamics")) == "pong"
    assert checkpoint_game(load_checkpoint(root / "breakout" / "dqn.pt", kind="agent")) == "breakout"
    # an agent's "dataset" or a model's "env" is not where the game is kept; odd sections record none
    assert checkpoint_game({"kind": "agent", "dataset": {"game": "pong"}}) is None
    assert checkpoint_game({"kind": "dynamics", "env": {"game": "pong"}}) is None
    for section in (None, "pong", ["pong"], {"game": 3}, {}):
        assert checkpoint_game({"kind": "dynamics", "dataset": section}) is None
