"""Write a generated clip as a user would bring it: an MP4 file, or a folder of numbered or time-named images.

A clip is a timeline of segments: `move` (the camera follows its path), `stop` (the camera stands still;
the sensor noise still changes every frame, as a real camera's does) and `freeze` (the recording hangs:
the same frame is written again and again while time and the camera go on, so the next fresh frame jumps).
`Clip` keeps the truth of every written frame: the pose it shows, the lens, and which segment it is in.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from simvodis_data.pipeline.scenegen.render import Scene, indoor_path, outdoor_path, render, room_scene, street_scene

T0 = 1_700_000_000.0  # unix seconds of the first frame, for time-named folders
NOISE = 2.0  # grey levels (std) of the sensor noise added to every fresh frame


@dataclass
class Clip:
    """The truth of a generated clip: frame k is shown at timestamps[k] with pose poses[k]."""

    scene: Scene
    K: np.ndarray  # native 3x3
    size: tuple[int, int]  # native W, H
    dist: np.ndarray | None  # lens distortion the frames were recorded with
    fps: float
    timestamps: np.ndarray  # (N,) seconds from the first frame
    poses: np.ndarray  # (N, 4, 4) camera-to-world of what frame k shows (a frozen frame shows an old pose)
    state: np.ndarray  # (N,) "move" | "stop" | "freeze"
    source: np.ndarray  # (N,) index of the fresh frame that frame k repeats (k itself unless frozen)
    environment: str

    def frames(self, seed: int = 0) -> Iterator[np.ndarray]:
        """RGB uint8 frames; each distinct pose is rendered once, noise is drawn per fresh frame."""
        key, clean, last = None, None, None
        for k in range(len(self.timestamps)):
            if self.source[k] != k:
                yield last  # the very same bytes: that is what a hung recorder writes
                continue
            if key != self.poses[k].tobytes():  # a stopped camera is rendered once
                key = self.poses[k].tobytes()
                clean = render(self.scene, self.K, self.size, self.poses[k], self.dist)[0]
            noise = np.random.default_rng((seed, k)).normal(0.0, NOISE, clean.shape)
            last = np.clip(clean + noise, 0, 255).round().astype(np.uint8)
            yield last


def make_clip(segments: list[tuple[str, float]], fps: float = 10.0, size: tuple[int, int] = (256, 192),
              environment: str = "indoor", speed: float = 2.0, dist: np.ndarray | None = None,
              hfov_deg: float = 70.0, seed: int = 0) -> Clip:
    """A clip of `segments` [(kind, seconds)], kind in move/stop/freeze, at `fps`.

    indoor: room_scene and indoor_path; outdoor: street_scene and outdoor_path. `speed` multiplies the path's
    pace (indoor_path is a slow hand-held walk, outdoor_path a car at 8 m/s). K has a principal point off the centre, as real ones do.
    """
    W, H = size
    f = (W / 2) / np.tan(np.radians(hfov_deg) / 2)
    K = np.array([[f, 0.0, (W - 1) / 2 + 3.25], [0.0, f * 1.01, (H - 1) / 2 - 2.5], [0.0, 0.0, 1.0]])
    n = int(round(sum(d for _, d in segments) * fps))
    t = np.arange(n) / fps
    state = np.empty(n, dtype=object)
    path_t = np.zeros(n)  # position along the camera path, seconds of motion
    source = np.arange(n)
    start, moved = 0, 0.0
    for kind, seconds in segments:
        if kind not in ("move", "stop", "freeze"):
            raise ValueError(f"unknown segment {kind!r}")
        end = min(n, start + int(round(seconds * fps)))
        for k in range(start, end):
            state[k] = kind
            if kind != "stop":
                moved += 0.0 if k == 0 else 1.0 / fps
            path_t[k] = moved
            if kind == "freeze":
                source[k] = source[start - 1] if start > 0 else start
        start = end
    if environment == "indoor":
        scene, poses = room_scene(seed), indoor_path(path_t * speed)
    else:
        scene, poses = street_scene(seed, length=30.0 + 8.0 * speed * path_t[-1]), outdoor_path(path_t * speed)
    poses = poses[source]  # a frozen frame shows where the camera was when it froze
    return Clip(scene, K, size, None if dist is None else np.asarray(dist, float), fps, t, poses, state, source,
                environment)


def write_video(path: str | Path, clip: Clip, fourcc: str = "mp4v", frames: list[np.ndarray] | None = None) -> Path:
    """The clip as a video file (OpenCV's MPEG-4 part 2 encoder by default); `frames`: clip.frames() already made."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), clip.fps, clip.size)
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV cannot write {fourcc}")
    try:
        for rgb in clip.frames() if frames is None else frames:
            writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path


def write_folder(folder: str | Path, clip: Clip, names: str = "ms", ext: str = "png",
                 frames: list[np.ndarray] | None = None) -> Path:
    """The clip as images named "ms" (unix milliseconds), "s" (unix seconds, 6 decimals) or "index" (frame_<k>)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for k, rgb in enumerate(clip.frames() if frames is None else frames):
        t = T0 + clip.timestamps[k]
        stem = {"ms": f"{round(t * 1000):d}", "s": f"{t:.6f}", "index": f"frame_{k}"}[names]
        cv2.imwrite(str(folder / f"{stem}.{ext}"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return folder
