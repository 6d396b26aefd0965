"""Episode videos from the evidence: one frame per ``observation`` record.

Each frame tiles the observation's RGB views side by side (``VIEW_ORDER``:
wrist, left, right; any other view after them) at the first view's height,
with a caption strip (episode, observation id, round label, simulated time).
A view an observation lacks is a black tile, so every frame of an episode
has the same size. The pixels are the stored PNG blobs, hash-checked on
read: the video shows exactly the images the store holds.

Two files per episode, written with OpenCV's ``VideoWriter``:

- ``.mp4`` (fourcc ``mp4v``, MPEG-4 Part 2): the portable file to download;
  OpenCV's wheel has no H.264 encoder, and Chromium does not decode mp4v;
- ``.webm`` (VP8): what the episode page embeds (Chromium and Firefox play it).

``expected_frames(evidence, episode_id)`` is the number of frames a video
of the episode has (observations with at least one RGB view).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = ["VIEW_ORDER", "VideoInfo", "episode_views", "tile_views", "write_episode_video", "expected_frames",
           "DEFAULT_FPS"]

VIEW_ORDER = ("wrist", "left", "right")
DEFAULT_FPS = 2.0
CAPTION_PX = 22


@dataclasses.dataclass(frozen=True)
class VideoInfo:
    """What ``write_episode_video`` wrote: paths (None when not written),
    frame count, frame size (width, height), fps, and the reason when no
    video could be made."""

    mp4: Path | None
    webm: Path | None
    n_frames: int
    size: tuple[int, int] | None
    fps: float
    reason: str = ""
    views: tuple[str, ...] = ()

    def to_json(self) -> dict:
        return {"mp4": None if self.mp4 is None else str(self.mp4),
                "webm": None if self.webm is None else str(self.webm), "n_frames": self.n_frames,
                "size": None if self.size is None else list(self.size), "fps": self.fps, "reason": self.reason,
                "views": list(self.views)}


@contextlib.contextmanager
def _quiet_stderr():
    """Silence the C-level stderr while a writer opens: OpenCV's FFmpeg
    backend prints a harmless tag warning for VP8 in WebM on every open."""
    try:
        fd = os.dup(2)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(fd, 2)
        os.close(fd)


def _view_names(blobs) -> list[str]:
    names = [k[: -len("_rgb")] for k in blobs if k.endswith("_rgb")]
    return sorted(names, key=lambda n: (VIEW_ORDER.index(n) if n in VIEW_ORDER else len(VIEW_ORDER), n))


def episode_views(evidence, episode_id: str) -> Iterator[tuple[object, dict[str, np.ndarray]]]:
    """(observation record, {view: RGB uint8 (H, W, 3)}) per observation
    of the episode with at least one RGB view, in append order. A blob that
    is missing or fails its hash is left out of that frame."""
    for rec in evidence.find(kind="observation", episode=episode_id):
        views: dict[str, np.ndarray] = {}
        for name in _view_names(rec.blobs):
            try:
                img = np.asarray(evidence.blobs.load(rec.blobs[name + "_rgb"]))
            except Exception:  # noqa: BLE001  (a damaged blob: the frame shows a black tile)
                continue
            if img.ndim == 2:
                img = np.repeat(img[:, :, None], 3, axis=2)
            views[name] = np.ascontiguousarray(img[:, :, :3]).astype(np.uint8)
        if rec.blobs and any(k.endswith("_rgb") for k in rec.blobs):
            yield rec, views


def expected_frames(evidence, episode_id: str) -> int:
    """Frames of the episode's video: observations holding an RGB view."""
    return sum(1 for rec in evidence.find(kind="observation", episode=episode_id)
               if any(k.endswith("_rgb") for k in rec.blobs))


def tile_views(views: dict[str, np.ndarray], order: list[str], tile_hw: tuple[int, int],
               caption: str = "") -> np.ndarray:
    """One BGR frame: the views of ``order`` resized to ``tile_hw`` side by
    side (black where absent) under a caption strip."""
    import cv2

    h, w = tile_hw
    tiles = []
    for name in order:
        img = views.get(name)
        if img is None:
            tile = np.zeros((h, w, 3), np.uint8)
        else:
            tile = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA) if img.shape[:2] != (h, w) else img
            tile = cv2.cvtColor(tile, cv2.COLOR_RGB2BGR)
        cv2.putText(tile, name, (4, h - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    row = np.concatenate(tiles, axis=1)
    bar = np.full((CAPTION_PX, row.shape[1], 3), 32, np.uint8)
    cv2.putText(bar, caption[:160], (4, CAPTION_PX - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (235, 235, 235), 1,
                cv2.LINE_AA)
    frame = np.concatenate([bar, row], axis=0)
    # even dimensions (some decoders need them)
    return np.ascontiguousarray(frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2])


def write_episode_video(evidence, episode_id: str, out_stem: Path, *, fps: float = DEFAULT_FPS,
                        webm: bool = True) -> VideoInfo:
    """Write ``out_stem.mp4`` (mp4v) and, with ``webm``, ``out_stem.webm``
    (VP8) of the episode (module docstring). No observation with a view:
    nothing is written and ``reason`` says so."""
    import cv2

    out_stem = Path(out_stem)
    frames = list(episode_views(evidence, episode_id))
    if not frames:
        return VideoInfo(None, None, 0, None, fps, "the episode has no observation with an RGB view")
    order: list[str] = []
    for _, views in frames:
        for n in _view_names({k + "_rgb": None for k in views}):
            if n not in order:
                order.append(n)
    order = sorted(order, key=lambda n: (VIEW_ORDER.index(n) if n in VIEW_ORDER else len(VIEW_ORDER), n))
    if not order:
        return VideoInfo(None, None, 0, None, fps, "no RGB view of the episode could be read (blobs damaged)")
    first = next(v for _, v in frames if v)
    h0, w0 = next(iter(first.values())).shape[:2]
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    targets = [(out_stem.with_suffix(".mp4"), "mp4v")] + ([(out_stem.with_suffix(".webm"), "VP80")] if webm else [])
    writers, size = {}, None
    try:
        for rec, views in frames:
            c = rec.content if isinstance(rec.content, dict) else {}
            t = c.get("time_s")
            cap = (f"{episode_id}  {rec.observation_id or rec.record_id}  {c.get('label', '')}"
                   + (f"  t={t:.2f}s" if isinstance(t, (int, float)) else ""))
            frame = tile_views(views, order, (h0, w0), cap)
            if size is None:
                size = (frame.shape[1], frame.shape[0])
                for path, fourcc in targets:
                    with _quiet_stderr():
                        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), size)
                    if w.isOpened():
                        writers[path] = w
                if not writers:
                    return VideoInfo(None, None, 0, size, fps, "OpenCV could open no video writer (mp4v, VP8)")
            for w in writers.values():
                w.write(frame)
    finally:
        for w in writers.values():
            w.release()
    mp4, wb = targets[0][0], (targets[1][0] if webm else None)
    return VideoInfo(mp4 if mp4 in writers else None, wb if wb in writers else None, len(frames), size, fps,
                     views=tuple(order))
