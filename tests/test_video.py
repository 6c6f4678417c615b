"""The streaming video writer: MP4 (ffmpeg) and GIF, on real ALE screens."""

import numpy as np
import pytest
from PIL import Image

from gantree.envs import make_env
from gantree.errors import UsageError
from gantree.video import VideoWriter, write_video


@pytest.fixture(scope="module")
def screens():
    """12 RGB screens of Breakout [210, 160, 3] under random play."""
    env = make_env("breakout", seed=0)
    rng = np.random.default_rng(0)
    frames = [env.render()]
    for _ in range(11):
        env.step(int(rng.integers(env.action_space.n)))
        frames.append(env.render())
    return frames


def read_mp4(path):
    import imageio.v2 as imageio

    with imageio.get_reader(path, format="FFMPEG") as reader:
        return reader.get_meta_data(), np.stack(list(reader.iter_data()))


def test_mp4_holds_every_frame_at_its_size_and_rate(screens, tmp_path):
    path = write_video(iter(screens), tmp_path / "game.mp4", fps=15)
    meta, frames = read_mp4(path)
    assert meta["fps"] == 15 and frames.shape == (12, 210, 160, 3)
    # H.264 is lossy: close to the screens, not equal (mean abs error of a few grey levels)
    error = np.abs(frames.astype(np.int16) - np.stack(screens).astype(np.int16)).mean()
    assert error < 4, error
    assert [p.name for p in tmp_path.iterdir()] == ["game.mp4"]  # no temporary file left


def test_gray_odd_sized_and_scaled_frames(tmp_path):
    frames = [np.full((21, 15), 40 * k, np.uint8) for k in range(5)]
    meta, read = read_mp4(write_video(frames, tmp_path / "g.mp4", fps=5, scale=2))
    assert read.shape == (5, 42, 30, 3)  # 2x, even already
    meta, read = read_mp4(write_video(frames, tmp_path / "odd.mp4", fps=5))
    assert read.shape == (5, 22, 16, 3)  # padded to even sides for yuv420p
    assert abs(int(read[3, 10, 7, 0]) - 120) <= 4 and read[3, 21, 15].max() <= 8  # the pad is black


def test_gif_streams_too(screens, tmp_path):
    with VideoWriter(tmp_path / "game.gif", fps=10) as video:
        for frame in screens:
            video.append(frame)
    assert video.frames == 12
    with Image.open(tmp_path / "game.gif") as gif:
        assert gif.size == (160, 210) and gif.n_frames == 12 and gif.info["duration"] == 100
        assert gif.info["loop"] == 0  # loops forever
        for k in (0, 5, 11):
            gif.seek(k)
            error = np.abs(np.asarray(gif.convert("RGB"), np.int16) - screens[k].astype(np.int16)).mean()
            assert error < 2, (k, error)  # Breakout's few colours survive the 64-colour palette


def test_failure_leaves_no_file_and_keeps_an_earlier_one(screens, tmp_path):
    path = tmp_path / "game.mp4"
    path.write_bytes(b"earlier")
    with pytest.raises(RuntimeError, match="the game crashed"), VideoWriter(path) as video:
        video.append(screens[0])
        raise RuntimeError("the game crashed")
    assert path.read_bytes() == b"earlier" and [p.name for p in tmp_path.iterdir()] == ["game.mp4"]


@pytest.mark.parametrize("make,needle", [
    (lambda d: VideoWriter(d / "v.avi"), ".mp4 or .gif"),
    (lambda d: VideoWriter(d / "v.mp4", fps=0), "fps must be > 0"),
    (lambda d: VideoWriter(d / "v.mp4", scale=0), "scale must be"),
])
def test_bad_options_are_one_line_usage_errors(tmp_path, make, needle):
    with pytest.raises(UsageError, match=needle):
        make(tmp_path)


def test_bad_frames_are_usage_errors(screens, tmp_path):
    with pytest.raises(UsageError, match="uint8"), VideoWriter(tmp_path / "v.mp4") as video:
        video.append(screens[0].astype(np.float32))
    with pytest.raises(UsageError, match="the first was"), VideoWriter(tmp_path / "v.mp4") as video:
        video.append(screens[0])
        video.append(screens[0][:100])
    with pytest.raises(UsageError, match="no frames"), VideoWriter(tmp_path / "v.mp4"):
        pass
    assert not list(tmp_path.iterdir())
