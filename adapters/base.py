"""The one interface every adapter implements: what a new adapter's author reads.

An adapter turns a dataset folder, exactly as downloaded, into `SequenceSource`s: a camera, a list of
`FrameRef`s (timestamp, source file, optional camera-to-world pose) and a `read(ref)` that decodes one frame
at native resolution. Everything after that (undistortion, crop/resize, K transform, triplets, the store) is
done once, in `pipeline/`, the same way for every dataset.

Conventions (also in docs/FORMAT.md): camera frame x right, y down, z forward; poses camera-to-world in
metres; K in pixels with pixel centres at integer coordinates; depth is z-depth in metres, 0 = unknown.

Bad input raises InputError (file and line). The readers the adapters share, each a module beside this one:
files.py (the input folders, confinement, bounded reads), images.py (checked decoding), texts.py (listings,
rows of numbers, split lists, timestamp checks), cameras.py (K, --intrinsics, --cameras), depth.py
(registration onto the colour camera), recording.py (what video and image-folder adapters share).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Protocol

import cv2
import numpy as np

from ..core.errors import InputError  # noqa: F401  (re-exported: adapters raise it)
from .depth import resample as _resample


@dataclass(frozen=True)
class Camera:
    """Native pinhole camera of a sequence: K (3x3) for an image of `size` = (W, H)."""

    K: np.ndarray
    size: tuple[int, int]
    dist: np.ndarray | None = None  # OpenCV order k1 k2 p1 p2 [k3]; None = already rectified
    approximate: bool = False  # True when K is a guess (e.g. from a field of view)
    known: bool = True  # False for datasets without intrinsics (Make3D); K is then a placeholder


@dataclass(frozen=True, slots=True)  # slots: a long sequence holds one per frame
class FrameRef:
    """One frame as listed by the dataset, before decoding."""

    timestamp: float  # seconds
    source_rgb: str  # path of the colour file (or `file#index` inside a container)
    pose: np.ndarray | None = None  # 4x4 camera-to-world, metres; NaN-filled when unknown
    key: object = None  # adapter-private handle used by `read`


@dataclass
class FrameData:
    """A decoded frame at native resolution."""

    image: np.ndarray  # uint8 (H, W, 3) colour, in RGB order, or in BGR where `bgr` is set
    depth: np.ndarray | None = None  # float32, metres, 0 = unknown: registered to rgb, unless depth_affine is set
    depth_full: np.ndarray | None = None  # float32 native ground truth kept unresized (e.g. KITTI velodyne)
    extra_depth: dict[str, np.ndarray] = field(default_factory=dict)  # further native ground truths, by array name
    # A decoder's own channel order, left for ingest to swap after resizing: a 1080p frame has 17x the pixels.
    bgr: bool = False
    # Set: `depth` is still on the depth camera's pixels, and this 2x3 takes an rgb pixel to the depth pixel it
    # sees (cameras sharing centre and axes: `depth.resampling`). Left for ingest to compose with its crop and
    # resize, so each stored pixel is sampled once; `registered_depth` gives it on rgb's pixels.
    depth_affine: np.ndarray | None = None

    def rgb_order(self, pixels: np.ndarray) -> np.ndarray:
        """`pixels` of this frame's image (or of a crop or resize of it) in RGB order."""
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB) if self.bgr else pixels

    def registered_depth(self) -> np.ndarray | None:
        if self.depth is None or self.depth_affine is None:
            return self.depth
        return _resample(self.depth, self.depth_affine, self.image.shape[1::-1])


@dataclass
class SequenceSource:
    """Everything pipeline/ needs to ingest one sequence."""

    name: str
    source: str  # folder or file it was read from
    camera: Camera
    environment: str  # "indoor" | "outdoor"
    fps: float  # native frame rate
    frames: list[FrameRef]
    read: Callable[[FrameRef], FrameData]  # thread-safe, one frame
    # Where colour is JPEG: read_reduced(ref, s) is the frame decoded at 1/s of its size (s = 2, 4 or 8; the DCT
    # skips the detail a smaller stored frame drops), its depth as `read` gives it but for that grid
    # (`images.reduced_camera`): registered onto it, or with a depth_affine that takes its pixels to the depth
    # camera's.
    read_reduced: Callable[[FrameRef, int], FrameData] | None = None
    has_depth: bool = False
    has_pose: bool = False
    splits: dict[int, str] = field(default_factory=dict)  # frame position -> split, where a standard list says
    default_split: str | None = None  # split of every frame no list names (None: the user's --split)
    depth_full_size: tuple[int, int] | None = None  # (W, H) when frames carry native `depth_full`
    extra_depth_sizes: dict[str, tuple[int, int]] = field(default_factory=dict)  # name -> (W, H), as depth_full_size
    # extra_depth arrays stored as float32 metres, not uint16 steps: a protocol's ground truth that rounding to the
    # steps would change (the Eigen split's: velodyne distances rounded to 1/256 m flip pixels at δ thresholds)
    exact_depth: frozenset[str] = frozenset()
    sequential: bool = False  # True: frames must be read in order through `read_iter` (video)
    stills: bool = False  # True: unrelated still images (Make3D, NYU labeled); no triplets are formed
    read_iter: Callable[[list[FrameRef]], Iterator[FrameData]] | None = None
    extra_attrs: dict = field(default_factory=dict)
    # The scene facts a mix's leakage guard reads (ingest writes them; docs/FORMAT.md, "Scene facts"): why the
    # sequence is a test scene of a published benchmark, as a whole (None: its dataset says not; test frames in
    # `splits` still make it one), and the "adapter/scene" ids of other datasets' recordings it was cut from.
    test_scene: str | None = None
    derived_from: tuple[str, ...] = ()
    min_flow: float | None = None  # set: drop triplets whose image motion (stored pixels) is less (pipeline/ingest/motion.py)
    # Where its frames' files lie (a frame file must resolve inside one, `files.confined`): empty, `source` (a
    # folder or a file); an adapter whose frames lie in several folders names them all
    folders: tuple[str, ...] = ()

    @property
    def confinement(self) -> tuple[str, ...]:
        return self.folders or (self.source,)


@dataclass(frozen=True)
class Option:
    """An adapter-specific CLI option: its name (as in `--name`), its help line and the type of its value
    (str, int, float or Path): `ingest NAME` parses it as that type."""

    name: str
    help: str
    kind: type = str


def fixed_triplet_dt(dt: float) -> Callable[[dict], float]:
    """`default_triplet_dt` of an adapter whose step does not depend on its options."""
    return lambda options: dt


class Adapter(Protocol):
    """What every module in adapters/ exposes (as module-level names)."""

    NAME: str
    VERSION: str
    ENVIRONMENT: str  # default environment of the dataset
    DEFAULT_TRIPLET_DT: float  # seconds
    READS: str  # one line: what files it reads
    OPTIONS: tuple[Option, ...]  # extra options it accepts (beyond the common ones)
    DEPTH_COST: str  # one line for `ingest --list`: what reading its depth costs a frame
    LICENCE: str  # the dataset's licence or terms, and CITATION its paper: the QA page's dataset card
    CITATION: str
    def default_triplet_dt(self, options: dict) -> float: ...  # the step when --triplet-dt is not given

    def discover(self, paths: list[Path], options: dict) -> list[SequenceSource]: ...

    # Optional, `listings(sources, texts) -> {sequence: {listing file: sha256}}` for the fingerprint: without it,
    # ingest applies this module's `listings` (the text files inside each sequence's source, and the shared ones).


def listings(sources: list[SequenceSource], texts: dict[str, str]) -> dict[str, dict[str, str]]:
    """The default adapter hook: per sequence, the text files its discovery read (`texts.recording_texts`) that define
    it: those inside its source, and those inside no sequence's source (shared ones, e.g. a date folder's
    calibration), which then count for every sequence. An adapter module that needs another rule defines its own."""
    roots = {s.name: Path(s.source).resolve() for s in sources}
    out: dict[str, dict[str, str]] = {name: {} for name in roots}
    for path, digest in texts.items():
        owners = [name for name, root in roots.items() if Path(path).is_relative_to(root)] or list(roots)
        for name in owners:
            out[name][path] = digest
    return out
