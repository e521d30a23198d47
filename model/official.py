"""The official SimVODIS release and maskrcnn-benchmark's COCO Mask R-CNN, imported weight for weight.

* `import_simvodis(folder, out)`: a folder of encoder.pth, depth.pth and pose.pth as the official trainer
  writes them -> a checkpoint of this project (eval, infer, `train --init`) holding the whole network.
* `import_maskrcnn_benchmark(path, out)`: e2e_mask_rcnn_R_50_FPN_1x.pth -> a weights file for
  `train --maskrcnn-weights`.

What has to move (docs/MODEL.md has the table): maskrcnn-benchmark's module names become torchvision's
(`benchmark_key`); its 81 class rows (background + 80 contiguous ids) move to their COCO category ids of
torchvision's 91 (`to_coco_rows`), the ten unused ids scoring nothing; the stride of each ResNet stage's
first block, FrozenBatchNorm's eps and the anchors are semantics, not weights: the network is built with
encoder="maskrcnn-benchmark" (model/network.py), and the file's anchors are checked to be those it makes.
Every file is untrusted: loaded with weights_only, every key accounted for, every shape checked, one
InputError naming the file (and key) otherwise.
"""
from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import torch

from .checkpoint import MAX_SIDE, init_config
from .config import TrainConfig
from .network import ANCHOR_SIZES, ANCHOR_STRIDES, ENCODERS, IN_CHECKPOINT, ModelConfig, SimVODIS, build_maskrcnn, detectron_cell_anchors, weights_encoder
from ..core import durable
from ..core.errors import InputError, UsageError
from ..core.inputs import regular

ENCODER = "maskrcnn-benchmark"
INPUT_NORM = "simvodis"   # the official trainer's input (model/network.py, preprocess)
RELEASE_FILES = ("encoder.pth", "depth.pth", "pose.pth")
ENCODER_SCALARS = {"height": int, "width": int, "use_stereo": bool}
# COCO's category ids run 1..90 with these ten never used; maskrcnn-benchmark numbers the other 80 from 1 in order.
UNUSED_COCO_IDS = (12, 26, 29, 30, 45, 66, 68, 69, 71, 83)
COCO_IDS = tuple(i for i in range(1, 91) if i not in UNUSED_COCO_IDS)
BENCHMARK_CLASSES = 1 + len(COCO_IDS)   # 81 rows
TORCHVISION_CLASSES = 91
# (pattern, replacement) on keys without their "module." / "maskrcnn." prefix; the rest keep their names.
_RENAMES = (
    (r"^backbone\.body\.stem\.", "backbone.body."),
    (r"^backbone\.fpn\.fpn_inner(\d)\.", lambda m: f"backbone.fpn.inner_blocks.{int(m[1]) - 1}.0."),
    (r"^backbone\.fpn\.fpn_layer(\d)\.", lambda m: f"backbone.fpn.layer_blocks.{int(m[1]) - 1}.0."),
    (r"^rpn\.head\.conv\.", "rpn.head.conv.0.0."),
    (r"^roi_heads\.box\.feature_extractor\.", "roi_heads.box_head."),
    (r"^roi_heads\.box\.predictor\.", "roi_heads.box_predictor."),
    (r"^roi_heads\.mask\.feature_extractor\.mask_fcn(\d)\.", lambda m: f"roi_heads.mask_head.{int(m[1]) - 1}.0."),
    (r"^roi_heads\.mask\.predictor\.", "roi_heads.mask_predictor."),
)
ANCHORS = re.compile(r"^rpn\.anchor_generator\.cell_anchors\.(\d)$")
# Rows per class of each predictor tensor torchvision sizes by its class count.
CLASS_ROWS = {"roi_heads.box_predictor.cls_score.weight": 1, "roi_heads.box_predictor.cls_score.bias": 1,
              "roi_heads.box_predictor.bbox_pred.weight": 4, "roi_heads.box_predictor.bbox_pred.bias": 4,
              "roi_heads.mask_predictor.mask_fcn_logits.weight": 1,
              "roi_heads.mask_predictor.mask_fcn_logits.bias": 1}
NO_SCORE = "roi_heads.box_predictor.cls_score.bias"


def benchmark_key(key: str) -> str:
    """maskrcnn-benchmark's name of a Mask R-CNN tensor (prefix removed) -> torchvision's."""
    for pattern, replacement in _RENAMES:
        renamed, n = re.subn(pattern, replacement, key)
        if n:
            return renamed
    return key


def to_coco_rows(key: str, value: torch.Tensor) -> torch.Tensor:
    """A predictor tensor of 81 class rows (blocks of 4 for box deltas) -> 91, row j at its COCO id. The
    unused ids get zero weights, and their class score a bias of -inf: a softmax probability of exactly 0,
    so they are never detected and the other 81 keep maskrcnn-benchmark's probabilities."""
    per = CLASS_ROWS[key]
    out = value.new_zeros((TORCHVISION_CLASSES * per, *value.shape[1:]))
    if key == NO_SCORE:
        out.fill_(-math.inf)
    for j, coco in enumerate((0,) + COCO_IDS):
        out[coco * per:(coco + 1) * per] = value[j * per:(j + 1) * per]
    return out


def load_plain(path: Path) -> dict:
    """A .pth file of plain data only (no pickled code), or an InputError naming it."""
    if not path.exists():
        raise InputError(path, "no such file")
    regular(path, "weights file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch reports unpickling, truncation and zip errors with many types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(path, f"not a file of plain tensors ({first[:160]})") from None
    if not isinstance(state, dict):
        raise InputError(path, f"not a state dict (a {type(state).__name__})")
    return state


def maskrcnn_state(path: Path, tensors: dict, expected: dict, anchors: list) -> dict:
    """maskrcnn-benchmark's Mask R-CNN tensors (prefix removed) -> torchvision's state dict of the same
    network, each key and shape checked against `expected` (a torchvision state dict) and the anchor
    buffers against `anchors` (the ones the network uses)."""
    out, seen_anchors = {}, set()
    for key, value in tensors.items():
        if not torch.is_tensor(value) or not value.is_floating_point():
            what = f"a {value.dtype} tensor" if torch.is_tensor(value) else f"a {type(value).__name__}"
            raise InputError(path, f"{key}: {what}, expected a float tensor")
        _finite(path, key, value)
        found = ANCHORS.match(key)
        if found:
            level = int(found[1])
            if level >= len(anchors) or tuple(value.shape) != tuple(anchors[level].shape) \
                    or not torch.equal(value.float(), anchors[level]):
                raise InputError(path, f"{key}: not Detectron's anchors of sizes 32..512, ratios 0.5, 1, 2; "
                                       "another RPN configuration than e2e_mask_rcnn_R_50_FPN_1x")
            seen_anchors.add(level)
            continue
        name = benchmark_key(key)
        if name not in expected:
            raise InputError(path, f"{key}: unexpected key (not of maskrcnn-benchmark's Mask R-CNN R-50-FPN)")
        if name in CLASS_ROWS:
            if value.dim() == 0 or value.shape[0] != BENCHMARK_CLASSES * CLASS_ROWS[name]:
                raise InputError(path, f"{key}: shape {tuple(value.shape)}, expected {BENCHMARK_CLASSES} classes "
                                       f"({BENCHMARK_CLASSES * CLASS_ROWS[name]} rows)")
            value = to_coco_rows(name, value)
        if tuple(value.shape) != tuple(expected[name].shape):
            raise InputError(path, f"{key}: shape {tuple(value.shape)}, expected {tuple(expected[name].shape)}")
        out[name] = value.to(expected[name].dtype)
    missing = [k for k in expected if k not in out]
    if missing or len(seen_anchors) != len(anchors):
        what = missing[0] if missing else "rpn.anchor_generator.cell_anchors"
        raise InputError(path, f"missing {what} ({len(missing)} Mask R-CNN tensors missing)")
    return out


def _expected_maskrcnn() -> tuple[dict, list]:
    """The keys and shapes of the network the weights are for (built on the meta device: shapes without the
    cost of initialising 44 M parameters) and the anchors it uses."""
    with torch.device("meta"):
        model = build_maskrcnn("resnet50", pretrained=False, encoder=ENCODER)
    anchors = [detectron_cell_anchors(stride, size) for stride, size in zip(ANCHOR_STRIDES, ANCHOR_SIZES)]
    return model.state_dict(), anchors


def read_benchmark_coco(path: Path) -> dict:
    """maskrcnn-benchmark's COCO checkpoint {"model": {"module." + key: tensor}, "optimizer", ...} ->
    torchvision's state dict."""
    state = load_plain(path)
    model = state.get("model")
    if not isinstance(model, dict):
        hint = " (it looks like torchvision's own weights: give it to train --maskrcnn-weights as it is)" \
            if "backbone.body.conv1.weight" in state else ""
        raise InputError(path, f"not a maskrcnn-benchmark checkpoint: no 'model' state dict{hint}")
    stripped = {}
    for key, value in model.items():
        if not isinstance(key, str) or not key.startswith("module."):
            raise InputError(path, f"{key}: expected the 'module.' keys of a maskrcnn-benchmark training checkpoint")
        stripped[key[len("module."):]] = value
    return maskrcnn_state(path, stripped, *_expected_maskrcnn())


def import_maskrcnn_benchmark(path: str | Path, out: str | Path) -> dict:
    """Write the COCO checkpoint as a weights file for `train --maskrcnn-weights` (the network is then built
    with encoder="maskrcnn-benchmark"); returns a summary."""
    path, out = Path(path).expanduser(), Path(out).expanduser()
    _check_out(out, [path])
    weights = read_benchmark_coco(path)
    _save(out, {"maskrcnn": weights, "encoder": ENCODER, "input_norm": INPUT_NORM,
                              "source": f"maskrcnn-benchmark {path.name}"})
    return {"out": str(out), "tensors": len(weights)}


# -- the SimVODIS release --------------------------------------------------------------------------

def depth_key(key: str) -> str | None:
    """The official DepthDecoder's key -> ours under `depth.` (None: not one of its keys)."""
    found = re.match(r"^(conv|deconv|depth_pred)(\d?)\.(\d)\.(.+)$", key)
    if not found:
        return None
    kind, k, index, rest = found[1], found[2], int(found[3]), found[4]
    if kind == "conv" and k and index in (1, 2):       # conv1 is P6's lateral .. conv5 P2's
        return f"depth.lateral.{5 - int(k)}.{index}.{rest}"
    if kind == "deconv" and k and index in (2, 3):     # index 0 is its Upsample, done in our forward
        return f"depth.up.{int(k) - 1}.{index - 1}.{rest}"
    if kind == "depth_pred" and index == 1:
        return f"depth.head.1.{rest}" if not k else f"depth.extra.{int(k) - 1}.1.{rest}"
    return None


def pose_key(key: str) -> str | None:
    """The official PoseDecoder's key -> ours under `pose.` (None: not one of its keys). vo_conv1..3 are
    (conv, ReLU) pairs, vo_conv4 a bare conv; ours is one Sequential of conv, ReLU, ..., conv."""
    found = re.match(r"^vo_conv(?:([1-3])\.0|(4))\.(weight|bias)$", key)
    if not found:
        return None
    return f"pose.net.{2 * (int(found[1] or found[2]) - 1)}.{found[3]}"


def _branch(path: Path, state: dict, rename) -> dict:
    out = {}
    for key, value in state.items():
        name = rename(key) if isinstance(key, str) else None
        if name is None:
            raise InputError(path, f"{key}: unexpected key (not of the official {path.stem} decoder)")
        if not torch.is_tensor(value):
            raise InputError(path, f"{key}: not a tensor ({type(value).__name__})")
        want = torch.int64 if key.endswith("num_batches_tracked") else torch.float32  # what the trainer saves
        if value.dtype != want:
            raise InputError(path, f"{key}: a {value.dtype} tensor; the official trainer writes {want}")
        _finite(path, key, value)
        out[name] = value
    return out


def _finite(path: Path, key: str, value: torch.Tensor) -> None:
    """A trained weight is a number: NaN or inf in one is a damaged file (and every output would be NaN)."""
    if not bool(torch.isfinite(value).all()):
        raise InputError(path, f"{key}: holds NaN or infinite values; a trained network has none")


def _scalars(path: Path, state: dict) -> dict:
    values = {}
    for key, kind in ENCODER_SCALARS.items():
        value = state.get(key)
        if type(value) is not kind:
            raise InputError(path, f"{key}: expected the trainer's {kind.__name__}, got {value!r}")
        values[key] = value
    if not all(32 <= values[k] <= MAX_SIDE and values[k] % 32 == 0 for k in ("height", "width")):
        raise InputError(path, f"height {values['height']}, width {values['width']}: the official decoder "
                               f"needs sizes that are multiples of 32 from 32 to {MAX_SIDE}")
    return values


def _release_config(path: Path, depth: dict, pose: dict) -> ModelConfig:
    """The official trainer's network for these decoders: its pose kernels and scales are read off them."""
    for i in (0, 2, 4, 6):
        weight = pose.get(f"pose.net.{i}.weight")
        if weight is None or weight.dim() != 4:
            raise InputError(path, f"vo_conv{i // 2 + 1}: missing or not a conv weight")
    for i in (0, 2, 4, 6):  # the official PoseDecoder's convs are square and odd, 3 to 7 (released 7, 5, 5, 3)
        h, w = pose[f"pose.net.{i}.weight"].shape[-2:]
        if h != w or h % 2 == 0 or not 3 <= h <= 7:
            raise InputError(path, f"vo_conv{i // 2 + 1}: a {h}x{w} kernel; the official pose decoder has square, "
                                   "odd kernels of 3 to 7")
    kernels = tuple(int(pose[f"pose.net.{i}.weight"].shape[-1]) for i in (0, 2, 4, 6))
    scales = 4 if any(k.startswith("depth.extra.") for k in depth) else 1
    return ModelConfig(backbone="resnet50", pretrained=True, maskrcnn_weights=IN_CHECKPOINT, encoder=ENCODER,
                       input_norm=INPUT_NORM, pose_kernels=kernels, pose_level="p2", scales=scales)


def read_release(folder: Path) -> tuple[ModelConfig, dict, dict]:
    """(model config, our state dict, encoder scalars) of an official release folder."""
    if not folder.is_dir():
        raise InputError(folder, "no such folder (expected encoder.pth, depth.pth and pose.pth)")
    encoder, depth, pose = (load_plain(folder / name) for name in RELEASE_FILES)
    scalars = _scalars(folder / "encoder.pth", encoder)
    tensors = {}
    for key, value in encoder.items():
        if key in ENCODER_SCALARS:
            continue
        if not isinstance(key, str) or not key.startswith("maskrcnn."):
            raise InputError(folder / "encoder.pth", f"{key}: unexpected key (the trainer writes maskrcnn.* "
                                                     "tensors and height, width, use_stereo)")
        tensors[key[len("maskrcnn."):]] = value
    state = {"maskrcnn." + k: v for k, v in
             maskrcnn_state(folder / "encoder.pth", tensors, *_expected_maskrcnn()).items()}
    depth = _branch(folder / "depth.pth", depth, depth_key)
    pose = _branch(folder / "pose.pth", pose, pose_key)
    return _release_config(folder / "pose.pth", depth, pose), {**state, **depth, **pose}, scalars


def _load_strict(model: SimVODIS, state: dict, folder: Path) -> None:
    """Every tensor of the network from the release and every tensor of the release in the network (the
    release's tensors become the model's: `assign`)."""
    own = model.state_dict()
    for key, value in state.items():
        if key in own and tuple(value.shape) != tuple(own[key].shape):
            where = "encoder.pth" if key.startswith("maskrcnn.") else f"{key.split('.')[0]}.pth"
            raise InputError(folder / where, f"{key}: shape {tuple(value.shape)}, expected {tuple(own[key].shape)}")
    missing, unexpected = model.load_state_dict(state, strict=False, assign=True)
    if missing or unexpected:
        names = (missing or unexpected)[:3]
        raise InputError(folder, f"release does not fit the official network: {'missing' if missing else 'unexpected'} "
                                 f"{', '.join(names)}")


def _save(out: Path, body: dict) -> None:
    """Whole or absent (core/durable.py), so an interrupted import leaves no file that half loads."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = durable.temp_name(out)
    try:
        torch.save(body, tmp)
        durable.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _check_out(out: Path, sources: list[Path]) -> None:
    """--out is a file to write, and none of the files the import reads (it would replace its own source)."""
    if out.is_dir():
        raise UsageError(f"--out {out}: is a folder; give the file name to write")
    if out.exists() and any(p.exists() and out.samefile(p) for p in sources):
        raise UsageError(f"--out {out}: is a file this import reads; give another file name")


def import_simvodis(folder: str | Path, out: str | Path) -> dict:
    """Write an official release folder as a checkpoint of this project; returns a summary."""

    folder, out = Path(folder).expanduser(), Path(out).expanduser()
    _check_out(out, [folder / name for name in RELEASE_FILES])
    config, state, scalars = read_release(folder)
    with torch.device("meta"):  # every tensor comes from the release: nothing to initialise
        model = SimVODIS(config)
    _load_strict(model, state, folder)
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    train_config = TrainConfig(run_dir="", **{k: v for k, v in dataclasses.asdict(config).items() if k in fields})
    _save(out, {"model": model.state_dict(), "config": dataclasses.asdict(train_config),
                              "step": 0, "epoch": 0, "size": [scalars["width"], scalars["height"]],
                              "use_stereo": scalars["use_stereo"], "source": f"SimVODIS release {folder.name}"})
    return {"out": str(out), "tensors": len(state), "size": (scalars["width"], scalars["height"]),
            "config": config}


def network_fields(init: str | Path | None, maskrcnn_weights: str, encoder: str | None,
                   input_norm: str | None) -> dict:
    """The TrainConfig network fields `train` takes from --init, or else from --encoder / --input-norm, whose
    defaults follow the weights: a file from `import-weights maskrcnn-benchmark` says it is maskrcnn-benchmark's
    and is then fed the official trainer's input (as SimVODIS trained on it); torchvision's gets ImageNet's."""

    if init is not None:
        if encoder or input_norm:
            raise UsageError("--init takes the network from its checkpoint: leave out --encoder and --input-norm")
        return {**init_config(init), "init": str(Path(init).expanduser().resolve())}
    declared = weights_encoder(maskrcnn_weights)
    if encoder is not None and encoder not in ENCODERS:
        raise UsageError(f"--encoder must be one of {', '.join(ENCODERS)}, got {encoder!r}")
    if declared and encoder and encoder != declared:
        raise UsageError(f"--maskrcnn-weights {maskrcnn_weights} holds {declared} weights, not {encoder}'s")
    encoder = encoder or declared or "torchvision"
    return {"encoder": encoder, "input_norm": input_norm or (INPUT_NORM if encoder == ENCODER else "imagenet")}
