"""The 2D3D-MatchNet triplet network (paper Sec. III-B) and its loss.

Three branches: an image branch ``G`` that maps an image patch to a descriptor, and two point-cloud
branches ``F`` with shared weights (here ONE module, applied to both the positive and the negative
volume) that map a local volume to a descriptor in the same ``D``-dimensional space.

Image branch (as in the authors' released code)
    VGG16 conv1_1 ... conv4_3: ten 3x3 'same' convolutions with ReLU (no batch norm by default),
    2x2 max pooling after blocks 1, 2 and 3 only (128x128 in -> 16x16x512), global average pooling
    -> 512, FC 512 + ReLU, FC D, L2 normalisation. :meth:`ImageBranch.preprocess` turns uint8 RGB
    patches into network input inside the model: bicubic resize to ``patch_size`` (antialiased when
    shrinking), then the authors' caffe convention (RGB -> BGR, ImageNet means subtracted, no /255)
    or, once torchvision-format ImageNet weights are loaded (:func:`load_vgg16_weights`),
    torchvision's (RGB / 255, ImageNet mean / std). ``ModelConfig.input_norm`` records which.

Point branch
    PointNet (classification trunk): 3x3 input T-Net, shared MLP 64-64, 64x64 feature T-Net, shared
    MLP 64-128-1024, max pool, FC 512, dropout (keep 0.7), FC 256, dropout, FC D, L2. No batch norm,
    no T-Net orthogonality loss (the authors used none).

    Padding: the authors zero-padded volumes with fewer than ``num_points`` points. Zero rows are not
    harmless (after jitter they become a spurious blob of points at the keypoint), so this kit
    **repeat-pads**: rows that are exactly ``(0, 0, 0)`` are replaced by copies of the volume's real
    points (:func:`fill_zero_padding`). Max pooling ignores duplicates, so the descriptor of a padded
    volume equals the descriptor of its real points alone (``pad_mode="zero"`` keeps the authors'
    behaviour).

Loss (paper Eq. 1)
    ``soft_margin_triplet_loss(d_pos, d_neg, alpha=5)`` = mean ln(1 + exp(alpha (d_pos - d_neg))),
    computed as a softplus, with ``d`` the (non-squared) Euclidean distance between L2-normalised
    descriptors (:func:`euclidean_distance`, with a finite gradient at 0). In-batch hardest-negative
    mining (:func:`hardest_negative_distances`) and every in-batch negative (:func:`all_negative_terms`)
    are options beyond the paper.

Presets (``mmn.configs.get("model", name)``): ``paper`` (the exact configuration), ``cpu`` (the students' default, sized
by ``benchmarks/bench_train.py`` to train in minutes on 2 CPU cores)
and ``tiny`` (CI). Each states in ``differs_from_paper`` how it departs from the paper.

``python -m mmn.network --model-preset cpu`` prints parameter counts and the shapes through both branches.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from . import configs
from .configs import Config
from .errors import CheckpointError, ConfigError, DataFormatError, MissingFileError
from .precision import autocast, resolve_precision
from .utils import progress as progress_bar


# ImageNet statistics. Caffe VGG: BGR means on the 0-255 scale; torchvision: RGB on the 0-1 scale.
CAFFE_BGR_MEAN = (103.939, 116.779, 123.68)
TORCHVISION_RGB_MEAN = (0.485, 0.456, 0.406)
TORCHVISION_RGB_STD = (0.229, 0.224, 0.225)

# VGG16 conv1_1..conv4_3: (name, output channels at width 1); a 2x2 max pool follows blocks 1-3.
VGG_CONVS = [("conv1_1", 64), ("conv1_2", 64),
             ("conv2_1", 128), ("conv2_2", 128),
             ("conv3_1", 256), ("conv3_2", 256), ("conv3_3", 256),
             ("conv4_1", 512), ("conv4_2", 512), ("conv4_3", 512)]
VGG_BLOCK_ENDS = {"conv1_2": "pool1", "conv2_2": "pool2", "conv3_3": "pool3"}
# Index of each conv in torchvision's ``vgg16().features`` (ReLUs and pools sit in between).
TORCHVISION_VGG16_INDEX = {"conv1_1": 0, "conv1_2": 2, "conv2_1": 5, "conv2_2": 7, "conv3_1": 10,
                           "conv3_2": 12, "conv3_3": 14, "conv4_1": 17, "conv4_2": 19, "conv4_3": 21}

INPUT_NORMS = ("caffe", "torchvision")
PAD_MODES = ("repeat", "zero")
DESCRIPTOR_DIMS = (64, 128, 256)  # the paper's; others are allowed (a warning-free ConfigError if < 1)


# ------------------------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class ModelConfig(Config):
    """Everything that defines the architecture (stored in every checkpoint as a plain dict)."""

    descriptor_dim: int = 128          # D (paper: 64, 128, 256)
    patch_size: int = 128              # image branch input side (patches arrive 128x128 and are resized)
    num_points: int = 1024             # points per volume fed to PointNet
    image_width: float = 1.0           # VGG channel multiplier (1 = 64-128-256-512)
    point_width: float = 1.0           # PointNet per-point channel multiplier (1 = 64-64-64-128-1024)
    input_tnet: bool = True            # 3x3 input transform net
    feature_tnet: bool = True          # 64x64 feature transform net
    batch_norm: bool = False           # the authors used none
    dropout: float = 0.3               # drop probability in the PointNet head (authors: keep 0.7)
    input_norm: str = "caffe"          # "caffe" (authors) or "torchvision" (set when loading its weights)
    pad_mode: str = "repeat"           # how zero-padded rows are treated, see the module docstring
    image_weights: str | None = None   # informational: where conv1-4 weights came from (None = scratch)
    preset: str = "custom"
    differs_from_paper: str = ""

    def validate(self):
        if int(self.descriptor_dim) < 1:
            raise ConfigError(f"descriptor_dim must be >= 1, got {self.descriptor_dim}")
        if self.patch_size < 16 or self.patch_size % 8:
            raise ConfigError(f"patch_size must be a multiple of 8 and >= 16 (three 2x2 pools), "
                              f"got {self.patch_size}")
        if self.num_points < 1:
            raise ConfigError(f"num_points must be >= 1, got {self.num_points}")
        for name in ("image_width", "point_width"):
            if not 0 < getattr(self, name) <= 4:
                raise ConfigError(f"{name} must be in (0, 4], got {getattr(self, name)}")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"dropout is a drop probability in [0, 1), got {self.dropout}")
        if self.input_norm not in INPUT_NORMS:
            raise ConfigError(f"input_norm must be one of {INPUT_NORMS}, got {self.input_norm!r}")
        if self.pad_mode not in PAD_MODES:
            raise ConfigError(f"pad_mode must be one of {PAD_MODES}, got {self.pad_mode!r}")


_PRESETS = {
    "paper": ModelConfig(
        preset="paper",
        differs_from_paper=(
            "none in the architecture (128x128 patches, 1024 points, full width, both T-Nets, no batch "
            "norm, D=128). Zero-padded rows are repeat-padded instead of fed as points at the keypoint "
            "(pad_mode='zero' restores that). Load ImageNet VGG16 weights with --vgg-weights as the "
            "paper did; without them the image branch starts from scratch.")),
    # Chosen by measurement on 2 cores (benchmarks/bench_train.py; the README's "Measured choices").
    "cpu": ModelConfig(
        patch_size=64, num_points=256, image_width=0.5, point_width=0.5,
        input_tnet=True, feature_tnet=True, batch_norm=True,
        preset="cpu",
        differs_from_paper=(
            "64x64 patches instead of 128x128 (the dataset's 128x128 patches are resized inside the "
            "model), VGG channels halved (32-64-128-256, so GAP gives 256 instead of 512), 256 points "
            "per volume instead of 1024 and PointNet per-point channels halved (32-32 | 32-64-512, "
            "T-Nets likewise, feature T-Net 32x32); batch norm after every convolution and hidden "
            "FC layer (the paper had none but started from ImageNet weights: from scratch without "
            "batch norm the descriptors stay collapsed and recall stays at chance); same layers, "
            "pools, heads (FC 512, FC 512-256, D=128), T-Nets and L2 as the paper. Trained from "
            "scratch with a larger learning rate (the train preset of the same name).")),
    "tiny": ModelConfig(
        descriptor_dim=64, patch_size=32, num_points=128, image_width=0.25, point_width=0.25,
        input_tnet=False, feature_tnet=False, batch_norm=True,
        preset="tiny",
        differs_from_paper=(
            "for CI only: 32x32 patches, VGG channels quartered (16-32-64-128), 128 points, PointNet "
            "per-point channels quartered, no T-Nets, batch norm (as the cpu preset), D=64.")),
}


for _name, _cfg in _PRESETS.items():
    configs.register("model", _name, _cfg, _cfg.differs_from_paper.split(".")[0])


def _channels(c: int, width: float) -> int:
    return max(1, int(round(c * width)))


def _init_relu_linear(layer: nn.Linear) -> None:
    # He initialisation: a 10-conv / 5-layer ReLU stack without batch norm trains from scratch only
    # when the signal does not shrink layer by layer (PyTorch's default init shrinks it).
    nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
    nn.init.zeros_(layer.bias)


# ------------------------------------------------------------------------------------- image branch
class ImageBranch(nn.Module):
    """G(x_I): VGG16 conv1-conv4, global average pooling, FC 512 + ReLU, FC D, L2."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.patch_size = config.patch_size
        self.input_norm = config.input_norm
        convs: dict[str, nn.Module] = {}
        norms: dict[str, nn.Module] = {}
        c_in = 3
        for name, c in VGG_CONVS:
            c_out = _channels(c, config.image_width)
            conv = nn.Conv2d(c_in, c_out, 3, padding=1, bias=not config.batch_norm)
            # torchvision's VGG initialisation (He, fan_out).
            nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
            if conv.bias is not None:
                nn.init.zeros_(conv.bias)
            convs[name] = conv
            if config.batch_norm:
                norms[name] = nn.BatchNorm2d(c_out)
            c_in = c_out
        self.convs = nn.ModuleDict(convs)
        self.conv_norms = nn.ModuleDict(norms) if config.batch_norm else None
        self.feature_dim = c_in
        self.fc1 = nn.Linear(c_in, 512)
        self.fc1_bn = nn.BatchNorm1d(512) if config.batch_norm else None
        self.fc2 = nn.Linear(512, config.descriptor_dim)
        _init_relu_linear(self.fc1)
        nn.init.xavier_uniform_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)
        self.register_buffer("caffe_mean", torch.tensor(CAFFE_BGR_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("tv_mean", torch.tensor(TORCHVISION_RGB_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("tv_std", torch.tensor(TORCHVISION_RGB_STD).view(1, 3, 1, 1), persistent=False)

    def preprocess(self, patches: torch.Tensor) -> torch.Tensor:
        """uint8 (or 0-255 float) RGB patches (B, 3, H, W) -> normalised float input (B, 3, S, S)."""
        if patches.ndim != 4 or patches.shape[1] != 3:
            raise DataFormatError(f"image patches must be (B, 3, H, W) RGB, got shape {tuple(patches.shape)}")
        x = patches.to(device=self.caffe_mean.device, dtype=torch.float32)
        size = self.patch_size
        if x.shape[-2:] != (size, size):
            shrink = x.shape[-1] > size or x.shape[-2] > size
            x = F.interpolate(x, size=(size, size), mode="bicubic", align_corners=False,
                              antialias=shrink).clamp_(0.0, 255.0)
        if self.input_norm == "caffe":
            return x.flip(1) - self.caffe_mean           # RGB -> BGR, 0-255 scale, means subtracted
        return (x / 255.0 - self.tv_mean) / self.tv_std  # torchvision: RGB, 0-1, mean/std

    def forward(self, patches: torch.Tensor, trace: list | None = None) -> torch.Tensor:
        x = self.preprocess(patches)
        _trace(trace, "input (preprocessed)", x)
        for name, conv in self.convs.items():
            x = conv(x)
            if self.conv_norms is not None:
                x = self.conv_norms[name](x)
            x = F.relu(x)
            _trace(trace, f"{name} ({conv.in_channels}->{conv.out_channels}) + relu", x)
            pool = VGG_BLOCK_ENDS.get(name)
            if pool:
                x = F.max_pool2d(x, 2)
                _trace(trace, f"{pool} (2x2 max)", x)
        x = x.mean(dim=(2, 3))
        _trace(trace, "global average pool", x)
        x = self.fc1(x)
        if self.fc1_bn is not None:
            x = self.fc1_bn(x)
        x = F.relu(x)
        _trace(trace, "fc1 + relu", x)
        x = self.fc2(x)
        _trace(trace, "fc2", x)
        x = F.normalize(x, dim=1)
        _trace(trace, "l2 normalise", x)
        return x


# ------------------------------------------------------------------------------------- point branch
class SharedMLP(nn.Module):
    """Per-point fully connected layers with ReLU (PointNet's 1x1 convolutions), on (B, N, C)."""

    def __init__(self, channels: list[int], batch_norm: bool, prefix: str):
        super().__init__()
        self.prefix = prefix
        self.layers = nn.ModuleList()
        self.norms = nn.ModuleList() if batch_norm else None
        for c_in, c_out in zip(channels[:-1], channels[1:]):
            layer = nn.Linear(c_in, c_out)
            _init_relu_linear(layer)
            self.layers.append(layer)
            if batch_norm:
                self.norms.append(nn.BatchNorm1d(c_out))

    def forward(self, x: torch.Tensor, trace: list | None = None, first_index: int = 1) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if self.norms is not None:
                b, n, c = x.shape
                x = self.norms[i](x.reshape(b * n, c)).reshape(b, n, c)
            x = F.relu(x)
            _trace(trace, f"{self.prefix}{first_index + i} ({layer.in_features}->{layer.out_features})", x)
        return x


class TNet(nn.Module):
    """PointNet transform net: shared MLP 64-128-1024, max pool, FC 512, FC 256, FC k*k (init identity)."""

    def __init__(self, k: int, width: float, batch_norm: bool):
        super().__init__()
        self.k = k
        self.mlp = SharedMLP([k, _channels(64, width), _channels(128, width), _channels(1024, width)],
                             batch_norm, prefix="mlp")
        self.fc1 = nn.Linear(_channels(1024, width), 512)
        self.fc2 = nn.Linear(512, 256)
        _init_relu_linear(self.fc1)
        _init_relu_linear(self.fc2)
        self.bn1 = nn.BatchNorm1d(512) if batch_norm else None
        self.bn2 = nn.BatchNorm1d(256) if batch_norm else None
        # Starts as the identity transform, as in PointNet.
        self.transform = nn.Linear(256, k * k)
        nn.init.zeros_(self.transform.weight)
        with torch.no_grad():
            self.transform.bias.copy_(torch.eye(k).flatten())

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, k) -> (B, k, k)
        f = self.mlp(x).amax(dim=1)
        f = self.fc1(f)
        f = F.relu(self.bn1(f) if self.bn1 is not None else f)
        f = self.fc2(f)
        f = F.relu(self.bn2(f) if self.bn2 is not None else f)
        return self.transform(f).view(-1, self.k, self.k)


def fill_zero_padding(points: torch.Tensor) -> torch.Tensor:
    """Replace all-zero rows of each volume (B, N, 3) by copies of that volume's real points.

    Real points keep their place; padded slots cycle through the real points in order, so the set of
    distinct points (and hence PointNet's max-pooled feature) is unchanged. Volumes without a single
    non-zero point are returned as they are.
    """
    real = (points != 0).any(dim=-1)                                  # (B, N)
    if bool(real.all()):
        return points
    b, n, _ = points.shape
    n_real = real.sum(dim=1, keepdim=True).clamp_min(1)               # (B, 1)
    order = torch.argsort((~real).to(torch.int8), dim=1, stable=True)  # real rows first, in order
    slot = torch.arange(n, device=points.device).unsqueeze(0) % n_real
    source = torch.gather(order, 1, slot)                              # (B, N) index of a real row
    filled = torch.gather(points, 1, source.unsqueeze(-1).expand(b, n, 3))
    return torch.where(real.unsqueeze(-1), points, filled)


class PointBranch(nn.Module):
    """F(x_M): PointNet with input and feature T-Nets, max pool, FC 512-256-D with dropout, L2."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        w = config.point_width
        c64, c128, c1024 = _channels(64, w), _channels(128, w), _channels(1024, w)
        self.pad_mode = config.pad_mode
        self.input_tnet = TNet(3, w, config.batch_norm) if config.input_tnet else None
        self.mlp1 = SharedMLP([3, c64, c64], config.batch_norm, prefix="mlp")
        self.feature_tnet = TNet(c64, w, config.batch_norm) if config.feature_tnet else None
        self.mlp2 = SharedMLP([c64, c64, c128, c1024], config.batch_norm, prefix="mlp")
        self.fc1 = nn.Linear(c1024, 512)
        self.fc2 = nn.Linear(512, 256)
        self.fc3 = nn.Linear(256, config.descriptor_dim)
        _init_relu_linear(self.fc1)
        _init_relu_linear(self.fc2)
        nn.init.xavier_uniform_(self.fc3.weight)
        nn.init.zeros_(self.fc3.bias)
        self.bn1 = nn.BatchNorm1d(512) if config.batch_norm else None
        self.bn2 = nn.BatchNorm1d(256) if config.batch_norm else None
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, points: torch.Tensor, trace: list | None = None) -> torch.Tensor:
        if points.ndim != 3 or points.shape[-1] != 3:
            raise DataFormatError(f"volumes must be (B, N, 3) points, got shape {tuple(points.shape)}")
        x = points.to(device=self.fc1.weight.device, dtype=torch.float32)
        if self.pad_mode == "repeat":
            x = fill_zero_padding(x)
        _trace(trace, "input points", x)
        if self.input_tnet is not None:
            t = self.input_tnet(x)
            _trace(trace, "input T-Net (transform)", t)
            x = torch.bmm(x, t)
            _trace(trace, "transformed points", x)
        x = self.mlp1(x, trace, first_index=1)
        if self.feature_tnet is not None:
            t = self.feature_tnet(x)
            _trace(trace, "feature T-Net (transform)", t)
            x = torch.bmm(x, t)
            _trace(trace, "transformed features", x)
        x = self.mlp2(x, trace, first_index=3)
        x = x.amax(dim=1)
        _trace(trace, "max pool", x)
        x = self.fc1(x)
        x = self.dropout(F.relu(self.bn1(x) if self.bn1 is not None else x))
        _trace(trace, "fc1 + relu + dropout", x)
        x = self.fc2(x)
        x = self.dropout(F.relu(self.bn2(x) if self.bn2 is not None else x))
        _trace(trace, "fc2 + relu + dropout", x)
        x = self.fc3(x)
        _trace(trace, "fc3", x)
        x = F.normalize(x, dim=1)
        _trace(trace, "l2 normalise", x)
        return x


def _trace(trace: list | None, name: str, x: torch.Tensor) -> None:
    if trace is not None:
        trace.append((name, tuple(x.shape)))


# ---------------------------------------------------------------------------------------- MatchNet
class MatchNet(nn.Module):
    """The triplet network: ``forward(anchor, positive, negative) -> (p, q_pos, q_neg)``.

    The two 3D branches are one module (``point_branch``) applied to the positive and the negative
    volumes, concatenated into one batch (identical to applying it twice when there is no batch norm;
    with batch norm the statistics cover both).
    """

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config or configs.get("model", "paper")
        self.image_branch = ImageBranch(self.config)
        self.point_branch = PointBranch(self.config)

    def forward(self, anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor):
        p = self.image_branch(anchor)
        if positive.shape != negative.shape:
            raise DataFormatError(f"positive {tuple(positive.shape)} and negative {tuple(negative.shape)} "
                                  f"volumes must have the same shape")
        q = self.point_branch(torch.cat([positive, negative], dim=0))
        q_pos, q_neg = q.split(len(positive), dim=0)
        return p, q_pos, q_neg

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @torch.no_grad()
    def embed_patches(self, patches, batch_size: int = 256, progress: bool = False,
                      precision: str = "fp32") -> np.ndarray:
        """Descriptors (n, D) float32 of uint8 RGB patches (n, 3, H, W) (numpy or torch), eval mode.

        Runs an inference copy of the image branch (:func:`fold_batch_norm`, channels-last memory):
        the same descriptors to float rounding, faster on a CPU (``benchmarks/bench_embed.py``
        measures by how much). ``precision`` (:mod:`mmn.precision`): "fp32" (default: the same
        descriptors on every machine), "bf16" autocast, or "auto" (bf16 where it is fast)."""
        branch = fold_batch_norm(self.image_branch).to(memory_format=torch.channels_last)
        return self._embed(branch, patches, batch_size, progress, "patches", channels_last=True,
                           precision=precision)

    @torch.no_grad()
    def embed_volumes(self, volumes, batch_size: int = 256, progress: bool = False,
                      precision: str = "fp32") -> np.ndarray:
        """Descriptors (n, D) float32 of volumes (n, N, 3) float32 (numpy or torch), eval mode.

        Runs an inference copy of the point branch (:func:`fold_batch_norm`): the same descriptors to
        float rounding, faster on a CPU (``benchmarks/bench_embed.py``); ``precision`` as for
        :meth:`embed_patches`."""
        return self._embed(fold_batch_norm(self.point_branch), volumes, batch_size, progress, "volumes",
                           precision=precision)

    def _embed(self, branch: nn.Module, data, batch_size: int, progress: bool, what: str,
               channels_last: bool = False, precision: str = "fp32") -> np.ndarray:
        n = len(data)
        out = np.zeros((n, self.config.descriptor_dim), np.float32)
        was_training = self.training
        self.eval()
        try:
            starts = range(0, n, batch_size)
            with torch.inference_mode(), autocast(resolve_precision(precision, self.device), self.device):
                for s in progress_bar(starts, desc=f"embed {what}", disable=not progress):
                    chunk = data[s:s + batch_size]
                    chunk = torch.from_numpy(np.ascontiguousarray(chunk)) if isinstance(chunk, np.ndarray) else chunk
                    chunk = chunk.to(self.device)
                    if channels_last:
                        chunk = chunk.contiguous(memory_format=torch.channels_last)
                    out[s:s + len(chunk)] = branch(chunk).float().cpu().numpy()
        finally:
            self.train(was_training)
        return out


def fold_batch_norm(branch: "ImageBranch | PointBranch") -> "ImageBranch | PointBranch":
    """An eval-mode copy of a branch with each batch norm folded into the layer before it.

    At inference a batch norm is an affine map per channel, so conv + BN (image branch) or linear +
    BN (the point branch's shared MLPs, T-Nets and FC layers) is one layer with rescaled weights and
    a bias: fewer passes over the features, the same outputs to float rounding. The branch itself is
    left untouched (training goes on with its batch norms).

    Example:
        >>> model = build_model("tiny")
        >>> fold_batch_norm(model.point_branch).mlp1.norms is None
        True
    """
    import copy

    from torch.nn.utils.fusion import fuse_conv_bn_eval

    folded = copy.deepcopy(branch).eval()
    if isinstance(folded, PointBranch):
        _fold_point_branch(folded)
    elif folded.conv_norms is not None:
        for name in list(folded.convs.keys()):
            folded.convs[name] = fuse_conv_bn_eval(folded.convs[name], folded.conv_norms[name])
            folded.conv_norms[name] = nn.Identity()
    return folded


def _fold_point_branch(branch: "PointBranch") -> None:
    """Fold, in place, every batch norm of an eval-mode point branch (or T-Net) into its linear layer."""
    from torch.nn.utils.fusion import fuse_linear_bn_eval

    def fold_mlp(mlp: SharedMLP) -> None:
        if mlp.norms is not None:
            for i, norm in enumerate(mlp.norms):
                mlp.layers[i] = fuse_linear_bn_eval(mlp.layers[i], norm)
            mlp.norms = None

    def fold_heads(module, pairs) -> None:
        for fc, bn in pairs:
            if getattr(module, bn) is not None:
                setattr(module, fc, fuse_linear_bn_eval(getattr(module, fc), getattr(module, bn)))
                setattr(module, bn, None)

    fold_mlp(branch.mlp1)
    fold_mlp(branch.mlp2)
    fold_heads(branch, [("fc1", "bn1"), ("fc2", "bn2")])
    for tnet in (branch.input_tnet, branch.feature_tnet):
        if tnet is not None:
            fold_mlp(tnet.mlp)
            fold_heads(tnet, [("fc1", "bn1"), ("fc2", "bn2")])


def build_model(config: ModelConfig | str | dict = "paper") -> MatchNet:
    """A MatchNet from a preset name, a :class:`ModelConfig` or its dict."""
    if isinstance(config, str):
        config = configs.get("model", config)
    elif isinstance(config, dict):
        config = ModelConfig.from_dict(config)
    return MatchNet(config)


# ------------------------------------------------------------------------------------ introspection
def parameter_counts(model: MatchNet) -> dict[str, dict[str, int]]:
    """Trainable parameters per part: ``{"image_branch": {"convs": n, ..., "total": n}, ...}``."""
    def count(m: nn.Module | None) -> int:
        return 0 if m is None else sum(p.numel() for p in m.parameters())

    ib, pb = model.image_branch, model.point_branch
    image = {"conv1_1..conv4_3": count(ib.convs) + count(ib.conv_norms), "fc1": count(ib.fc1) + count(ib.fc1_bn),
             "fc2": count(ib.fc2)}
    point = {"input T-Net": count(pb.input_tnet), "mlp 64-64": count(pb.mlp1),
             "feature T-Net": count(pb.feature_tnet), "mlp 64-128-1024": count(pb.mlp2),
             "fc 512-256-D": count(pb.fc1) + count(pb.fc2) + count(pb.fc3) + count(pb.bn1) + count(pb.bn2)}
    image["total"] = count(ib)
    point["total"] = count(pb)
    return {"image_branch": image, "point_branch": point,
            "total": {"total": image["total"] + point["total"]}}


@torch.no_grad()
def shape_trace(model: MatchNet, batch_size: int = 2) -> dict[str, list[tuple[str, tuple]]]:
    """The tensor shape after every layer of both branches, for a dummy batch (eval mode).

    Returns ``{"image_branch": [(layer, shape), ...], "point_branch": [...]}``; the image branch starts
    from 128x128 uint8 patches (what the dataset stores), the point branch from ``num_points`` points.
    """
    cfg = model.config
    was_training = model.training
    model.eval()
    try:
        gen = torch.Generator().manual_seed(0)
        patches = torch.randint(0, 256, (batch_size, 3, 128, 128), generator=gen, dtype=torch.uint8)
        points = torch.randn(batch_size, cfg.num_points, 3, generator=gen) * 0.5
        image_trace: list = [("input patches (uint8 RGB)", tuple(patches.shape))]
        point_trace: list = []
        model.image_branch(patches.to(model.device), trace=image_trace)
        model.point_branch(points.to(model.device), trace=point_trace)
    finally:
        model.train(was_training)
    return {"image_branch": image_trace, "point_branch": point_trace}


def architecture_table(model: MatchNet) -> list[dict]:
    """One row per traced layer of both branches, for a table in notebook 04.

    Each row: ``branch`` ("image" or "point"), ``layer``, ``shape`` (per sample, without the batch
    axis), ``values`` (numbers per sample, i.e. the product of the shape). From :func:`shape_trace`:
    a real forward pass through the model, so the table cannot drift from the code.
    """
    rows = []
    for branch, trace in shape_trace(model, batch_size=1).items():
        for layer, shape in trace:
            per_sample = tuple(int(s) for s in shape[1:])
            rows.append({"branch": branch.removesuffix("_branch"), "layer": layer, "shape": per_sample,
                         "values": int(np.prod(per_sample)) if per_sample else 1})
    return rows


def format_architecture_table(model: MatchNet) -> str:
    """:func:`parameter_counts` and :func:`architecture_table` as aligned plain text."""
    lines = [f"{'part':<34} {'parameters':>12}"]
    for branch, parts in parameter_counts(model).items():
        if branch == "total":
            continue
        for part, n in parts.items():
            name = f"{branch} / {part}" if part != "total" else f"{branch} (total)"
            lines.append(f"{name:<34} {n:>12,}")
    lines.append(f"{'MatchNet (total)':<34} {parameter_counts(model)['total']['total']:>12,}")
    lines.append("")
    lines.append(f"{'branch':<6} {'layer':<34} {'output shape (per sample)':<26} {'values':>9}")
    for r in architecture_table(model):
        shape = " x ".join(str(s) for s in r["shape"])
        lines.append(f"{r['branch']:<6} {r['layer']:<34} {shape:<26} {r['values']:>9,}")
    return "\n".join(lines)


def describe(model: MatchNet) -> str:
    """A printable summary: configuration, parameter counts and the shape trace."""
    cfg = model.config
    lines = [f"MatchNet preset={cfg.preset} D={cfg.descriptor_dim} patch={cfg.patch_size}x{cfg.patch_size} "
             f"points={cfg.num_points} image_width={cfg.image_width} point_width={cfg.point_width} "
             f"input_tnet={cfg.input_tnet} feature_tnet={cfg.feature_tnet} batch_norm={cfg.batch_norm} "
             f"input_norm={cfg.input_norm}"]
    if cfg.differs_from_paper:
        lines.append(f"differs from the paper: {cfg.differs_from_paper}")
    counts = parameter_counts(model)
    for branch, parts in counts.items():
        lines.append(f"{branch}: " + ", ".join(f"{k} {v:,}" for k, v in parts.items()))
    for branch, trace in shape_trace(model).items():
        lines.append(f"{branch} shapes:")
        lines.extend(f"  {name:<32} {shape}" for name, shape in trace)
    return "\n".join(lines)


# --------------------------------------------------------------------------------------- VGG weights
def load_vgg16_weights(model: MatchNet, path: str | os.PathLike) -> MatchNet:
    """Copy ImageNet conv1_1..conv4_3 weights from a torchvision-format VGG16 state dict into ``model``.

    ``path`` holds ``torchvision.models.vgg16(weights=...).state_dict()`` saved with ``torch.save``
    (keys ``features.N.weight`` / ``features.N.bias``; a ``{"state_dict": ...}`` wrapper and a
    ``module.`` prefix are accepted). It is read with ``weights_only=True``. The image branch then
    switches to torchvision's input normalisation, recorded in ``model.config``.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise MissingFileError("VGG16 weights not found", path)
    if model.config.batch_norm:
        raise CheckpointError("torchvision VGG16 weights have no batch norm; build the model with "
                              "batch_norm=False to load them", path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling errors, truncated files, non-tensor payloads
        raise CheckpointError(f"cannot read a weights-only torch state dict ({type(e).__name__}: {e})", path) from e
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise CheckpointError(f"expected a state dict, found {type(state).__name__}", path)
    state = {k.removeprefix("module."): v for k, v in state.items()}
    missing, wrong = [], []
    new_params: dict[str, torch.Tensor] = {}
    for name, index in TORCHVISION_VGG16_INDEX.items():
        conv = model.image_branch.convs[name]
        for kind, target in (("weight", conv.weight), ("bias", conv.bias)):
            key = f"features.{index}.{kind}"
            value = state.get(key)
            if value is None:
                missing.append(key)
            elif not isinstance(value, torch.Tensor) or tuple(value.shape) != tuple(target.shape):
                got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
                wrong.append(f"{key} ({name}): expected {tuple(target.shape)}, got {got}")
            else:
                new_params[f"{name}.{kind}"] = value
    if missing:
        raise CheckpointError(f"not a torchvision VGG16 state dict: missing {len(missing)} keys, e.g. "
                              f"{missing[:4]}", path)
    if wrong:
        hint = (f" (ImageNet VGG16 weights fit only models with image_width=1; this model has "
                f"image_width={model.config.image_width})")
        raise CheckpointError("VGG16 weights do not fit the image branch: " + "; ".join(wrong[:4]) + hint, path)
    with torch.no_grad():
        for key, value in new_params.items():
            name, kind = key.split(".")
            getattr(model.image_branch.convs[name], kind).copy_(value.to(torch.float32))
    model.image_branch.input_norm = "torchvision"
    model.config = model.config.replace(input_norm="torchvision", image_weights=os.path.basename(path))
    return model


# ----------------------------------------------------------------------------------------------- loss
def euclidean_distance(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Row-wise (non-squared) Euclidean distance; at (near) zero distance the gradient is 0, not NaN.

    Exact for squared distances above ``eps`` (1e-12, i.e. distances above 1e-6).
    """
    return torch.sqrt(((a - b) ** 2).sum(dim=-1).clamp_min(eps))


def pairwise_distances(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """(N, M) Euclidean distances between rows of ``a`` (N, D) and ``b`` (M, D)."""
    sq = (a * a).sum(1, keepdim=True) + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return torch.sqrt(sq.clamp_min(eps))


def soft_margin_triplet_loss(d_pos: torch.Tensor, d_neg: torch.Tensor, alpha: float = 5.0) -> torch.Tensor:
    """The weighted soft-margin triplet loss: mean ln(1 + exp(alpha (d_pos - d_neg))) (paper Eq. 1).

    Computed as ``softplus`` so that it neither overflows for large positive arguments nor loses
    precision for large negative ones.
    """
    return F.softplus(alpha * (d_pos - d_neg)).mean()


def hardest_negative_distances(anchor: torch.Tensor, candidates: torch.Tensor, anchor_ids: torch.Tensor,
                               candidate_ids: torch.Tensor, fallback: torch.Tensor) -> torch.Tensor:
    """For each anchor, the distance to its closest candidate volume of another 3D keypoint.

    ``anchor`` (B, D) descriptors; ``candidates`` (M, D) volume descriptors of the batch (its positives
    and sampled negatives); ``anchor_ids`` (B,) the anchor's own volume id; ``candidate_ids`` (M,).
    Candidates with the anchor's volume id are excluded; an anchor left with none uses ``fallback``
    (B,) (normally the distance to its sampled negative).
    """
    d = pairwise_distances(anchor, candidates)
    same = anchor_ids.view(-1, 1) == candidate_ids.view(1, -1)
    d = d.masked_fill(same, float("inf"))
    hardest = d.min(dim=1).values
    return torch.where(torch.isfinite(hardest), hardest, fallback)


def all_negative_terms(anchor: torch.Tensor, candidates: torch.Tensor, anchor_ids: torch.Tensor,
                       candidate_ids: torch.Tensor, d_pos: torch.Tensor, alpha: float = 5.0):
    """The soft-margin terms of every anchor against every in-batch volume of another 3D keypoint.

    Returns ``(loss, d_neg)``: the mean of ln(1 + exp(alpha (d_pos - d_j))) over all valid (anchor,
    candidate j) combinations, and per anchor the mean distance to its valid candidates (for logs).
    The paper's loss with B - 1 negatives per anchor instead of one ("batch all", beyond the paper).
    """
    d = pairwise_distances(anchor, candidates)
    valid = (anchor_ids.view(-1, 1) != candidate_ids.view(1, -1)).to(d.dtype)
    terms = F.softplus(alpha * (d_pos.view(-1, 1) - d))
    loss = (terms * valid).sum() / valid.sum().clamp_min(1.0)
    d_neg = (d * valid).sum(1) / valid.sum(1).clamp_min(1.0)
    return loss, d_neg


def triplet_loss(p: torch.Tensor, q_pos: torch.Tensor, q_neg: torch.Tensor, alpha: float = 5.0,
                 hard_negatives: bool = False, volume_id: torch.Tensor | None = None,
                 neg_volume_id: torch.Tensor | None = None,
                 all_negatives: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Loss and the (d_pos, d_neg) used: the sampled negatives (the paper), the in-batch hardest
    (``hard_negatives``) or every in-batch volume of another keypoint (``all_negatives``)."""
    d_pos = euclidean_distance(p, q_pos)
    d_neg = euclidean_distance(p, q_neg)
    if hard_negatives and all_negatives:
        raise ConfigError("choose hard_negatives or all_negatives, not both")
    if hard_negatives or all_negatives:
        if volume_id is None or neg_volume_id is None:
            raise ConfigError("in-batch negatives need volume_id and neg_volume_id of the batch")
        volume_id = volume_id.to(p.device)
        neg_volume_id = neg_volume_id.to(p.device)
        cands, cand_ids = torch.cat([q_pos, q_neg]), torch.cat([volume_id, neg_volume_id])
        if all_negatives:
            loss, d_neg = all_negative_terms(p, cands, volume_id, cand_ids, d_pos, alpha)
            return loss, d_pos, d_neg
        d_neg = hardest_negative_distances(p, cands, volume_id, cand_ids, d_neg)
    return soft_margin_triplet_loss(d_pos, d_neg, alpha), d_pos, d_neg


# ------------------------------------------------------------------------------------------------ CLI
def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = argparse.ArgumentParser(prog=prog, description="Print a MatchNet preset: parameter counts "
                                     "and the tensor shapes through both branches.")
    parser.add_argument("--model-preset", default="cpu", choices=configs.names("model"))
    parser.add_argument("--preset", dest="model_preset", help=argparse.SUPPRESS)   # the name before
    parser.add_argument("--descriptor-dim", type=int, default=None, help="override D")
    args = parser.parse_args(argv)
    overrides = {} if args.descriptor_dim is None else {"descriptor_dim": args.descriptor_dim}
    print(describe(build_model(configs.get("model", args.model_preset, **overrides))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
