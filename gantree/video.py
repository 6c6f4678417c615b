"""Videos written as they play: each frame is encoded when it is appended, never all held in memory.

``VideoWriter(path, fps)`` is a context manager over an imageio writer: ``.mp4`` goes through ffmpeg
(H.264, the binary bundled by the ``imageio-ffmpeg`` package), ``.gif`` through Pillow, each frame
quantised to 64 colours (Atari screens have few) and its image block appended to the file::

    with VideoWriter("game.mp4", fps=15) as video:
        for frame in frames:          # uint8 RGB [H, W, 3] or gray [H, W]
            video.append(frame)

The file is written under a hidden temporary name beside ``path`` and renamed to ``path`` when the
writer closes normally, so an interrupted or failed run leaves no half video under that name (and an
earlier file of that name untouched).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import UsageError
from .files import WriteError, describe_os_error

FORMATS = {".mp4": "FFMPEG", ".gif": "GIF"}
"""Video file suffix -> what writes it: imageio's ffmpeg writer, or :class:`GifStream`."""


class VideoWriter:
    """Append frames to a video file as they come (see the module docstring).

    Args:
        path: the video file, ending ``.mp4`` or ``.gif``.
        fps: frames per second of playback (an Atari game shown every agent step, frameskip 4, plays in
            real time at 60 / 4 = 15).
        scale: each pixel becomes a ``scale`` x ``scale`` block (nearest neighbour; 84x84 frames are
            small on a screen, and a video codec would blur an upscale done by the player).
        stale: files removed just before the finished video takes its name (an earlier record of the
            video it replaces, so an old record never stands beside a new video; a failed run leaves them).
    """

    def __init__(self, path: str | Path, fps: float = 15.0, scale: int = 1, stale: tuple[Path, ...] = ()):
        self.path = Path(path)
        self.stale = tuple(Path(p) for p in stale)
        """Files removed just before the finished video takes its name (a record of the video it replaces)."""
        suffix = self.path.suffix.lower()
        if suffix not in FORMATS:
            raise UsageError(f"{self.path}: a video must end in {' or '.join(FORMATS)}")
        if not fps > 0:
            raise UsageError(f"video fps must be > 0, got {fps}")
        if not (isinstance(scale, int) and 1 <= scale <= 16):
            raise UsageError(f"video scale must be an integer in 1..16, got {scale!r}")
        self.fps, self.scale = float(fps), scale
        self.frames = 0
        """Frames appended so far."""
        self._shape: tuple[int, ...] | None = None
        # The temporary name keeps the suffix: imageio picks its writer by it.
        self._temporary = self.path.with_name(f".{self.path.stem}.tmp-{os.getpid()}{suffix}")
        self._writer = None
        self._format = FORMATS[suffix]

    def _open(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if self._format == "GIF":
                self._writer = GifStream(self._temporary, self.fps)
            else:
                import imageio.v2 as imageio

                self._writer = imageio.get_writer(self._temporary, format="FFMPEG", mode="I", fps=self.fps,
                                                  codec="libx264", pixelformat="yuv420p", quality=8,
                                                  macro_block_size=2, ffmpeg_log_level="error")
        except OSError as error:
            raise WriteError(f"cannot write {describe_os_error(error, self.path)}") from None

    def append(self, frame) -> None:
        """Encode one uint8 frame: RGB ``[H, W, 3]`` or gray ``[H, W]``; every frame the size of the first."""
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or not (frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 3)):
            raise UsageError(f"a video frame must be uint8 [H, W, 3] or [H, W], got {frame.dtype} {frame.shape}")
        if self._shape is None:
            self._shape = frame.shape
            self._open()
        elif frame.shape != self._shape:
            raise UsageError(f"video frame {self.frames} is {frame.shape}, the first was {self._shape}")
        if frame.ndim == 2:
            frame = np.repeat(frame[:, :, None], 3, axis=2)
        if self.scale > 1:
            frame = frame.repeat(self.scale, axis=0).repeat(self.scale, axis=1)
        if self._format == "FFMPEG" and (frame.shape[0] % 2 or frame.shape[1] % 2):
            # H.264 in yuv420p needs even sides: pad one black row or column rather than resample.
            frame = np.pad(frame, ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0)))
        try:
            self._writer.append_data(frame)
        except OSError as error:
            self.abort()
            raise WriteError(f"cannot write {describe_os_error(error, self.path)}") from None
        self.frames += 1

    def close(self) -> Path:
        """Finish the file and give it its name. A writer with no frames writes nothing: UsageError."""
        if self._writer is None:
            raise UsageError(f"{self.path}: no frames to write")
        writer, self._writer = self._writer, None
        try:
            writer.close()
            for stale in self.stale:
                stale.unlink(missing_ok=True)
            os.replace(self._temporary, self.path)
        except OSError as error:
            self._temporary.unlink(missing_ok=True)
            raise WriteError(f"cannot write {describe_os_error(error, self.path)}") from None
        return self.path

    def abort(self) -> None:
        """Stop and remove the unfinished file (``path`` is left as it was)."""
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.close()
            except Exception:  # the file is being thrown away; its first error is the one raised
                pass
        self._temporary.unlink(missing_ok=True)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, kind, error, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()


class GifStream:
    """An animated GIF written frame by frame (imageio's own streaming GIF writer fails on Pillow 13 and
    its Pillow plugin keeps every frame until it closes): Pillow encodes each frame as a one-frame GIF,
    whose image block goes to the file with that frame's palette as its local colour table."""

    def __init__(self, path: Path, fps: float):
        self._file = open(path, "wb")
        self._delay = max(2, round(100 / fps))  # centiseconds; browsers slow delays under 2 to 10
        self._palette = None

    def append_data(self, frame: np.ndarray) -> None:
        import io

        from PIL import Image

        image = Image.fromarray(frame)
        if self._palette is None:
            indexed = self._palette = image.quantize(colors=64)
        else:
            indexed = image.quantize(palette=self._palette)
        buffer = io.BytesIO()
        indexed.save(buffer, "GIF", optimize=False)
        data = buffer.getvalue()
        packed = data[10]
        table = data[13:13 + 3 * 2 ** ((packed & 7) + 1)] if packed & 0x80 else b""
        position = 13 + len(table)
        while data[position] == 0x21:  # extension blocks: label, then sub-blocks up to a zero length
            position += 2
            while data[position]:
                position += data[position] + 1
            position += 1
        descriptor, image_data = bytearray(data[position:position + 10]), data[position + 10:-1]  # no trailer
        if not descriptor[9] & 0x80 and table:  # give the frame its palette as a local colour table
            descriptor[9] |= 0x80 | (packed & 7)
            image_data = table + image_data
        if self._file.tell() == 0:  # header, screen descriptor, and loop forever (the NETSCAPE2.0 block)
            self._file.write(data[:13 + len(table)] + b"\x21\xff\x0bNETSCAPE2.0\x03\x01\x00\x00\x00")
        control = b"\x21\xf9\x04\x00" + self._delay.to_bytes(2, "little") + b"\x00\x00"  # the frame's delay
        self._file.write(control + bytes(descriptor) + image_data)

    def close(self) -> None:
        if not self._file.closed:
            self._file.write(b"\x3b")  # the trailer
            self._file.close()


def write_video(frames, path: str | Path, fps: float = 15.0, scale: int = 1) -> Path:
    """Write an iterable of frames (consumed one at a time) as the video ``path``; see :class:`VideoWriter`."""
    with VideoWriter(path, fps=fps, scale=scale) as video:
        for frame in frames:
            video.append(frame)
    return video.path
