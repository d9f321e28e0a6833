"""Training 2D3D-MatchNet (paper Sec. V-A): ``python -m mmn train`` or ``mmn.train.train(config)``.

One process on CPU or GPU, or data-parallel through ``torchrun`` (gloo on CPU, nccl with CUDA):

    python -m mmn train --data DATASET_DIR --model-preset cpu --out runs/cpu
    torchrun --nproc_per_node 4 -m mmn.train --data DATASET_DIR --model-preset paper --out runs/paper

What a step does: a batch of triplets (anchor patch, positive volume, negative volume) from
``mmn.dataset.TripletDataset``; volume augmentation as in the authors' code (a random rotation about
the vertical z axis in [0, 2 pi) and Gaussian jitter sigma = 1 cm clipped at 5 cm, batch-level torch
ops, seeded); the soft-margin triplet loss (alpha = 5) on L2 descriptors, with the sampled or, with
``--hard-negatives``, the in-batch hardest negatives, or with ``--all-negatives`` every in-batch volume
of another keypoint (B - 1 negatives per anchor); Adam (beta 0.9, 0.999). ``--extra-dataset`` adds
other worlds' training splits to ``--dataset``'s (``mmn.dataset.ConcatTripletDataset``). After every
``--val-every`` epochs: recall@1 and @5 of each validation patch among all volumes of its submap
(``mmn.retrieval.recall_at_k``), with chance beside it.

Run folder (``--out``)::

    config.json        the resolved training and model configuration and the command
    log.jsonl          one JSON record per step ("kind": "step") and per epoch ("kind": "epoch")
    loss_curve.png     training loss and validation recall per epoch
    last.pt, best.pt   checkpoints (best = highest validation recall@5, then recall@1)
    metrics.json       the final and best metrics
    replicas.json      (data-parallel runs) every rank's parameter hash at the end: they must agree

Checkpoints hold only tensors and plain containers (``torch.load(..., weights_only=True)``): model
state, model config (dict), training config, metrics, command, seed, epoch, step, optimizer state, RNG
states and the loss history. ``--resume`` continues from ``last.pt`` and gives bitwise the same
parameters as an uninterrupted run, because everything random in a step is seeded from
(seed, step, rank) and each epoch's order and negatives from (seed, epoch).

``--data synthetic:N`` trains on a small, learnable synthetic triplet set
(:mod:`mmn.synthetic_triplets`), for smoke tests and benchmarks without a generated world.

What notebook 04 shows comes from here too: :func:`draw_loss_curve`, :func:`validation_triplets` +
:func:`sample_distances` + :func:`triplet_accuracy` + :func:`plot_distance_histograms` (d_pos / d_neg
on held-out triplets), :func:`nearest_neighbours` + :func:`plot_nearest_neighbours` (retrieved
volumes marked against the ground-truth pairs), :func:`evaluate_retrieval` (recall@1/@5, chance
beside) and :func:`checkpoint_report` (a checkpoint's command and recorded metrics).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import random
import shlex
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler

from . import __version__, configs, network
from .dataset import ConcatTripletDataset, DatasetInfo, RetrievalSet, select_units, TripletDataset
from .errors import ConfigError, MissingFileError, MMNWarning
from .configs import Config
from .checkpoint import (CHECKPOINT_FORMAT, export_checkpoint, file_sha256, held_out_metrics,
                         load_model_state, parameter_hash, read_checkpoint, save_checkpoint)
from .network import MatchNet, ModelConfig
from .precision import autocast, PRECISIONS, resolve_precision
from .retrieval import chance_recall_at_k, rank_of_true, recall_at_k, top_k
from .synthetic_triplets import SyntheticRetrievalSet, SyntheticTriplets
from .utils import (atomic_path, derive_seed, progress, rng, run_stage, write_json_atomic,
                    write_text_atomic)


PAPER_LEARNING_RATE = 6e-5

# Optimisation defaults per model preset (the train configurations of the same names). The paper: batch 64, Adam 6e-5, 20 epochs (authors' code).
# cpu / tiny start from scratch, where 6e-5 learns too slowly: their rates were chosen by measurement
# (recall after a fixed number of steps on the synthetic set, benchmarks/bench_train.py).
TRAINING_DEFAULTS: dict[str, dict[str, Any]] = {
    "paper": {"batch_size": 64, "lr": PAPER_LEARNING_RATE, "epochs": 20},
    "cpu": {"batch_size": 32, "lr": 3e-4, "epochs": 10},
    "tiny": {"batch_size": 32, "lr": 1e-3, "epochs": 3},
}

for _name in TRAINING_DEFAULTS:
    configs.register("train", _name, lambda _preset=_name, **overrides: TrainConfig(preset=_preset, **overrides),
                     f"the {_name} model preset and its optimisation defaults")

STEP_COLUMNS = ("step", "epoch", "loss", "d_pos", "d_neg", "data_s", "step_s", "batch")


# ------------------------------------------------------------------------------------ configuration
@dataclass
class TrainConfig(Config):
    """A training run. ``None`` fields take the preset's value (:data:`TRAINING_DEFAULTS`)."""

    data: str = "synthetic:2000"          # a dataset folder (mmn.dataset) or "synthetic:N"
    extra_data: tuple = ()                # more dataset folders whose training splits join data's
    out: str = "runs/matchnet"
    preset: str = "cpu"                   # model preset (mmn.network.PRESETS) and its training defaults
    descriptor_dim: int | None = None     # override D of the preset
    epochs: int | None = None
    batch_size: int | None = None         # per process
    lr: float | None = None
    alpha: float = 5.0                    # soft-margin weight (paper: 5)
    seed: int = 0
    resume: bool = False
    overwrite: bool = False               # start afresh even if ``out`` already holds a run
    max_steps: int | None = None          # stop after this many optimiser steps in total
    epoch_size: int | None = None         # triplets per epoch, a fresh seeded subset each epoch (None: all)
    train_places: float | None = None     # share of the training places kept (a seeded draw; None: all)
    train_traversals: int | None = None   # training traversals kept, every place of each (None: all)
    hard_negatives: bool = False          # in-batch hardest negatives (beyond the paper)
    all_negatives: bool = False           # every in-batch volume of another keypoint (beyond the paper)
    exclude_false_negatives: bool = False  # passed to the dataset's negative sampler
    vgg_weights: str | None = None        # a torchvision-format VGG16 state dict
    init: str | None = None               # a kit checkpoint whose weights a fresh run starts from
    augment: bool = True                  # z-rotation + jitter of the volumes (authors' code)
    num_workers: int = 0
    val_every: int = 1                    # validate every N epochs (0 = never); the last epoch always
    val_split: str = "val"
    checkpoint_every: int = 500           # also write last.pt every N steps (0 = only at epoch ends)
    device: str = "auto"                  # "auto", "cpu", "cuda"
    precision: str = "auto"               # "auto" (bf16 where fast, mmn.precision), "fp32", "bf16"
    progress: bool = True

    def validate(self):
        self.extra_data = tuple(str(d) for d in self.extra_data)   # a JSON list or CLI list compares as a tuple
        if self.extra_data and str(self.data).startswith("synthetic"):
            raise ConfigError("--extra-dataset joins dataset folders; it does not go with synthetic data")
        if self.precision not in PRECISIONS:
            raise ConfigError(f"unknown precision {self.precision!r}; choose from {PRECISIONS}")
        if self.preset not in TRAINING_DEFAULTS:
            raise ConfigError(f"unknown preset {self.preset!r}; choose one of {list(TRAINING_DEFAULTS)}")

    def resolved(self) -> "TrainConfig":
        """A copy with the preset's defaults filled in."""
        d = dataclasses.asdict(self)
        for key, value in TRAINING_DEFAULTS[self.preset].items():
            if d[key] is None:
                d[key] = value
        cfg = TrainConfig(**d)
        if cfg.epochs < 1 or cfg.batch_size < 1 or not cfg.lr > 0:
            raise ConfigError(f"epochs, batch size and learning rate must be positive "
                              f"(got {cfg.epochs}, {cfg.batch_size}, {cfg.lr})")
        if cfg.max_steps is not None and cfg.max_steps < 0:
            raise ConfigError(f"max_steps must be >= 0, got {cfg.max_steps}")
        if cfg.epoch_size is not None and cfg.epoch_size < 1:
            raise ConfigError(f"epoch_size must be >= 1, got {cfg.epoch_size}")
        if cfg.train_places is not None and not 0 < cfg.train_places <= 1:
            raise ConfigError(f"train_places must be in (0, 1], got {cfg.train_places}")
        if cfg.train_traversals is not None and cfg.train_traversals < 1:
            raise ConfigError(f"train_traversals must be >= 1, got {cfg.train_traversals}")
        if cfg.hard_negatives and cfg.all_negatives:
            raise ConfigError("choose --hard-negatives or --all-negatives, not both")
        if cfg.init and cfg.vgg_weights:
            raise ConfigError("choose --init or --vgg-weights, not both (each sets the starting weights)")
        return cfg

    def model_config(self) -> ModelConfig:
        overrides = {} if self.descriptor_dim is None else {"descriptor_dim": int(self.descriptor_dim)}
        return configs.get("model", self.preset, **overrides)

    def command_line(self) -> str:
        """An equivalent ``python -m mmn train`` command."""
        args = ["python", "-m", "mmn", "train", "--dataset", self.data, "--model-preset", self.preset, "--out", self.out]
        defaults = TrainConfig()
        for f in dataclasses.fields(self):
            if f.name in ("data", "preset", "out", "progress"):
                continue
            value = getattr(self, f.name)
            if value == getattr(defaults, f.name):
                continue
            flag = "--" + f.name.replace("_", "-")
            if f.name == "extra_data":
                for folder in value:
                    args += ["--extra-dataset", folder]
            elif isinstance(value, bool):
                args += [flag] if value else ([f"--no-{f.name.replace('_', '-')}"] if f.name == "augment" else [])
            else:
                args += [flag, str(value)]
        return shlex.join(args)


# Fields that may differ between a run and its --resume (they do not change what a step computes).
RESUMABLE_CHANGES = {"epochs", "max_steps", "val_every", "num_workers", "checkpoint_every", "progress",
                     "resume", "device", "out", "overwrite"}


@dataclass
class TrainResult:
    run_dir: Path
    model: MatchNet
    model_config: ModelConfig
    config: TrainConfig
    steps: dict[str, list]                # per-step columns (STEP_COLUMNS)
    epochs: list[dict]                    # per-epoch records (train loss, validation recall, timing)
    metrics: dict                         # last and best validation metrics
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    data_wait_share: float                # share of step time spent waiting for the next batch
    triplets_per_second: float            # over the steps run in this call (all ranks together)


# -------------------------------------------------------------------------- synthetic triplet data


def open_datasets(config: TrainConfig, num_points: int, with_val: bool = True):
    """(training set, validation RetrievalSet or None) for ``config.data``.

    The training set is ``config.data``'s training split, a ``TripletDataset``; with
    ``config.extra_data``, a ``ConcatTripletDataset`` of it and each extra folder's training split
    (the same place and traversal subsets drawn in each). Validation is ``config.data``'s alone.
    """
    spec = str(config.data)
    if spec.startswith("synthetic"):
        try:
            n = int(spec.split(":", 1)[1]) if ":" in spec else 2000
        except ValueError:
            raise ConfigError(f"--data synthetic:N expects an integer N, got {spec!r}") from None
        train_set = SyntheticTriplets(n, num_points=num_points, seed=config.seed)
        return train_set, (SyntheticRetrievalSet(num_points=num_points) if with_val else None)
    roots = [Path(spec)] + [Path(d) for d in config.extra_data]
    parts = []
    for root in roots:
        if not root.exists():
            raise MissingFileError("dataset folder not found (build it with 'python -m mmn dataset')", root)
        units = None
        if config.train_places is not None or config.train_traversals is not None:
            units = select_units(DatasetInfo(root), "train", places=config.train_places,
                                 traversals=config.train_traversals, seed=config.seed)
        parts.append(TripletDataset(root, split="train", num_points=num_points, units=units,
                                    exclude_false_negatives=config.exclude_false_negatives, seed=config.seed))
    train_set = parts[0] if len(parts) == 1 else ConcatTripletDataset(parts)
    val_set = RetrievalSet(roots[0], split=config.val_split, num_points=num_points) if with_val else None
    return train_set, val_set


# ----------------------------------------------------------------------------------- augmentation
def augment_volumes(points: torch.Tensor, generator: torch.Generator, jitter_sigma: float = 0.01,
                    jitter_clip: float = 0.05) -> torch.Tensor:
    """Random rotation about z in [0, 2 pi) and clipped Gaussian jitter for a batch (B, N, 3).

    Zero-padded rows are first filled with copies of real points (see ``mmn.network``), so padding does
    not turn into a jittered blob at the keypoint.
    """
    points = network.fill_zero_padding(points)
    b = points.shape[0]
    theta = torch.rand(b, generator=generator, device=generator.device) * (2 * math.pi)
    c, s = torch.cos(theta), torch.sin(theta)
    zeros, ones = torch.zeros_like(c), torch.ones_like(c)
    rot = torch.stack([torch.stack([c, -s, zeros], -1), torch.stack([s, c, zeros], -1),
                       torch.stack([zeros, zeros, ones], -1)], 1)   # (B, 3, 3)
    noise = torch.randn(points.shape, generator=generator, device=generator.device) * jitter_sigma
    return points @ rot.transpose(1, 2).to(points.dtype) + noise.clamp_(-jitter_clip, jitter_clip).to(points.dtype)


# ------------------------------------------------------------------------------------ distribution
@dataclass
class Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    initialised_here: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: str = "auto") -> Dist:
    """Join the ``torchrun`` process group when launched by it (gloo on CPU, nccl on CUDA)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
    if use_cuda and not torch.cuda.is_available():
        raise ConfigError("--device cuda asked for, but torch sees no CUDA device")
    dev = torch.device(f"cuda:{local_rank % torch.cuda.device_count()}") if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    here = False
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", init_method="env://")
        here = True
    return Dist(rank, world_size, local_rank, dev, here)


class ResumableDistributedSampler(DistributedSampler):
    """``DistributedSampler`` (order from (seed, epoch), padded to equal shares) that can start part-way
    into an epoch, for a bitwise resume. ``per_replica`` keeps only the first that many indices of each
    replica's share: with a large dataset an epoch is then a fresh random subset (``--epoch-size``)."""

    def __init__(self, dataset, num_replicas, rank, seed, start: int = 0, per_replica: int | None = None):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed, drop_last=False)
        self.start = int(start)
        self.per_replica = self.num_samples if per_replica is None else min(int(per_replica), self.num_samples)

    def __iter__(self):
        indices = list(super().__iter__())[:self.per_replica]
        return iter(indices[self.start:])

    def __len__(self) -> int:
        return max(0, self.per_replica - self.start)


# ------------------------------------------------------------------------------------- checkpoints
def _rng_states() -> dict:
    np_state = np.random.get_state()
    states = {"torch": torch.get_rng_state(),
              "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                        "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
              "python": list(random.getstate()[1])}
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def _set_rng_states(states: dict) -> None:
    torch.set_rng_state(states["torch"])
    n = states["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    random.setstate((3, tuple(states["python"]), None))
    if "cuda" in states and torch.cuda.is_available() and len(states["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(states["cuda"])


# -------------------------------------------------------------------------------------- validation
def evaluate_retrieval(model: MatchNet, val_set, batch_size: int = 128, progress_bar: bool = False) -> dict:
    """Recall@1 and @5 of every patch among all volumes of its group (submap), chance beside it."""
    hits = {1: 0.0, 5: 0.0}
    sizes: list[np.ndarray] = []
    n_queries = 0
    for group in progress(val_set.groups, desc="validation", disable=not progress_bar, leave=False):
        patches, volumes = np.asarray(group["patches"]), np.asarray(group["volumes"])
        if len(patches) == 0 or len(volumes) == 0:
            continue
        q = np.concatenate([model.embed_patches(val_set.patches(patches[s:s + batch_size]), batch_size)
                            for s in range(0, len(patches), batch_size)])
        db = np.concatenate([model.embed_volumes(val_set.volumes(volumes[s:s + batch_size]), batch_size)
                             for s in range(0, len(volumes), batch_size)])
        r = recall_at_k(q, db, np.asarray(group["true"]), ks=(1, 5))
        for k in hits:
            hits[k] += r[k] * len(patches)
        sizes.append(np.full(len(patches), len(volumes)))
        n_queries += len(patches)
    if n_queries == 0:
        nan = float("nan")
        return {"recall@1": nan, "recall@5": nan, "chance@1": nan, "chance@5": nan, "queries": 0}
    chance = chance_recall_at_k(np.concatenate(sizes), ks=(1, 5))
    return {"recall@1": hits[1] / n_queries, "recall@5": hits[5] / n_queries,
            "chance@1": chance[1], "chance@5": chance[5], "queries": n_queries,
            "mean_volumes_per_group": float(np.mean(np.concatenate(sizes)))}


@torch.no_grad()
def sample_distances(model: MatchNet, dataset, n: int = 256, seed: int = 0, batch_size: int = 64):
    """``(d_pos, d_neg)`` float arrays for ``n`` random triplets of ``dataset`` (eval mode, no
    augmentation): the histograms before and after training show what the loss does."""
    idx = np.sort(rng(seed, "sample-distances").choice(len(dataset), min(n, len(dataset)), replace=False))
    d_pos, d_neg = [], []
    for s in range(0, len(idx), batch_size):
        items = [dataset[int(i)] for i in idx[s:s + batch_size]]
        p = model.embed_patches(torch.stack([it["anchor"] for it in items]))
        q_pos = model.embed_volumes(torch.stack([it["positive"] for it in items]))
        q_neg = model.embed_volumes(torch.stack([it["negative"] for it in items]))
        d_pos.append(np.linalg.norm(p - q_pos, axis=1))
        d_neg.append(np.linalg.norm(p - q_neg, axis=1))
    return np.concatenate(d_pos), np.concatenate(d_neg)


# ------------------------------------------------------------------------------------------ figures
def draw_loss_curve(steps: dict[str, list], epochs: list[dict], fig=None):
    """Training loss per step (and its running mean) and validation recall per epoch, chance beside.

    Draws into ``fig`` (a new pyplot figure when None) and returns it; :func:`plot_loss_curve` writes
    the same figure to a PNG without touching pyplot's state (safe inside a notebook).
    """
    from matplotlib.ticker import MaxNLocator

    if fig is None:
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(11, 4))
    ax_loss, ax_rec = fig.subplots(1, 2)
    if steps["step"]:
        x, y = np.asarray(steps["step"]), np.asarray(steps["loss"])
        ax_loss.plot(x, y, lw=0.6, alpha=0.4, label="loss per step")
        w = max(1, min(50, len(y) // 10))
        if len(y) >= w:
            smooth = np.convolve(y, np.ones(w) / w, mode="valid")
            ax_loss.plot(x[w - 1:], smooth, lw=1.5, label=f"running mean ({w} steps)")
        ax_loss.axhline(math.log(2), color="grey", ls=":", lw=1, label="ln 2 (d_pos = d_neg)")
        ax_loss.legend(fontsize=8)
    else:
        ax_loss.text(0.5, 0.5, "no step yet", ha="center", va="center", transform=ax_loss.transAxes)
    ax_loss.set(xlabel="step", ylabel="soft-margin triplet loss", title="training loss")
    val = [e for e in epochs if e.get("val")]
    if val:
        ep = [e["epoch"] + 1 for e in val]
        for k, style in ((1, "o-"), (5, "s-")):
            ax_rec.plot(ep, [e["val"][f"recall@{k}"] for e in val], style, label=f"recall@{k}")
            ax_rec.plot(ep, [e["val"][f"chance@{k}"] for e in val], style[0] + ":", color="grey",
                        label=f"chance@{k}")
        ax_rec.set_ylim(0, 1)
        ax_rec.xaxis.set_major_locator(MaxNLocator(integer=True))   # epochs are whole: no 1.2, 1.4
        ax_rec.legend(fontsize=8)
    else:
        ax_rec.text(0.5, 0.5, "no validation yet", ha="center", va="center", transform=ax_rec.transAxes)
    ax_rec.set(xlabel="epoch", ylabel="recall", title="validation: patch -> volumes of its submap")
    fig.tight_layout()
    return fig


def plot_loss_curve(steps: dict[str, list], epochs: list[dict], path: str | os.PathLike) -> Path:
    """:func:`draw_loss_curve` as a PNG (a pyplot-free Figure: no backend switch, no open figures)."""
    from matplotlib.figure import Figure

    fig = draw_loss_curve(steps, epochs, fig=Figure(figsize=(11, 4)))
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path


def validation_triplets(root: str | os.PathLike, num_points: int, split: str = "val", seed: int = 0):
    """Held-out triplets of a dataset split for distance histograms (:func:`sample_distances`).

    Negatives are any other volume of the split but never one within 2 m of the positive's keypoint
    (``exclude_false_negatives``): a histogram of d_neg should not contain the same place seen again.
    """
    return TripletDataset(root, split=split, num_points=num_points, seed=seed, negatives="any",
                          exclude_false_negatives=True)


def triplet_accuracy(d_pos, d_neg) -> float:
    """Share of triplets whose positive is closer to the anchor than the negative (0.5 = chance)."""
    d_pos, d_neg = np.asarray(d_pos, np.float64), np.asarray(d_neg, np.float64)
    if d_pos.shape != d_neg.shape or d_pos.size == 0:
        raise ConfigError(f"d_pos {d_pos.shape} and d_neg {d_neg.shape} must be non-empty and of one shape")
    return float(np.mean(d_pos < d_neg))


def plot_distance_histograms(distances: dict[str, tuple], alpha: float = 5.0, fig=None):
    """One panel per entry ``{title: (d_pos, d_neg)}``: histograms of both distances, the triplet
    accuracy and the mean loss in the title. Each panel's bins span its own data (distances between
    unit vectors lie in [0, 2], but a network often uses a narrow band of it)."""
    if fig is None:
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(5.2 * max(1, len(distances)), 3.6))
    axes = np.atleast_1d(fig.subplots(1, max(1, len(distances))))
    for ax, (title, (d_pos, d_neg)) in zip(axes, distances.items()):
        d_pos, d_neg = np.asarray(d_pos), np.asarray(d_neg)
        both = np.concatenate([d_pos, d_neg])
        pad = max(1e-3, 0.05 * float(np.ptp(both)))
        bins = np.linspace(max(0.0, both.min() - pad), min(2.0, both.max() + pad), 41)
        ax.hist(d_pos, bins=bins, alpha=0.6, color="tab:green", label=f"d_pos (mean {d_pos.mean():.2f})")
        ax.hist(d_neg, bins=bins, alpha=0.6, color="tab:red", label=f"d_neg (mean {d_neg.mean():.2f})")
        loss = float(np.mean(np.logaddexp(0.0, alpha * (d_pos - d_neg))))
        ax.set(title=f"{title}\nd_pos < d_neg for {triplet_accuracy(d_pos, d_neg):.0%}, loss {loss:.3f}",
               xlabel="descriptor distance")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("triplets")
    fig.tight_layout()
    return fig


def nearest_neighbours(model: MatchNet, val_set, n: int = 4, k: int = 3, seed: int = 0) -> list[dict]:
    """``n`` random patches of a retrieval set and their ``k`` nearest volumes of the same submap.

    Each example: ``patch`` (3, H, W) uint8, ``group``, ``patch_index`` (global), ``retrieved`` (k,)
    global volume indices nearest first, ``distances`` (k,), ``correct`` (k,) bool (the retrieved
    volume is the patch's ground-truth pair), ``true_volume`` (global index), ``true_rank`` (0-based
    rank of the true volume among all volumes of the submap) and ``volumes`` (k + 1, N, 3): the
    retrieved volumes then the true one (for :func:`plot_nearest_neighbours`).
    """
    groups = [g for g in val_set.groups if len(g["patches"]) and len(g["volumes"])]
    if not groups:
        raise ConfigError("the retrieval set has no patches to query")
    g = rng(seed, "nearest-neighbours")
    flat = [(gi, j) for gi, grp in enumerate(groups) for j in range(len(grp["patches"]))]
    picks = sorted(g.choice(len(flat), min(n, len(flat)), replace=False).tolist())
    examples = []
    cache: dict[int, tuple] = {}
    for p in picks:
        gi, j = flat[p]
        grp = groups[gi]
        if gi not in cache:
            vols = val_set.volumes(grp["volumes"])
            cache[gi] = (vols, model.embed_volumes(vols))
        vols, db = cache[gi]
        patch = val_set.patches(grp["patches"][j:j + 1])
        q = model.embed_patches(patch)
        idx, sq = top_k(q, db, k)
        true_local = int(grp["true"][j])
        examples.append({"patch": patch[0], "group": gi, "patch_index": int(grp["patches"][j]),
                         "run": grp.get("run"), "submap": grp.get("submap"),
                         "retrieved": np.asarray(grp["volumes"])[idx[0]], "distances": np.sqrt(sq[0]),
                         "correct": idx[0] == true_local, "true_volume": int(grp["volumes"][true_local]),
                         "true_rank": int(rank_of_true(q, db, np.array([true_local]))[0]),
                         "num_volumes": len(grp["volumes"]),
                         "volumes": np.concatenate([vols[idx[0]], vols[true_local:true_local + 1]])})
    return examples


def plot_nearest_neighbours(examples: list[dict], fig=None):
    """Rows: a patch, its retrieved volumes as point clouds (green title = its true pair, red = not),
    and the true volume with its rank among the submap's volumes."""
    if fig is None:
        import matplotlib.pyplot as plt

        k = max((len(e["retrieved"]) for e in examples), default=3)
        fig = plt.figure(figsize=(2.4 * (k + 2), 2.5 * max(1, len(examples))))
    k = max((len(e["retrieved"]) for e in examples), default=3)
    cols = k + 2
    for i, ex in enumerate(examples):
        ax = fig.add_subplot(len(examples), cols, i * cols + 1)
        ax.imshow(np.asarray(ex["patch"]).transpose(1, 2, 0))
        ax.set_title(f"patch {ex['patch_index']}\n{ex['num_volumes']} volumes in its submap", fontsize=8)
        ax.set_axis_off()
        for c in range(len(ex["retrieved"]) + 1):
            ax = fig.add_subplot(len(examples), cols, i * cols + 2 + c, projection="3d")
            v = ex["volumes"][c]
            v = v[(v != 0).any(1)]
            ax.scatter(v[:, 0], v[:, 1], v[:, 2], s=1, c=v[:, 2], cmap="viridis", vmin=-1, vmax=1)
            if c < len(ex["retrieved"]):
                ok = bool(ex["correct"][c])
                ax.set_title(f"top-{c + 1}: {'correct' if ok else 'wrong'}\nd = {ex['distances'][c]:.2f}",
                             fontsize=8, color="tab:green" if ok else "tab:red")
            else:
                ax.set_title(f"true volume\nrank {ex['true_rank'] + 1} of {ex['num_volumes']}", fontsize=8)
            ax.set(xlim=(-1, 1), ylim=(-1, 1), zlim=(-1, 1), xticks=[], yticks=[], zticks=[])
            ax.set_box_aspect((1, 1, 1))
            ax.view_init(elev=20, azim=-60)
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------------------- training
def _versions() -> dict:
    return {"mmn": str(__version__), "torch": str(torch.__version__), "numpy": str(np.__version__)}


def _batch_step_seed(seed: int, what: str, step: int, rank: int) -> int:
    return derive_seed(seed, what, step, rank) & ((1 << 63) - 1)


def train(config: TrainConfig, dataset=None, val_set=None, command: str | None = None) -> TrainResult:
    """Train (or ``config.resume``) a MatchNet; the Python face of ``python -m mmn train``.

    A run is a sequence of named steps on one :class:`RunState`: :func:`start_run` (resume or start,
    model, optimiser, data, run folder), then per epoch :func:`epoch_loader`, :func:`train_step` per
    batch and :func:`end_epoch`, then :func:`finish_run`.

    Args:
        config: the run; ``None`` fields take the model preset's training defaults.
        dataset: replaces the training set ``config.data`` names (the ``TripletDataset`` interface).
        val_set: replaces the validation set (the ``RetrievalSet`` interface); ``False`` disables
            validation.
        command: the command recorded in the run folder (default: the equivalent CLI command).

    Returns:
        A :class:`TrainResult`.
    """
    cfg = config.resolved()
    ddp = setup_distributed(cfg.device)
    try:
        state = start_run(cfg, ddp, dataset, val_set, command)
        for epoch in state.epoch_bar:
            if state.stopped:
                break
            for batch in epoch_loader(state, epoch):
                train_step(state, epoch, batch)
                if state.stopped:
                    break
                if cfg.checkpoint_every and state.global_step % cfg.checkpoint_every == 0:
                    save_last(state)
            state.batch_bar.close()
            if state.epoch_batch < state.batches_per_epoch:
                break                    # stopped by --max-steps part-way through the epoch
            end_epoch(state, epoch)
        return finish_run(state)
    finally:
        if ddp.initialised_here and dist.is_initialized():
            dist.destroy_process_group()


@dataclass
class RunState:
    """Everything one training run carries from step to step.

    What a checkpoint stores (model, optimiser, history, position) and what this call measures
    (data wait, throughput). ``epoch`` / ``epoch_batch`` is where a resume would continue: the epoch
    and the batches done in it; ``saved_step`` the step whose state is on disk.
    """

    cfg: TrainConfig
    ddp: Dist
    run_dir: Path
    model_config: ModelConfig
    model: MatchNet
    net: torch.nn.Module                  # the model, wrapped for data-parallel runs
    optimizer: torch.optim.Optimizer
    dataset: Any
    val_set: Any
    commands: list[str]
    steps: dict[str, list]
    epochs_log: list[dict]
    best: dict | None
    start_epoch: int
    start_batch: int
    global_step: int
    batches_per_epoch: int
    per_replica: int
    log_file: Any = None
    epoch: int = 0
    epoch_batch: int = 0
    saved_step: int = 0
    wait_total: float = 0.0
    step_total: float = 0.0
    triplets_here: int = 0
    epoch_bar: Any = None
    batch_bar: Any = None
    t_prev: float = 0.0

    @property
    def last_path(self) -> Path:
        return self.run_dir / "last.pt"

    @property
    def best_path(self) -> Path:
        return self.run_dir / "best.pt"

    @property
    def stopped(self) -> bool:
        """--max-steps reached."""
        return self.cfg.max_steps is not None and self.global_step >= self.cfg.max_steps

    @property
    def data_wait_share(self) -> float:
        return self.wait_total / max(self.step_total, 1e-9)

    @property
    def triplets_per_second(self) -> float:
        return self.triplets_here / max(self.step_total, 1e-9)

    def metrics(self) -> dict:
        return _metrics(self.epochs_log, self.best)

    def checkpoint_payload(self, metrics: dict | None = None) -> dict:
        """What ``last.pt`` / ``best.pt`` hold at the current position."""
        cols = list(STEP_COLUMNS)
        table = torch.tensor([self.steps[c] for c in cols], dtype=torch.float64).T.reshape(-1, len(cols))
        return {"format": CHECKPOINT_FORMAT, "model_state": self.model.state_dict(),
                "model_config": self.model_config.to_dict(), "train_config": dataclasses.asdict(self.cfg),
                "metrics": self.metrics() if metrics is None else metrics, "command": self.commands[0],
                "commands": self.commands, "seed": self.cfg.seed, "epoch": self.epoch,
                "epoch_batch": self.epoch_batch, "step": self.global_step, "world_size": self.ddp.world_size,
                "optimizer_state": self.optimizer.state_dict(), "rng": _rng_states(),
                "history": {"step_columns": cols, "steps": table, "epochs": self.epochs_log},
                "versions": _versions()}


def read_resume_checkpoint(cfg: TrainConfig, run_dir: Path) -> dict | None:
    """The run's ``last.pt`` when ``cfg.resume`` (its configuration must match), else None.

    Raises:
        ConfigError: a resume whose configuration differs in a field that changes what a step
            computes, or a fresh run into a folder that already holds one (without ``overwrite``).
    """
    if not cfg.resume:
        if (run_dir / "last.pt").exists() and not cfg.overwrite:
            raise ConfigError(f"{run_dir} already holds a run (last.pt): pass --resume to continue it, "
                              "--overwrite to start afresh, or choose another --out")
        return None
    ckpt = read_checkpoint(run_dir / "last.pt", map_location="cpu")
    # the stored configuration wins, except the fields that do not change a step
    stored = TrainConfig(**{"precision": "fp32", **ckpt["train_config"], "progress": cfg.progress})
    diffs = [f"{f.name}: run {getattr(stored, f.name)!r}, now {getattr(cfg, f.name)!r}"
             for f in dataclasses.fields(cfg)
             if f.name not in RESUMABLE_CHANGES and getattr(stored, f.name) != getattr(cfg, f.name)
             and not (f.name == "precision" and cfg.precision == "auto")]     # auto: the run's own
    if diffs:
        raise ConfigError("--resume with a different configuration than the run in "
                          f"{run_dir}: " + "; ".join(diffs))
    return ckpt


def build_model(cfg: TrainConfig, model_config: ModelConfig, fresh: bool, ddp: Dist):
    """(model, model config, Adam optimiser): the same initialisation on every rank, optionally
    ImageNet VGG16 convolutions or a kit checkpoint's weights (``cfg.init``; a fresh run only: a
    resume takes its own)."""
    torch.manual_seed(derive_seed(cfg.seed, "init"))
    model = MatchNet(model_config)
    if cfg.init and fresh:
        load_model_state(model, cfg.init)        # a CheckpointError names the file if it does not fit
        model_config = model.config
    elif cfg.vgg_weights and fresh:
        network.load_vgg16_weights(model, cfg.vgg_weights)
        model_config = model.config
    elif fresh and not model_config.batch_norm and model_config.image_weights is None and ddp.is_main:
        warnings.warn("training without batch norm from scratch (no --vgg-weights): the paper started "
                      "from ImageNet VGG16 weights, and in our measurements a from-scratch model without "
                      "batch norm stayed at chance recall; consider --vgg-weights or the cpu preset",
                      MMNWarning)
    model.to(ddp.device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=(0.9, 0.999))
    return model, model_config, optimizer


def _restore_history(ckpt: dict) -> tuple[dict[str, list], list[dict], dict | None]:
    steps: dict[str, list] = {c: [] for c in STEP_COLUMNS}
    hist = ckpt["history"]
    table = hist["steps"]
    for j, c in enumerate(hist["step_columns"]):
        steps[c] = table[:, j].tolist()
    for c in ("step", "epoch", "batch"):
        steps[c] = [int(s) for s in steps[c]]
    return steps, list(hist["epochs"]), ckpt["metrics"].get("best")


def start_run(cfg: TrainConfig, ddp: Dist, dataset=None, val_set=None, command: str | None = None) -> RunState:
    """Step 1: resume or start, build the model and optimiser, open the data and the run folder."""
    run_dir = Path(cfg.out)
    command = command or cfg.command_line()
    ckpt = read_resume_checkpoint(cfg, run_dir)
    # the precision is resolved once, on the machine that starts the run, and stored with it, so a
    # resume elsewhere computes the same steps (runs from before the option were fp32)
    if ckpt is not None and cfg.precision == "auto":
        cfg = cfg.replace(precision=ckpt["train_config"].get("precision", "fp32"))
    else:
        cfg = cfg.replace(precision=resolve_precision(cfg.precision, ddp.device))
    if ckpt is None:
        model_config, commands = cfg.model_config(), [command]
    else:
        model_config = ModelConfig.from_dict(ckpt["model_config"])
        commands = list(ckpt.get("commands", [ckpt.get("command", "")])) + [command]
    model, model_config, optimizer = build_model(cfg, model_config, ckpt is None, ddp)

    if dataset is None or val_set is None:
        own_train, own_val = open_datasets(cfg, model_config.num_points,
                                           with_val=val_set is None and cfg.val_every > 0)
        dataset = own_train if dataset is None else dataset
        val_set = own_val if val_set is None else val_set
    if val_set is False or cfg.val_every <= 0:
        val_set = None
    if len(dataset) == 0:
        raise ConfigError("the training set is empty")

    steps: dict[str, list] = {c: [] for c in STEP_COLUMNS}
    epochs_log, best, position = [], None, (0, 0, 0)
    if ckpt is not None:
        load_model_state(model, ckpt)
        optimizer.load_state_dict(ckpt["optimizer_state"])
        _set_rng_states(ckpt["rng"])
        steps, epochs_log, best = _restore_history(ckpt)
        position = (ckpt["epoch"], ckpt["epoch_batch"], ckpt["step"])

    net = model
    if ddp.enabled:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[ddp.device.index] if ddp.device.type == "cuda" else None)
    per_replica = math.ceil(len(dataset) / ddp.world_size)
    if cfg.epoch_size is not None:
        per_replica = min(per_replica, math.ceil(cfg.epoch_size / ddp.world_size))
    state = RunState(cfg=cfg, ddp=ddp, run_dir=run_dir, model_config=model_config, model=model, net=net,
                     optimizer=optimizer, dataset=dataset, val_set=val_set, commands=commands, steps=steps,
                     epochs_log=epochs_log, best=best, start_epoch=position[0], start_batch=position[1],
                     global_step=position[2], batches_per_epoch=math.ceil(per_replica / cfg.batch_size),
                     per_replica=per_replica, epoch=position[0], epoch_batch=position[1],
                     saved_step=position[2])
    open_run_folder(state, fresh=ckpt is None)
    state.epoch_bar = progress(range(state.start_epoch, cfg.epochs), desc="epochs",
                               disable=not (cfg.progress and ddp.is_main))
    return state


def open_run_folder(state: RunState, fresh: bool) -> None:
    """Write ``config.json`` and the log so far (the main rank); a fresh run clears an old one's files."""
    state.run_dir.mkdir(parents=True, exist_ok=True)
    if not state.ddp.is_main:
        return
    log_path = state.run_dir / "log.jsonl"
    if fresh:   # nothing of an overwritten run may survive
        for name in ("last.pt", "best.pt", "metrics.json", "replicas.json", "loss_curve.png"):
            (state.run_dir / name).unlink(missing_ok=True)
    record = {"train": dataclasses.asdict(state.cfg), "model": state.model_config.to_dict(),
              "command": state.commands[0], "commands": state.commands,
              "world_size": state.ddp.world_size, "versions": _versions()}
    if state.cfg.init:      # which weights the run started from (a resume keeps the first record)
        old = state.run_dir / "config.json"
        record["init_sha256"] = (file_sha256(state.cfg.init) if fresh or not old.exists()
                                 else json.loads(old.read_text()).get("init_sha256"))
    write_json_atomic(state.run_dir / "config.json", record)
    # the log restarts from the checkpoint's history, so it never holds steps that were undone
    write_text_atomic(log_path, "".join(json.dumps(r) + "\n" for r in _log_records(state.steps, state.epochs_log)))
    state.log_file = open(log_path, "a")


def epoch_loader(state: RunState, epoch: int) -> DataLoader:
    """Step 2: the epoch's batches, from (seed, epoch), starting where a resumed epoch stopped."""
    cfg, ddp, dataset = state.cfg, state.ddp, state.dataset
    first_batch = state.start_batch if epoch == state.start_epoch else 0
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)
    sampler = ResumableDistributedSampler(dataset, ddp.world_size, ddp.rank, cfg.seed,
                                          start=first_batch * cfg.batch_size, per_replica=state.per_replica)
    sampler.set_epoch(epoch)
    loader = DataLoader(dataset, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.num_workers,
                        pin_memory=ddp.device.type == "cuda",
                        generator=torch.Generator().manual_seed(derive_seed(cfg.seed, "loader", epoch, ddp.rank)),
                        worker_init_fn=_worker_init if cfg.num_workers else None)
    state.model.train()
    state.batch_bar = progress(total=state.batches_per_epoch, initial=first_batch,
                               desc=f"epoch {epoch + 1}/{cfg.epochs}", leave=False,
                               disable=not (cfg.progress and ddp.is_main))
    state.epoch_batch = first_batch
    state.t_prev = time.perf_counter()
    return loader


def train_step(state: RunState, epoch: int, batch: dict) -> dict:
    """Step 3: one optimiser step on a batch of triplets; returns its log record."""
    cfg, ddp = state.cfg, state.ddp
    t_data = time.perf_counter()
    # everything random in the step comes from (seed, step, rank): resume is bitwise exact
    torch.manual_seed(_batch_step_seed(cfg.seed, "dropout", state.global_step, ddp.rank))
    aug = torch.Generator(device="cpu").manual_seed(_batch_step_seed(cfg.seed, "augment", state.global_step, ddp.rank))
    anchor = batch["anchor"]
    positive, negative = batch["positive"].float(), batch["negative"].float()
    if cfg.augment:
        positive, negative = augment_volumes(positive, aug), augment_volumes(negative, aug)
    anchor = anchor.to(ddp.device, non_blocking=True)
    positive = positive.to(ddp.device, non_blocking=True)
    negative = negative.to(ddp.device, non_blocking=True)
    with autocast(cfg.precision, ddp.device):          # bf16 matrix units where the run chose them
        p, q_pos, q_neg = state.net(anchor, positive, negative)
    p, q_pos, q_neg = p.float(), q_pos.float(), q_neg.float()   # the loss in fp32 (a no-op in fp32)
    loss, d_pos, d_neg = network.triplet_loss(
        p, q_pos, q_neg, alpha=cfg.alpha, hard_negatives=cfg.hard_negatives,
        volume_id=batch.get("volume_id"), neg_volume_id=batch.get("neg_volume_id"),
        all_negatives=cfg.all_negatives)
    state.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    state.optimizer.step()
    loss_value = float(loss.detach())
    if not math.isfinite(loss_value):
        raise ConfigError(f"the loss became {loss_value} at step {state.global_step}; lower the learning rate")
    state.global_step += 1
    state.epoch, state.epoch_batch = epoch, state.epoch_batch + 1
    t_end = time.perf_counter()
    wait, total = t_data - state.t_prev, t_end - state.t_prev
    state.t_prev = t_end
    state.wait_total += wait
    state.step_total += total
    state.triplets_here += len(anchor) * ddp.world_size
    record = {"step": state.global_step, "epoch": epoch, "loss": loss_value, "d_pos": float(d_pos.detach().mean()),
              "d_neg": float(d_neg.detach().mean()), "data_s": wait, "step_s": total, "batch": len(anchor)}
    for c in STEP_COLUMNS:
        state.steps[c].append(record[c])
    if state.log_file:
        state.log_file.write(json.dumps({"kind": "step", **record}) + "\n")
    state.batch_bar.update(1)
    state.batch_bar.set_postfix(loss=f"{loss_value:.3f}", wait=f"{state.data_wait_share:.0%}")
    return record


def save_last(state: RunState) -> None:
    """The mid-epoch checkpoint (every ``checkpoint_every`` steps)."""
    if state.ddp.is_main:
        state.log_file.flush()
        save_checkpoint(state.last_path, state.checkpoint_payload())
    state.saved_step = state.global_step


def end_epoch(state: RunState, epoch: int) -> dict:
    """Step 4: validation, the epoch's log record, checkpoints and the loss curve."""
    cfg, ddp, steps = state.cfg, state.ddp, state.steps
    state.epoch, state.epoch_batch = epoch + 1, 0
    # from the history, so that a resumed epoch reports the same mean as an uninterrupted one
    epoch_losses = [l for l, e in zip(steps["loss"], steps["epoch"]) if e == epoch]
    record = {"epoch": epoch, "step": state.global_step,
              "train_loss": float(np.mean(epoch_losses)) if epoch_losses else float("nan"),
              "data_wait_share": state.data_wait_share}
    if state.val_set is not None and ddp.is_main and ((epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs):
        record["val"] = evaluate_retrieval(state.model, state.val_set, progress_bar=cfg.progress)
    state.epochs_log.append(record)
    if ddp.is_main:
        improved = "val" in record and _better(record["val"], state.best)
        if improved:
            state.best = {"epoch": epoch, "step": state.global_step, **record["val"]}
        state.log_file.write(json.dumps({"kind": "epoch", **record}) + "\n")
        state.log_file.flush()
        payload = state.checkpoint_payload()
        save_checkpoint(state.last_path, payload)
        if improved:
            save_checkpoint(state.best_path, payload)
        plot_loss_curve(steps, state.epochs_log, state.run_dir / "loss_curve.png")
        if "val" in record:
            v = record["val"]
            state.epoch_bar.set_postfix(r1=f"{v['recall@1']:.2f}", r5=f"{v['recall@5']:.2f}",
                                        chance5=f"{v['chance@5']:.2f}")
    state.saved_step = state.global_step
    if ddp.enabled:
        dist.barrier()
    return record


def finish_run(state: RunState) -> TrainResult:
    """Step 5 (finished, or stopped by --max-steps): the last checkpoint, metrics, replica check."""
    ddp = state.ddp
    if ddp.is_main:
        if state.global_step != state.saved_step:
            save_checkpoint(state.last_path, state.checkpoint_payload())
        plot_loss_curve(state.steps, state.epochs_log, state.run_dir / "loss_curve.png")
        write_json_atomic(state.run_dir / "metrics.json",
                          {**state.metrics(), "step": state.global_step, "data_wait_share": state.data_wait_share,
                           "triplets_per_second": state.triplets_per_second})
        state.log_file.close()
    if ddp.enabled:
        hashes = [None] * ddp.world_size
        dist.all_gather_object(hashes, parameter_hash(state.model))
        if ddp.is_main:
            write_json_atomic(state.run_dir / "replicas.json",
                              {"world_size": ddp.world_size, "step": state.global_step,
                               "parameter_sha256": hashes, "identical": len(set(hashes)) == 1})
            if len(set(hashes)) != 1:
                warnings.warn(f"data-parallel replicas diverged: {hashes}", MMNWarning)
        dist.barrier()
    return TrainResult(run_dir=state.run_dir, model=state.model, model_config=state.model_config,
                       config=state.cfg, steps=state.steps, epochs=state.epochs_log, metrics=state.metrics(),
                       last_checkpoint=state.last_path if state.last_path.exists() else None,
                       best_checkpoint=state.best_path if state.best_path.exists() else None,
                       data_wait_share=state.data_wait_share, triplets_per_second=state.triplets_per_second)


def _worker_init(worker_id: int) -> None:
    # workers get torch's per-worker seed (from the loader's seeded generator); numpy and random follow it
    seed = torch.initial_seed() % (1 << 32)
    np.random.seed(seed)
    random.seed(seed)
    torch.set_num_threads(1)


def _better(val: dict, best: dict | None) -> bool:
    if best is None:
        return True
    return (val["recall@5"], val["recall@1"]) > (best["recall@5"], best["recall@1"])


def _metrics(epochs_log: list[dict], best: dict | None) -> dict:
    last_val = next((e for e in reversed(epochs_log) if "val" in e), None)
    return {"last": None if last_val is None else {"epoch": last_val["epoch"], "step": last_val["step"],
                                                   **last_val["val"]},
            "best": best,
            "train_loss": epochs_log[-1]["train_loss"] if epochs_log else None}


def _log_records(steps: dict[str, list], epochs_log: list[dict]):
    by_step = {e["step"]: e for e in epochs_log}
    for i in range(len(steps["step"])):
        rec = {c: steps[c][i] for c in STEP_COLUMNS}
        yield {"kind": "step", **rec}
        if rec["step"] in by_step:
            yield {"kind": "epoch", **by_step.pop(rec["step"])}
    for e in by_step.values():
        yield {"kind": "epoch", **e}


# ------------------------------------------------------------------------------------------------ CLI
def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    import textwrap

    class Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
        pass

    epilog = "presets:\n" + "\n".join(
        textwrap.fill(f"{name}: batch {t['batch_size']}, lr {t['lr']:g}, {t['epochs']} epochs. Differs from "
                      f"the paper: {configs.get('model', name).differs_from_paper}", 96,
                      initial_indent="  ", subsequent_indent="    ")
        for name, t in TRAINING_DEFAULTS.items())
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0], epilog=epilog,
                                formatter_class=Formatter)
    p.add_argument("--dataset", dest="data", default="synthetic:2000",
                   help="dataset folder written by 'python -m mmn dataset', or synthetic:N")
    p.add_argument("--data", dest="data", help=argparse.SUPPRESS)   # the flag's name before --dataset
    p.add_argument("--extra-dataset", dest="extra_data", action="append", default=[], metavar="FOLDER",
                   help="another dataset folder whose training split joins --dataset's (e.g. another "
                        "world's); repeatable; validation stays on --dataset's")
    p.add_argument("--model-preset", default="cpu", choices=configs.names("train"), dest="preset",
                   help="model + training preset")
    p.add_argument("--preset", dest="preset", choices=configs.names("train"),
                   help=argparse.SUPPRESS)      # the flag's name before the rename: recorded commands run
    p.add_argument("--out", default="runs/matchnet", help="run folder (checkpoints, logs, figure)")
    p.add_argument("--descriptor-dim", type=int, default=None, help="D (paper: 64, 128, 256); preset's if omitted")
    p.add_argument("--epochs", type=int, default=None, help="preset's if omitted")
    p.add_argument("--batch-size", type=int, default=None, help="per process; preset's if omitted")
    p.add_argument("--lr", type=float, default=None, help=f"Adam rate (paper {PAPER_LEARNING_RATE}); preset's if omitted")
    p.add_argument("--alpha", type=float, default=5.0, help="soft-margin weight")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue the run in --out from last.pt")
    p.add_argument("--overwrite", action="store_true", help="start afresh even if --out holds a run")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps in total")
    p.add_argument("--epoch-size", type=int, default=None,
                   help="triplets per epoch: a fresh seeded subset of the training pairs each epoch, so that "
                        "a large dataset is still validated and checkpointed often (default: all pairs)")
    p.add_argument("--train-places", type=float, default=None, metavar="SHARE",
                   help="train on a seeded share (0, 1] of the training places only (data-scaling studies)")
    p.add_argument("--train-traversals", type=int, default=None, metavar="N",
                   help="train on N of the training traversals only, every place of each (conditions per place)")
    p.add_argument("--hard-negatives", action="store_true", help="in-batch hardest negatives (beyond the paper)")
    p.add_argument("--all-negatives", action="store_true",
                   help="the loss over every in-batch volume of another keypoint, B - 1 negatives per anchor "
                        "instead of one (beyond the paper)")
    p.add_argument("--exclude-false-negatives", action="store_true",
                   help="ask the dataset not to draw negatives that may show the same place")
    p.add_argument("--vgg-weights", default=None, help="torchvision-format VGG16 state dict (ImageNet conv1-4)")
    p.add_argument("--init", default=None, metavar="CHECKPOINT",
                   help="start a fresh run from a kit checkpoint's weights (fine-tuning; the model preset "
                        "must give the same architecture); a fresh optimiser, the run's own seed")
    p.add_argument("--no-augment", dest="augment", action="store_false", help="no volume rotation/jitter")
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--val-every", type=int, default=1, help="validate every N epochs (0 = never)")
    p.add_argument("--val-split", default="val", help="the dataset split used for validation")
    p.add_argument("--checkpoint-every", type=int, default=500, help="also write last.pt every N steps (0: epoch ends)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="auto: bf16 autocast where the hardware has bf16 units (AMX CPUs, CUDA), else fp32; "
                        "chosen when the run starts and kept on resume (default auto; $MMN_PRECISION overrides auto)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    p.add_argument("--export", metavar="CHECKPOINT", default=None,
                   help="instead of training: write an inference-only fp16 copy of CHECKPOINT to --out")
    p.add_argument("--held-out-recall", metavar="JSON", default=None,
                   help="with --export: add this held-out recall to the copy's metrics (a recall curve, or a "
                        "data-scaling study record or evaluate/demo results.json holding one)")
    p.add_argument("--held-out-dataset", metavar="TEXT", default=None,
                   help="with --held-out-recall: which held-out traversal it was measured on, in words")
    return p


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(prog).parse_args(argv)
    if args.held_out_recall and not args.export:
        raise ConfigError("--held-out-recall goes with --export (it adds metrics to an exported copy)")
    if args.export:
        extra = held_out_metrics(args.held_out_recall, args.held_out_dataset) if args.held_out_recall else None
        dst = export_checkpoint(args.export, args.out, extra_metrics=extra)
        print(f"wrote {dst} ({dst.stat().st_size / 1e6:.1f} MB)")
        return 0
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    config = TrainConfig(**{k: v for k, v in vars(args).items() if k in fields})
    command = shlex.join(["python", "-m", "mmn", "train"] + argv)
    result = train(config, command=command)
    if int(os.environ.get("RANK", "0")) == 0:
        m = result.metrics
        line = f"done: {len(result.steps['step'])} steps, {result.triplets_per_second * 60:.0f} triplets/min, " \
               f"data wait {result.data_wait_share:.0%}"
        if m.get("last"):
            last = m["last"]
            line += (f"; validation recall@1 {last['recall@1']:.3f} (chance {last['chance@1']:.3f}), "
                     f"recall@5 {last['recall@5']:.3f} (chance {last['chance@5']:.3f})")
        print(line)
        print(f"run folder: {result.run_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "train"))
