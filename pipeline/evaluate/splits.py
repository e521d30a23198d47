"""What each evaluation split is: its protocol (fixed by its name), its frames in DATA, its ground truth.

docs/EVAL.md gives every number below with its source. A split's *list* is the order a predictions array
follows: the shipped list file for eigen, eigen_benchmark and nyu; the stored frames in name order for make3d,
tum and 7scenes (whose test sets have no list file).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import zarr

from ... import manifests
from ..storage import checked
from ...core.errors import InputError, UsageError
from ..storage.store import read_depth

MAKE3D_TEST = 134  # Test134
NYU_CROP = (45 / 480, 471 / 480, 41 / 640, 601 / 640)  # Eigen's NYU crop, rows 45:471, cols 41:601 of 480x640
SIDES = {"l": 2, "r": 3}


@dataclass(frozen=True)
class Protocol:
    split: str
    dataset: str  # the DATA/<dataset> folder
    truth: str  # the store array holding the ground truth
    grid: str  # "native": truth at native pixels; "stored": on the stored view's pixels; "make3d": the laser grid
    valid_min: float  # valid ground truth: valid_min < g (< valid_max)
    valid_max: float | None
    cap: float  # predictions are clamped to [1e-3, cap]
    crop: str | None = None  # "garg" (fractions of the truth map) or "nyu" (native pixels)
    log10: bool = False  # rmse_log in log10 (Godard's Make3D protocol) instead of ln
    deltas: bool = True
    grid_rows: tuple[int, int] | None = None  # make3d: the laser grid rows compared
    region: str | None = None  # make3d: "band" (the paper) or "half" (Godard's 2:1 centre crop)
    source: str = ""

    def describe(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}


PROTOCOLS = {
    "eigen": Protocol("eigen", "kitti", "depth_eigen", "native", 1e-3, 80.0, 80.0, crop="garg",
                      source="monodepth2 evaluate_depth.py (eigen) and export_gt_depth.py"),
    "eigen_benchmark": Protocol("eigen_benchmark", "kitti", "depth_annotated", "native", 0.0, None, 80.0,
                                source="monodepth2 evaluate_depth.py (eigen_benchmark)"),
    "make3d": Protocol("make3d", "make3d", "depth_full", "make3d", 1e-3, 80.0, 80.0, grid_rows=(21, 33),
                       region="band", source="SimVODIS evaluate_depth_custom.py (Make3D)"),
    "nyu": Protocol("nyu", "nyu", "depth", "stored", 1e-3, 10.0, 10.0, crop="nyu",
                    source="monodepth2-style NYU evaluation (Eigen crop, 10 m)"),
    "tum": Protocol("tum", "tum", "depth", "stored", 1e-3, 80.0, 80.0,
                    source="SimVODIS evaluate_depth_custom.py (RGBD), depth / 5000"),
    "7scenes": Protocol("7scenes", "7scenes", "depth", "stored", 1e-3, 80.0, 80.0,
                        source="SimVODIS evaluate_depth_custom.py (7Scenes)"),
}
GODARD = dict(valid_min=0.0, valid_max=70.0, cap=70.0, log10=True, deltas=False, grid_rows=(17, 38), region="half",
              source="Godard et al. 2017's Make3D protocol (2:1 centre crop, 70 m, log10)")


def protocol(split: str, cap: float | None = None, variant: str = "paper") -> Protocol:
    """The protocol of `split`; `cap` only for tum and 7scenes, `variant` godard only for make3d."""
    if split not in PROTOCOLS:
        raise UsageError(f"--split must be one of {', '.join(PROTOCOLS)}, got {split!r}")
    chosen = PROTOCOLS[split]
    if variant not in ("paper", "godard") or (variant == "godard" and split != "make3d"):
        raise UsageError(f"--protocol {variant} is not a protocol of split {split} (make3d has paper and godard)")
    if variant == "godard":
        chosen = replace(chosen, **GODARD)
    if cap is not None:
        if split not in ("tum", "7scenes"):
            raise UsageError(f"--cap is fixed by the {split} protocol; it is an option of tum and 7scenes only")
        if not cap > 1e-3:
            raise UsageError(f"--cap must be above 1e-3 m, got {cap}")
        chosen = replace(chosen, valid_max=cap, cap=cap)
    return chosen


@dataclass(frozen=True)
class Frame:
    entry: str  # the split's name for it (its list line, or `sequence frame`)
    row: int  # its position in the split's list: the row of a predictions array
    sequence: str | None = None  # where it is in DATA (None: not found)
    index: int | None = None


@dataclass
class Selection:
    protocol: Protocol
    store: Path  # DATA/<dataset>
    frames: list[Frame]  # the list, found or not

    @property
    def found(self) -> list[Frame]:
        return [f for f in self.frames if f.sequence is not None]

    @property
    def missing(self) -> list[Frame]:
        return [f for f in self.frames if f.sequence is None]


def select(chosen: Protocol, data: str | Path, sequences: list[str] | None = None, frames_step: int = 1) -> Selection:
    """The split's frames and where each is in DATA/<dataset> (a store ingest.json marks complete)."""
    store = complete_store(data, chosen.dataset, chosen.split)
    if frames_step < 1:
        raise UsageError("--frames-step must be at least 1")
    if sequences and chosen.split not in ("tum", "7scenes"):
        raise UsageError(f"--sequences picks tum and 7scenes test sequences; split {chosen.split} has a fixed list")
    table = frames_table(store)
    if chosen.split in ("eigen", "eigen_benchmark"):
        frames = _kitti_list(table, chosen.split)
    elif chosen.split == "nyu":
        frames = _nyu_list(table)
    elif chosen.split == "make3d":
        frames = _make3d_list(table)
    else:
        frames = _test_sequences(table, store, sequences, frames_step)
    return Selection(chosen, store, frames)


def complete_store(data: str | Path, dataset: str, split: str) -> Path:
    """DATA/<dataset>, refused unless ingest.json marks it complete."""
    store = Path(data).expanduser() / dataset
    if not (store / "ingest.json").is_file():
        raise InputError(store, f"no complete {dataset} store here (no ingest.json): split {split} needs "
                                f"`simvodis-data ingest {dataset} ... --out {data}`")
    return store


def frames_table(store: Path):
    """The store's frames.parquet: each stored frame's sequence, index, source image and split."""
    return pq.read_table(store / "frames.parquet", columns=["sequence", "frame", "source_rgb", "split"]).to_pandas()


def _kitti_list(table, split: str) -> list[Frame]:
    where = {}
    for seq, idx, src in zip(table["sequence"], table["frame"], table["source_rgb"]):
        where[(seq, int(Path(src).stem))] = int(idx)
    frames = []
    for row, line in enumerate(manifests.split_file(split, "test_files.txt").read_text().split("\n")):
        if not line.strip():
            continue
        folder, number, side = line.split()
        seq = f"{folder.rsplit('/', 1)[-1]}_image_0{SIDES[side]}"
        idx = where.get((seq, int(number)))
        frames.append(Frame(line.strip(), len(frames), seq if idx is not None else None, idx))
    return frames


def _nyu_list(table) -> list[Frame]:
    labeled = table[table["sequence"] == "labeled_test"]
    where = {src.rsplit("#", 1)[-1]: int(idx) for src, idx in zip(labeled["source_rgb"], labeled["frame"])}
    lines = [l.strip() for l in manifests.split_file("nyu", "test_indices.txt").read_text().splitlines() if l.strip()]
    return [Frame(f"labeled {n}", row, "labeled_test" if n in where else None, where.get(n)) for row, n in enumerate(lines)]


def _make3d_list(table) -> list[Frame]:
    test = table[table["sequence"] == "test134"].sort_values("frame")
    frames = [Frame(Path(src).name, row, "test134", int(idx))
              for row, (src, idx) in enumerate(zip(test["source_rgb"], test["frame"]))]
    # Test134 has no list file: the stored images are the list, and any of the 134 not stored is missing.
    return frames + [Frame(f"Test134 image {k + 1}", k, None, None) for k in range(len(frames), MAKE3D_TEST)]


def _test_sequences(table, store: Path, names: list[str] | None, step: int) -> list[Frame]:
    splits = table.groupby("sequence")["split"].agg(lambda s: sorted(set(s)))
    test = sorted(seq for seq, s in splits.items() if s == ["test"])
    for name in names or []:
        if name not in splits:
            raise InputError(store, f"no sequence {name!r} (test-split sequences: {', '.join(test) or 'none'})")
        if splits[name] != ["test"]:
            raise InputError(store, f"{name} is a {'/'.join(s for s in splits[name] if s != 'test')}-split sequence: "
                                    f"only test-split sequences are evaluated ({', '.join(test) or 'none here'})")
    chosen = names or test
    if not chosen:
        raise InputError(store, "holds no test-split sequence (ingest one with --split test)")
    frames = []
    for seq in chosen:
        for idx in sorted(table.loc[table["sequence"] == seq, "frame"])[::step]:
            frames.append(Frame(f"{seq} {int(idx)}", len(frames), seq, int(idx)))
    return frames


# --- ground truth -----------------------------------------------------------------------------------------


class Store:
    """Read access to one DATA/<dataset> store: frames, ground truth and each sequence's view. `truth` is the
    array that holds the split's ground truth; `protocol` (depth splits) how it is compared."""

    def __init__(self, path: Path, truth: str, split: str, protocol: Protocol | None = None):
        self.path, self.truth_array, self.split, self.protocol = path, truth, split, protocol
        self.root = zarr.open_group(str(self.path / "store.zarr"), mode="r")
        self._groups: dict[str, zarr.Group] = {}

    @classmethod
    def of(cls, selection: Selection) -> Store:
        """The store of a depth split's selection."""
        chosen = selection.protocol
        return cls(selection.store, chosen.truth, chosen.split, chosen)

    def group(self, sequence: str) -> zarr.Group:
        if sequence not in self._groups:
            g = self.root[sequence]
            if self.truth_array not in g:
                raise InputError(self.path / "store.zarr" / sequence,
                                 f"no {self.truth_array} array, the ground truth of split {self.split}"
                                 f"{_reingest_hint(self.truth_array)}")
            self._groups[sequence] = g
        return self._groups[sequence]

    def read(self, sequence: str, array: str, index) -> np.ndarray:
        return checked.read(self.group(sequence), array, index)

    def rgb(self, frame: Frame) -> np.ndarray:
        return self.read(frame.sequence, "rgb", frame.index)

    def truth(self, frame: Frame) -> np.ndarray:
        """Ground truth of the frame in metres (0 = unknown), on its own grid."""
        return read_depth(self.group(frame.sequence), frame.index, self.truth_array)

    def poses(self, sequence: str, frames: list[int]) -> np.ndarray:
        """Camera-to-world ground-truth poses (N, 4, 4) of the frames, NaN where unknown."""
        return self.read(sequence, "pose", np.asarray(frames))

    def valid(self, truth: np.ndarray) -> np.ndarray:
        p = self.protocol
        mask = truth > p.valid_min
        if p.valid_max is not None:
            mask &= truth < p.valid_max
        return mask


def _reingest_hint(array: str) -> str:
    if array == "depth_eigen":
        return " (stores ingested before the kitti adapter's version 2 lack it: ingest again with --overwrite)"
    if array == "depth_annotated":
        return " (unpack KITTI's data_depth_annotated proj_depth/groundtruth into the drive folders and ingest again)"
    return ""


def nyu_crop_mask(rows: np.ndarray, cols: np.ndarray, native_size: tuple[int, int]) -> np.ndarray:
    """Eigen's NYU crop on a grid whose pixels come from native rows `rows` and columns `cols` (scaled for
    a native size other than 640x480)."""
    W, H = native_size
    top, bottom = round(NYU_CROP[0] * H), round(NYU_CROP[1] * H)
    left, right = round(NYU_CROP[2] * W), round(NYU_CROP[3] * W)
    return ((rows >= top) & (rows < bottom))[:, None] & ((cols >= left) & (cols < right))[None, :]


# --- pose splits: the sequences `eval pose` evaluates ------------------------------------------------------

POSE_SPLITS = {"kitti": "kitti-odometry", "tum": "tum", "7scenes": "7scenes"}  # --split -> DATA/<dataset>
KITTI_SEQUENCES = ("09", "10")


@dataclass
class PoseSequence:
    """One sequence to evaluate: its frames in the store, their ground truth and how steps are labelled."""
    name: str  # as reported
    group: str  # the store's sequence
    frames: list[int]  # store indices of the N frames; the steps are frames[k] -> frames[k + 1]
    labels: list[int]  # per step, the frame number reported for the snippet starting there
    truth: np.ndarray  # (N, 4, 4) camera-to-world ground truth, NaN where unknown
    counts: dict
    given: np.ndarray | None = None  # (N - 1, 4, 4) predicted steps from a file


def pose_store(split: str, data: str | Path) -> Store:
    """The complete DATA/<dataset> store of a pose split, its ground truth the `pose` array."""
    if split not in POSE_SPLITS:
        raise UsageError(f"--split must be one of {', '.join(POSE_SPLITS)}, got {split!r}")
    return Store(complete_store(data, POSE_SPLITS[split], split), "pose", split)


def pose_sequences(store: Store, names: tuple[str, ...] | None, partial: bool, frames_step: int) -> list[PoseSequence]:
    """The sequences to evaluate, each with its ground truth read and checked. kitti: each odometry sequence's
    test list (default 09, 10); tum / 7scenes: every `frames_step`th stored frame of the named sequences."""
    table = frames_table(store.path)
    if store.split == "kitti":
        return [_kitti_sequence(store, table, seq, partial) for seq in names or KITTI_SEQUENCES]
    return _indoor_sequences(store, table, names, frames_step)


def _kitti_sequence(store: Store, table, seq: str, partial: bool) -> PoseSequence:
    """Camera 2 of odometry sequence `seq`: the steps k -> k+1 of its test list that are stored."""
    name = f"{seq}_image_2"
    rows = table[table["sequence"] == name]
    if rows.empty:
        raise InputError(store.path, f"no sequence {name} (ingest KITTI odometry sequence {seq}'s image_2)")
    where = {int(Path(src).stem): int(idx) for src, idx in zip(rows["source_rgb"], rows["frame"])}
    listed = [int(line.split()[1]) for line in
              manifests.split_file("odom", f"test_files_{seq}.txt").read_text().splitlines() if line.strip()]
    n = _steps_found(store.path, seq, listed, where, partial)
    frames = [where[f] for f in listed[:n]] + [where[listed[n - 1] + 1]]
    return PoseSequence(seq, name, frames, listed[:n], store.poses(name, frames), {"listed": len(listed), "evaluated": n})


def _steps_found(store: Path, seq: str, listed: list[int], where: dict[int, int], partial: bool) -> int:
    """How many of the list's steps k -> k+1 (a prefix of the list) have both frames stored."""
    n = 0
    while n < len(listed) and listed[n] in where and listed[n] + 1 in where:
        n += 1
    if n < len(listed) and not partial:
        raise InputError(store, f"sequence {seq}: {len(listed) - n} of the {len(listed)} steps of its test list are "
                                f"missing (first: frame {listed[n]} -> {listed[n] + 1}); pass --partial to evaluate "
                                f"the {n} found")
    if n < 2:
        raise InputError(store, f"sequence {seq}: {n} steps of its test list stored; pose evaluation needs 2 or more")
    return n


def _indoor_sequences(store: Store, table, names: tuple[str, ...] | None, step: int) -> list[PoseSequence]:
    """tum / 7scenes: every `step`th stored frame of each sequence. By default the test-split sequences (those
    `eval depth` evaluates); a sequence named with --sequences may be of any split (a held-out train sequence)."""
    if step < 1:
        raise UsageError("--frames-step must be at least 1")
    splits = table.groupby("sequence")["split"].agg(lambda s: sorted(set(s))).to_dict()
    test = sorted(seq for seq, s in splits.items() if s == ["test"])
    for name in names or ():
        if name not in splits:
            raise InputError(store.path, f"no sequence {name!r} (sequences: {', '.join(sorted(splits)) or 'none'})")
    chosen = list(names or test)
    if not chosen:
        raise InputError(store.path, "holds no test-split sequence (ingest one with --split test, or name sequences "
                                     "with --sequences)")
    found = []
    for name in chosen:
        frames = [int(f) for f in sorted(table.loc[table["sequence"] == name, "frame"])[::step]]
        if len(frames) < 3:
            raise InputError(store.path, f"sequence {name}: {len(frames)} frames (every {step}th); pose evaluation "
                                         "needs 3 or more")
        truth = store.poses(name, frames)
        known = int(np.isfinite(truth).all(axis=(1, 2)).sum())
        if known < 3:
            raise InputError(store.path / "store.zarr" / name, f"{known} of its {len(frames)} frames have a "
                                                               "ground-truth pose; pose evaluation needs 3 or more")
        counts = {"frames": len(frames), "with_pose": known, "frames_step": step, "split": "/".join(splits[name])}
        found.append(PoseSequence(name, name, frames, frames[:-1], truth, counts))
    return found
