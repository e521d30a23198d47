"""SimVODIS: Mask R-CNN's FPN features shared by detection, a pose branch and a depth branch.

Input: uint8 frames (B, 3, 3, H, W) = [prev, centre, next], RGB, channels first.
The frozen Mask R-CNN backbone runs once on all 3B frames (upsampled 2x and normalised as its weights
expect: `input_norm`); its FPN levels P2..P6 feed
  * the pose branch: P2 of [centre, prev, next] concatenated -> 12 numbers -> two 6-DoF poses;
  * the depth branch: a decoder over P6..P2 of the centre frame -> sigmoid disparity;
  * Mask R-CNN's own RPN and ROI heads: detections of the centre frame.
Both branches (model/branches.py) are layer for layer those of the official SimVODIS code (docs/MODEL.md has
the table).
`encoder="maskrcnn-benchmark"` gives torchvision's Mask R-CNN the semantics of maskrcnn-benchmark's
(stride in the 1x1 conv, FrozenBatchNorm without eps, Detectron's anchors), so its weights
(model/official.py) compute what they computed there.
"""
from __future__ import annotations

import functools
import os
from collections import OrderedDict

import numpy as np

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.models.detection import MaskRCNN, MaskRCNN_ResNet50_FPN_Weights
from torchvision.models.detection.backbone_utils import resnet_fpn_backbone
from torchvision.models.detection.image_list import ImageList
from torchvision.ops.misc import FrozenBatchNorm2d

from .branches import DepthBranch, PoseBranch, no_autocast
from .config import ENCODERS, INPUT_NORMS, ModelConfig
from .geometry import disp_to_depth, transformation_from_parameters
from ..core.errors import MissingInput, UsageError

COCO_URL = MaskRCNN_ResNet50_FPN_Weights.COCO_V1.url
# maskrcnn-benchmark's INPUT.PIXEL_MEAN (BGR order, 0..255 scale; PIXEL_STD is 1).
CAFFE_BGR_MEAN = (102.9801, 115.9465, 122.7717)
IN_CHECKPOINT = "checkpoint"  # maskrcnn_weights: the Mask R-CNN's weights travel inside the checkpoint
ANCHOR_STRIDES, ANCHOR_SIZES = (4, 8, 16, 32, 64), (32, 64, 128, 256, 512)  # both libraries' FPN RPN


def coco_weights_path() -> str:
    return os.path.join(torch.hub.get_dir(), "checkpoints", os.path.basename(COCO_URL))


def _load_state_dict(path: str) -> dict:
    if not os.path.isfile(path):
        raise MissingInput(
            "",
            f"Mask R-CNN weights not found at {path}. Download them on a machine with internet:\n"
            f"  python -c \"import torchvision; torchvision.models.detection.maskrcnn_resnet50_fpn("
            f"weights='COCO_V1')\"\n"
            f"(or: curl -L {COCO_URL} -o {coco_weights_path()}), then copy the file to\n"
            f"{coco_weights_path()} or pass its path as maskrcnn_weights.\n"
            f"For random weights (tests only) set pretrained=False.")
    return torch.load(path, map_location="cpu", weights_only=True)


def detectron_cell_anchors(stride: int, size: int, ratios=(0.5, 1.0, 2.0)) -> torch.Tensor:
    """Detectron's base anchors of one FPN level (the +1 pixel convention: a box [x1, x2] is x2 - x1 + 1
    wide, centred on the stride cell's centre (stride - 1) / 2), in the order of the ratios (h / w)."""
    centre = (stride - 1) / 2.0
    ratios = np.asarray(ratios, dtype=np.float64)
    ws = np.round(np.sqrt(stride * stride / ratios))   # np.round rounds half to even, as Detectron does
    hs = np.round(ws * ratios)
    ws, hs = ws * (size / stride), hs * (size / stride)
    boxes = np.stack([centre - (ws - 1) / 2, centre - (hs - 1) / 2, centre + (ws - 1) / 2, centre + (hs - 1) / 2], 1)
    return torch.from_numpy(boxes).float()


def _benchmark_semantics(model: MaskRCNN) -> None:
    """maskrcnn-benchmark's R-50 (RESNETS.STRIDE_IN_1X1): each stage's first block strides in its 1x1 conv,
    torchvision's in its 3x3; the output sizes are the same, so only the strides move. Its RPN uses
    Detectron's anchors (sizes 32..512 on strides 4..64), not torchvision's zero-centred ones."""
    body = model.backbone.body
    for name in ("layer2", "layer3", "layer4"):
        first = getattr(body, name)[0]
        first.conv1.stride, first.conv2.stride = first.conv2.stride, (1, 1)
    model.rpn.anchor_generator.cell_anchors = [
        detectron_cell_anchors(stride, size) for stride, size in zip(ANCHOR_STRIDES, ANCHOR_SIZES)]


def build_maskrcnn(backbone: str = "resnet50", pretrained: bool = True,
                   weights: str = "coco", encoder: str = "torchvision", encoder_norm: str = "frozen") -> MaskRCNN:
    """Mask R-CNN with FrozenBatchNorm (the layout of torchvision's COCO checkpoint); with
    encoder="maskrcnn-benchmark" it computes as maskrcnn-benchmark's model of the same weights.
    encoder_norm="batch" puts trainable BatchNorm2d in the backbone instead: random FrozenBatchNorm is the identity,
    and a ResNet trained from scratch without normalisation diverges at learning rates that train it in minutes
    (benchmarks/RESULTS.md, Learning)."""
    if encoder not in ENCODERS:
        raise UsageError(f"encoder must be one of {', '.join(ENCODERS)}, got {encoder!r}")
    if encoder_norm not in ("frozen", "batch"):
        raise UsageError(f"encoder_norm must be frozen or batch, got {encoder_norm!r}")
    if encoder_norm == "batch" and (pretrained or encoder != "torchvision"):
        raise UsageError("encoder_norm 'batch' is for a backbone trained from random weights (pretrained=False): "
                         "pretrained Mask R-CNN weights carry frozen statistics")
    state = None
    if pretrained and weights != IN_CHECKPOINT:  # read first: a file that does not fit costs no network build
        if weights == "coco":
            if backbone != "resnet50":
                raise UsageError("torchvision's COCO Mask R-CNN weights exist only for resnet50; "
                                 "pass a state-dict path or pretrained=False")
            weights = coco_weights_path()
        state = _weights_for(_load_state_dict(weights), weights, encoder)
    # maskrcnn-benchmark's FrozenBatchNorm divides by sqrt(running_var) with no eps.
    norm = functools.partial(FrozenBatchNorm2d, eps=0.0) if encoder == "maskrcnn-benchmark" else FrozenBatchNorm2d
    norm = nn.BatchNorm2d if encoder_norm == "batch" else norm
    fpn = resnet_fpn_backbone(backbone_name=backbone, weights=None, norm_layer=norm, trainable_layers=5)
    model = MaskRCNN(fpn, num_classes=91)
    if encoder == "maskrcnn-benchmark":
        _benchmark_semantics(model)
    if state is not None:
        model.load_state_dict(state)
    return model


def _weights_for(state: dict, path: str, encoder: str) -> dict:
    """The state dict of a weights file; one written by `import-weights maskrcnn-benchmark` says whose
    semantics it has (model/official.py), and only a network of those semantics may load it."""
    if "maskrcnn" not in state or "encoder" not in state:
        return state  # a plain torchvision state dict
    if state["encoder"] != encoder:
        raise UsageError(f"{path} holds {state['encoder']} weights; build the network with "
                         f"encoder={state['encoder']!r} (train: --encoder {state['encoder']})")
    return state["maskrcnn"]


def fold_frozen_norms(module: nn.Module) -> int:
    """Fold each FrozenBatchNorm2d that follows a bias-free Conv2d (a ResNet's convK/bnK, a downsample's [conv, bn])
    into the conv: the conv gets the norm's scale in its weights and its shift as bias, the norm becomes Identity.
    The same function to float rounding, one memory pass fewer per norm, and under bf16 autocast no fp32 buffers
    that promote the activations to fp32. Changes the state dict's keys: only for a network whose frozen weights
    are never saved or loaded again. Returns the number of norms folded."""
    folded = 0
    for parent in list(module.modules()):
        children = dict(parent.named_children())
        for name, norm in children.items():
            if not isinstance(norm, FrozenBatchNorm2d):
                continue
            conv_name = ("conv" + name[2:] if name.startswith("bn") else
                         str(int(name) - 1) if isinstance(parent, nn.Sequential) and name.isdigit() else None)
            conv = children.get(conv_name) if conv_name is not None else None
            if not isinstance(conv, nn.Conv2d) or conv.bias is not None:
                continue
            setattr(parent, conv_name, _folded(conv, norm))
            setattr(parent, name, nn.Identity())
            folded += 1
    return folded


@torch.no_grad()
def _folded(conv: nn.Conv2d, norm: FrozenBatchNorm2d) -> nn.Conv2d:
    # FrozenBatchNorm2d: y = x * w / sqrt(var + eps) + (b - mean * w / sqrt(var + eps)); in float64, then rounded once.
    scale = norm.weight.double() * (norm.running_var.double() + norm.eps).rsqrt()
    shift = norm.bias.double() - norm.running_mean.double() * scale
    out = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                    conv.dilation, conv.groups, bias=True, padding_mode=conv.padding_mode,
                    device=conv.weight.device, dtype=conv.weight.dtype)
    out.weight.copy_(conv.weight.double() * scale.view(-1, 1, 1, 1))
    out.bias.copy_(shift)
    return out.requires_grad_(conv.weight.requires_grad)


def weights_encoder(path: str) -> str | None:
    """The semantics a weights file declares (None: a plain state dict, torchvision's)."""
    if path in ("coco", IN_CHECKPOINT) or not os.path.isfile(path):
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:  # not loadable: building the network from it says why, as for any weights file
        return None
    return state.get("encoder") if isinstance(state, dict) and "maskrcnn" in state else None


def set_bn_momentum(model: nn.Module, momentum: float) -> int:
    """Give every trainable BatchNorm of `model` this running-statistics momentum; returns how many it changed."""
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    for m in norms:
        m.momentum = momentum
    return len(norms)


def _pil_bilinear(x: torch.Tensor, scale: float) -> torch.Tensor:
    """Bilinear upsampling of 0..255 images as PIL's Image.resize does it on uint8 (the official
    trainer's transforms.Resize): a pass along the width, rounded to integers, then along the height,
    rounded again. Its triangle weights for upsampling are align_corners=False's."""
    h, w = x.shape[-2:]
    size = (round(h * scale), round(w * scale))
    x = torch.floor(F.interpolate(x, size=(h, size[1]), mode="bilinear", align_corners=False) + 0.5)
    return torch.floor(F.interpolate(x, size=size, mode="bilinear", align_corners=False) + 0.5).clamp_(0, 255)


class SimVODIS(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.pose_level not in ("p2", "p3"):
            raise UsageError("pose_level must be 'p2' or 'p3'")
        if cfg.scales not in (1, 4):
            raise UsageError("scales must be 1 or 4")
        if cfg.input_norm not in INPUT_NORMS:
            raise UsageError(f"input_norm must be one of {', '.join(INPUT_NORMS)}, got {cfg.input_norm!r}")
        self.cfg = cfg
        if cfg.encoder_norm == "batch" and not cfg.finetune_encoder:
            raise UsageError("encoder_norm 'batch' trains the backbone's normalisation: it needs finetune_encoder")
        self.maskrcnn = build_maskrcnn(cfg.backbone, cfg.pretrained, cfg.maskrcnn_weights, cfg.encoder,
                                       cfg.encoder_norm)
        self.maskrcnn.requires_grad_(False)
        if cfg.finetune_encoder:
            self.maskrcnn.backbone.requires_grad_(True)
        channels = self.maskrcnn.backbone.out_channels
        self.pose = PoseBranch(cfg.pose_kernels, channels)
        self.depth = DepthBranch(channels, cfg.scales)
        if cfg.input_norm == "imagenet":
            mean, std = self.maskrcnn.transform.image_mean, self.maskrcnn.transform.image_std
        else:
            mean, std = CAFFE_BGR_MEAN, (1.0, 1.0, 1.0)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        self.train()

    def train(self, mode: bool = True):
        super().train(mode)
        # RPN/ROI heads are never trained here (no box targets); the backbone only if fine-tuned.
        self.maskrcnn.eval()
        if self.cfg.finetune_encoder:
            self.maskrcnn.backbone.train(mode)
        return self

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (..., 3, H, W) -> normalised float (N, 3, sH, sW), leading dimensions flattened in order.
        imagenet: RGB on [0, 1], torchvision's mean/std. simvodis: the official trainer's input, RGB on
        0..255 with the BGR means subtracted channel by channel (its "to_bgr" only multiplies by 255),
        upsampled as PIL does it on uint8. bgr255: maskrcnn-benchmark's own, the channels flipped to BGR."""
        x = frames.reshape(-1, *frames.shape[-3:]).float()
        if self.cfg.input_norm == "imagenet":
            x = F.interpolate(x / 255.0, scale_factor=self.cfg.upsample, mode="bilinear", align_corners=False)
            return (x - self.mean) / self.std
        x = _pil_bilinear(x, self.cfg.upsample)
        if self.cfg.input_norm == "bgr255":
            x = x.flip(1)
        return x - self.mean

    def encode_frames(self, frames: torch.Tensor) -> tuple[OrderedDict, torch.Tensor]:
        """The frozen backbone on single frames: uint8 (N, 3, H, W) -> FPN levels (N, C, h, w) and the
        network's input images. Inference encodes each frame once and builds triplets from these."""
        images = self.preprocess(frames)
        with torch.set_grad_enabled(self.cfg.finetune_encoder and torch.is_grad_enabled()):
            feats = self.maskrcnn.backbone(images)
        return feats, images

    def encode(self, frames: torch.Tensor) -> tuple[OrderedDict, torch.Tensor]:
        """One backbone call for all 3B frames; features reshaped to (B, 3, C, h, w)."""
        feats, images = self.encode_frames(frames)
        b = frames.shape[0]
        return OrderedDict((k, v.view(b, 3, *v.shape[1:])) for k, v in feats.items()), images

    def predict_pose(self, feats: dict) -> dict[str, torch.Tensor]:
        level = feats["0" if self.cfg.pose_level == "p2" else "1"]
        stacked = torch.cat([level[:, 1], level[:, 0], level[:, 2]], 1)  # [centre, prev, next]
        axisangle, translation = self.pose(stacked)
        with no_autocast(stacked.device):  # keep rotations in float32
            T = transformation_from_parameters(axisangle.float(), translation.float())
        return {"axisangle": axisangle, "translation": translation, "T": T}

    def predict_depth(self, feats: dict, size: tuple[int, int]) -> dict[str, object]:
        """Depth of the centre frame of triplet features (B, 3, C, h, w)."""
        return self.depth_of_frames({k: v[:, 1] for k, v in feats.items()}, size)

    def depth_of_frames(self, frame_feats: dict, size: tuple[int, int]) -> dict[str, object]:
        """Depth needs only the frame itself: FPN levels (N, C, h, w) -> disp (list) and depth (N, 1, H, W)."""
        disps = self.depth(frame_feats, size)
        _, depth = disp_to_depth(disps[0].float(), self.cfg.min_depth, self.cfg.max_depth)
        return {"disp": disps, "depth": depth}

    @torch.no_grad()
    def detect(self, feats: dict, images: torch.Tensor, size: tuple[int, int]) -> list[dict]:
        """Centre-frame detections from the shared FPN features, boxes/masks in frame pixels."""
        b = feats["0"].shape[0]
        centre = {k: v[:, 1] for k, v in feats.items()}
        return self.detect_frames(centre, images.view(b, 3, *images.shape[1:])[:, 1], size)

    @torch.no_grad()
    def detect_frames(self, frame_feats: dict, images: torch.Tensor, size: tuple[int, int]) -> list[dict]:
        """Detections need only the frame itself: FPN levels (N, C, h, w) and the network's input images
        (N, 3, sH, sW) from `encode_frames` -> N dicts (boxes, labels, scores, masks) in H x W frame pixels."""
        image_list = ImageList(images, [tuple(images.shape[-2:])] * images.shape[0])
        proposals, _ = self.maskrcnn.rpn(image_list, frame_feats)
        dets, _ = self.maskrcnn.roi_heads(frame_feats, proposals, image_list.image_sizes)
        return self.maskrcnn.transform.postprocess(dets, image_list.image_sizes, [size] * images.shape[0])

    def forward(self, frames: torch.Tensor, detect: bool = True) -> dict[str, object]:
        """frames uint8 (B, 3, 3, H, W) -> dict with
        disp: list of (B, 1, h, w) sigmoid disparities (full resolution first),
        depth: (B, 1, H, W) metres, axisangle/translation: (B, 2, 3),
        T: (B, 2, 4, 4) float32 = [T_prev_centre, T_next_centre] (centre-camera points into the
        source camera), detections: list of B dicts (boxes, labels, scores, masks) or None."""
        size = tuple(frames.shape[-2:])
        feats, images = self.encode(frames)
        out: dict[str, object] = {}
        out.update(self.predict_pose(feats))
        out.update(self.predict_depth(feats, size))
        out["detections"] = self.detect(feats, images, size) if detect else None
        return out


def place(core: SimVODIS, device: torch.device, fold: bool) -> None:
    """`core` moved to `device`. On a GPU (docs/MODEL.md, "On a GPU") first, where `fold`, without FrozenBatchNorm
    passes, whose fp32 buffers also turn bf16 activations into fp32, and in NHWC for the tensor cores. The CPU
    keeps the network as built."""
    if device.type == "cuda":
        if fold:
            fold_frozen_norms(core.maskrcnn.backbone.body)
        core.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    core.to(device)
