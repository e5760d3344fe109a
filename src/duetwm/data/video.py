"""Video files through PyAV: atomic MP4 writing, lazy seek-aware frame reading, and the one frame resize.

Frames are addressed by their position in presentation order (frame 0 is the first frame shown),
never by the container's frame-rate tag: DROID's and RoboArena's tags are unreliable (RoboArena writes
``fps=10`` for a 15 Hz stream). :func:`scan_video` demuxes a file's packets once per process (no
decoding) to learn every frame's timestamp and where the keyframes are; :meth:`VideoReader.read` then
seeks to the keyframe before the first wanted frame and decodes forward only as far as needed.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Literal

import numpy as np

from duetwm.core import atomic_path
from duetwm.data.config import RESIZE_MODES
from duetwm.errors import DataError


def _av():
    import av  # heavy; imported on first use

    return av


def single_thread_conversion(av_version: str) -> dict[str, int]:
    """Keyword arguments that keep PyAV's frame conversion (``reformat`` / ``to_ndarray``) on one thread.

    PyAV >= 17 converts through ``sws_scale_frame`` with an automatic thread pool, which deadlocks in
    forked DataLoader workers, so it is asked for ``threads=1``. Older PyAV (LeRobot 0.4 pins ``av < 16``)
    converts on the calling thread and has no ``threads`` argument (passing it is a ``TypeError``).
    """
    major = int(av_version.split(".")[0])
    return {"threads": 1} if major >= 17 else {}


def _one_thread() -> dict[str, int]:
    return single_thread_conversion(_av().__version__)


class VideoWriter:
    """An MP4 written frame by frame (``uint8 [H, W, 3]`` RGB); it appears at ``path`` whole on :meth:`close`.

    The stream takes the size of the first frame. ``gop`` is the keyframe interval: small values make
    random access cheap (a clip of 8 frames 4 rows apart decodes at most ``gop`` frames per wanted
    frame). ``codec="libx264rgb"`` with ``pix_fmt="rgb24"`` and ``crf=0`` is lossless. yuv420p needs
    even height and width. Used as a context manager, an exception discards the file.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        fps: float,
        codec: str = "libx264",
        pix_fmt: str = "yuv420p",
        crf: int | None = 18,
        gop: int = 8,
    ):
        self.path = Path(path)
        self.rate = Fraction(fps).limit_denominator(1001)
        self.codec, self.pix_fmt = codec, pix_fmt
        self.options = {"g": str(gop), **({"crf": str(crf)} if crf is not None else {})}
        self._stack = contextlib.ExitStack()
        tmp = self._stack.enter_context(atomic_path(self.path))
        self._out = self._stack.enter_context(_av().open(str(tmp), mode="w", format="mp4"))
        self._stream = None
        self.frames = 0

    def add(self, frame: np.ndarray) -> None:
        av = _av()
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[-1] != 3 or frame.dtype != np.uint8:
            raise DataError(f"{self.path}: frames must be uint8 [H, W, 3], got {frame.dtype} {list(frame.shape)}")
        if self._stream is None:
            h, w = frame.shape[:2]
            if self.pix_fmt.startswith("yuv420") and (h % 2 or w % 2):
                raise DataError(f"{self.path}: {self.pix_fmt} needs even frame sizes, got {h}x{w}")
            self._stream = self._out.add_stream(self.codec, rate=self.rate, options=self.options)
            self._stream.width, self._stream.height, self._stream.pix_fmt = w, h, self.pix_fmt
            self._stream.codec_context.time_base = 1 / self.rate
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        if self.pix_fmt != "rgb24":  # convert here, single-threaded (swscale's thread pool is not fork-safe)
            vf = vf.reformat(format=self.pix_fmt, **_one_thread())
        vf.pts = self.frames
        for packet in self._stream.encode(vf):
            self._out.mux(packet)
        self.frames += 1

    def close(self) -> None:
        """Flush the encoder and move the file into place (a video needs at least one frame)."""
        if self._stream is None:
            self._stack.__exit__(DataError, None, None)
            raise DataError(f"{self.path}: cannot write a video with no frames")
        for packet in self._stream.encode(None):
            self._out.mux(packet)
        self._stack.close()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._stack.__exit__(exc_type, exc, tb)


def encode_video(
    path: str | os.PathLike,
    frames: np.ndarray,
    fps: float,
    codec: str = "libx264",
    pix_fmt: str = "yuv420p",
    crf: int | None = 18,
    gop: int = 8,
) -> None:
    """Write ``frames`` ``uint8 [N, H, W, 3]`` (RGB) to an MP4 at ``path`` atomically (see :class:`VideoWriter`)."""
    with VideoWriter(path, fps, codec=codec, pix_fmt=pix_fmt, crf=crf, gop=gop) as writer:
        for frame in np.asarray(frames):
            writer.add(frame)


def resize_frames(
    frames: np.ndarray, size: int | tuple[int, int], *, channels: Literal["first", "last"], mode: str = "squash"
):
    """``uint8 [T, H, W, 3]`` frames -> ``uint8`` torch tensor ``[T, 3, h, w]`` (``channels="first"``,
    the encoders' layout) or ``[T, h, w, 3]`` (``"last"``, the images' layout); bilinear, antialiased.

    ``size`` is ``(h, w)`` or one side of a square. ``mode="crop"`` first cuts the largest centred
    square; ``"squash"`` scales the whole frame.
    """
    import torch

    if mode not in RESIZE_MODES:
        raise DataError(f"resize mode must be one of {RESIZE_MODES}, got {mode!r}")
    h, w = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)  # [T, 3, H, W]
    if mode == "crop":
        s = min(x.shape[-2:])
        top, left = (x.shape[-2] - s) // 2, (x.shape[-1] - s) // 2
        x = x[..., top : top + s, left : left + s]
    if tuple(x.shape[-2:]) != (h, w):
        y = torch.nn.functional.interpolate(
            x.float(), size=(h, w), mode="bilinear", antialias=True, align_corners=False
        )
        x = y.round_().clamp_(0, 255).to(torch.uint8)
    return (x if channels == "first" else x.permute(0, 2, 3, 1)).contiguous()


@dataclass(frozen=True)
class VideoScan:
    """What demuxing a video's packets once tells (no frame is decoded).

    ``pts`` ``int64 [F]``: presentation timestamps, sorted (frame ``i`` is the ``i``-th shown);
    ``key_idx`` ``int64 [K]``: the frame indices of the keyframes, sorted; ``time_base`` seconds per pts
    unit; ``height``, ``width``; ``fps_tag`` the container's frame-rate claim (reporting only).
    """

    pts: np.ndarray
    key_idx: np.ndarray
    time_base: float
    height: int
    width: int
    fps_tag: float


def scan_video(path: str | os.PathLike) -> VideoScan:
    """The :class:`VideoScan` of a file, once per process while the file is unchanged.

    LeRobot packs hundreds of episodes into one MP4 per camera, and a demux reads the whole file: without
    the cache every episode opened (to index it, to read its frames or its states) read the file again.
    The key holds the file's size and modification time, so a rewritten file is scanned anew.
    """
    path = str(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise DataError(f"{path}: video file is missing") from None
    return _scan(path, st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=128)  # a 300k-frame file's scan is about 2.5 MB
def _scan(path: str, mtime_ns: int, size: int) -> VideoScan:
    av = _av()
    try:
        with av.open(path) as container:
            if not container.streams.video:
                raise DataError(f"{path}: no video stream in the file")
            stream = container.streams.video[0]
            pts, keys = [], []
            for packet in container.demux(stream):
                if packet.pts is None or packet.size == 0:
                    continue
                pts.append(packet.pts)
                keys.append(bool(packet.is_keyframe))
            rate = stream.average_rate or stream.guessed_rate
            height, width = stream.codec_context.height, stream.codec_context.width
            time_base = float(stream.time_base)
    except av.error.FFmpegError as e:
        raise DataError(f"{path}: unreadable video ({e})") from None
    if not pts:
        raise DataError(f"{path}: video has no frames (empty or truncated file)")
    raw = np.asarray(pts, dtype=np.int64)
    order = np.argsort(raw, kind="stable")
    key_idx = np.flatnonzero(np.isin(raw[order], raw[np.asarray(keys, dtype=bool)]))
    key_idx = key_idx if len(key_idx) else np.zeros(1, np.int64)
    sorted_pts = raw[order]
    for a in (sorted_pts, key_idx):  # shared by every reader of the file in this process
        a.flags.writeable = False
    return VideoScan(
        pts=sorted_pts,
        key_idx=key_idx,
        time_base=time_base,
        height=int(height),
        width=int(width),
        fps_tag=float(rate) if rate else float("nan"),
    )


class VideoReader:
    """Random access to the frames of one video file (opened on first read, kept open).

    ``num_frames``, ``height``, ``width``, ``fps_tag`` (the container's claim, for reporting only),
    ``times`` (seconds of each frame in presentation order) come from :func:`scan_video` and open no
    decoder. Errors name the file.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = str(path)
        self._info: VideoScan | None = None
        self._container = None
        self._next = -1  # index of the frame the decoder yields next after the last read (-1: unknown)
        self._decoder = None

    @property
    def scan(self) -> VideoScan:
        if self._info is None:
            self._info = scan_video(self.path)
        return self._info

    def _open(self):
        if self._container is not None:
            return
        av = _av()
        try:
            container = av.open(self.path)
        except av.error.FFmpegError as e:
            raise DataError(f"{self.path}: unreadable video ({e})") from None
        self._container, self._stream = container, container.streams.video[0]
        # One decoding thread: FFmpeg's worker threads (decoder and swscale pools) do not survive a
        # fork, and DataLoader workers fork; parallelism comes from the workers instead.
        self._stream.codec_context.thread_count = 1
        self._next = -1

    @property
    def height(self) -> int:
        return self.scan.height

    @property
    def width(self) -> int:
        return self.scan.width

    @property
    def fps_tag(self) -> float:
        return self.scan.fps_tag

    @property
    def num_frames(self) -> int:
        return len(self.scan.pts)

    @property
    def times(self) -> np.ndarray:
        """Presentation time in seconds of every frame ``[F]``."""
        return self.scan.pts * self.scan.time_base

    def index_at_time(self, t: float) -> int:
        """Index of the frame shown at time ``t`` seconds (nearest timestamp)."""
        times = self.times
        i = int(np.searchsorted(times, t - 1e-6))
        if i >= len(times):
            return len(times) - 1
        if i > 0 and abs(times[i - 1] - t) < abs(times[i] - t):
            return i - 1
        return i

    # -- decoding ---------------------------------------------------------------------------
    def _seek(self, k: int) -> None:
        """Position the decoder at frame ``k``, a keyframe."""
        self._container.seek(int(self.scan.pts[k]), stream=self._stream, backward=True, any_frame=False)
        self._decoder = self._container.decode(self._stream)
        self._next = k

    def read(self, indices, size: tuple[int, int] | None = None) -> np.ndarray:
        """Frames at ``indices`` (any order, repeats allowed) -> ``uint8 [T, H, W, 3]`` RGB.

        ``size=(h, w)`` scales each frame (area filter) during the YUV -> RGB conversion, which is
        about ten times cheaper than decoding at full size and resizing afterwards.
        """
        pts, keys = self.scan.pts, self.scan.key_idx  # the file's own error first (missing, empty, unreadable)
        self._open()
        av = _av()
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        n = len(pts)
        if len(indices) and (indices.min() < 0 or indices.max() >= n):
            raise DataError(f"{self.path}: frame index out of range (asked {indices.min()}..{indices.max()}, has {n})")
        wanted = sorted(set(indices.tolist()))
        got: dict[int, np.ndarray] = {}
        for idx in wanted:
            # Continue decoding forward if no keyframe lies between the decoder's position and idx.
            k = int(keys[np.searchsorted(keys, idx, side="right") - 1])
            if self._next < 0 or self._next > idx or self._next < k:
                self._seek(k)
            try:
                while True:
                    frame = next(self._decoder, None)
                    if frame is None:
                        raise DataError(f"{self.path}: video ended before frame {idx} (truncated file?)")
                    pos = int(np.searchsorted(pts, frame.pts)) if frame.pts is not None else self._next
                    self._next = pos + 1
                    if pos == idx:
                        # one thread: swscale's automatic thread pool deadlocks in forked DataLoader workers
                        if size is None:
                            got[idx] = frame.to_ndarray(format="rgb24", **_one_thread())
                        else:
                            got[idx] = frame.to_ndarray(
                                width=int(size[1]),
                                height=int(size[0]),
                                format="rgb24",
                                interpolation="AREA",
                                **_one_thread(),
                            )
                        break
                    if pos > idx:
                        raise DataError(f"{self.path}: could not decode frame {idx} (decoder skipped to {pos})")
            except av.error.FFmpegError as e:
                self._next = -1
                raise DataError(f"{self.path}: corrupt video data near frame {idx} ({e})") from None
        if not len(indices):
            h, w = size if size is not None else (self.height, self.width)
            return np.zeros((0, h, w, 3), np.uint8)
        return np.stack([got[i] for i in indices.tolist()])

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
        self._container, self._decoder, self._next = None, None, -1

    def __getstate__(self):  # an open container cannot cross a process boundary; reopen lazily
        return {"path": self.path}

    def __setstate__(self, state):
        self.__init__(state["path"])


def decode_jpeg(data: bytes, where: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """JPEG (or PNG) bytes -> ``uint8 [H, W, 3]`` RGB (scaled to ``size=(h, w)`` if given);
    :class:`DataError` naming ``where`` if corrupt."""
    from PIL import Image  # pillow comes with matplotlib

    try:
        with Image.open(io.BytesIO(bytes(data))) as im:
            im = im.convert("RGB")
            if size is not None and im.size != (size[1], size[0]):
                im = im.resize((int(size[1]), int(size[0])), Image.Resampling.BILINEAR)
            return np.asarray(im)
    except Exception as e:  # PIL raises OSError, SyntaxError, ValueError... for bad data
        raise DataError(f"{where}: corrupt image ({type(e).__name__}: {e})") from None


def encode_jpeg(image: np.ndarray, quality: int = 95) -> bytes:
    """``uint8 [H, W, 3]`` -> JPEG bytes (used by fixtures and exporters)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
