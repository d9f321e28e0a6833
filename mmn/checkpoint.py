"""The MatchNet checkpoint: its format, saving and loading, export, the shipped default.

A checkpoint is a dict of tensors and plain containers (``format`` = :data:`CHECKPOINT_FORMAT`),
always read with ``torch.load(..., weights_only=True)``: model state, model config, training config,
metrics, command, seed, epoch, step, and for a training checkpoint the optimiser and RNG states.
``mmn.train`` writes them; every stage that uses a trained network reads them through here.

Example:
    >>> from mmn.checkpoint import default_checkpoint, load_checkpoint
    >>> model, ckpt = load_checkpoint(default_checkpoint())      # doctest: +SKIP
    >>> ckpt["command"]                                           # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import torch

from .errors import CheckpointError, ConfigError, MissingFileError
from .network import MatchNet, ModelConfig
from .utils import atomic_path, read_json


CHECKPOINT_FORMAT = "mmn-matchnet-checkpoint/1"


def parameter_hash(model: torch.nn.Module) -> str:
    """sha256 over the bit patterns of all parameters (not buffers: batch-norm running statistics are
    per rank between DDP's broadcasts), in registration order."""
    h = hashlib.sha256()
    for name, t in model.named_parameters():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a checkpoint file's bytes (which file a run started from)."""
    path = Path(path)
    if not path.exists():
        raise MissingFileError("checkpoint not found", path)
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, payload: dict) -> Path:
    """Write a checkpoint atomically (temporary name, then rename)."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        # through a file object: torch names the zip's records after a path it is given (here the
        # random temporary name), so the same payload would not give the same bytes
        torch.save(payload, f)
    return path


def read_checkpoint(path: str | os.PathLike, map_location=None) -> dict:
    """A checkpoint's dict, loaded with ``weights_only=True``; clear errors for missing or foreign files."""
    path = Path(path)
    if not path.exists():
        raise MissingFileError("checkpoint not found", path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise CheckpointError(f"not a readable weights-only torch checkpoint ({type(e).__name__}: {e})", path) from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"not an mmn MatchNet checkpoint (format {found!r}, expected {CHECKPOINT_FORMAT!r})", path)
    for key in ("model_state", "model_config"):
        if key not in ckpt:
            raise CheckpointError(f"checkpoint lacks {key!r}", path)
    return ckpt


ARCHITECTURE_FIELDS = ("descriptor_dim", "image_width", "point_width", "input_tnet", "feature_tnet", "batch_norm")


def load_model_state(model: MatchNet, ckpt: dict | str | os.PathLike) -> MatchNet:
    """Load a checkpoint's weights into ``model``; a :class:`CheckpointError` says what does not fit."""
    path = None
    if not isinstance(ckpt, dict):
        path, ckpt = ckpt, read_checkpoint(ckpt, map_location="cpu")
    stored = ckpt["model_config"]
    diffs = [f"{k}: checkpoint {stored.get(k)!r}, model {getattr(model.config, k)!r}"
             for k in ARCHITECTURE_FIELDS if stored.get(k) != getattr(model.config, k)]
    if diffs:
        raise CheckpointError("checkpoint does not fit the model (different architecture): " + "; ".join(diffs), path)
    try:
        model.load_state_dict(ckpt["model_state"], strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint weights do not fit the model: {e}", path) from e
    # the input normalisation is part of what the weights expect
    model.image_branch.input_norm = stored.get("input_norm", model.config.input_norm)
    model.config = model.config.replace(input_norm=model.image_branch.input_norm)
    return model


#: The checkpoint shipped with the kit (trained by ``python -m mmn train`` on the large world, then
#: fine-tuned with ``--init`` on the training splits of the small world and of four other small
#: cities, ``--extra-dataset``, and measured on the small world's held-out traversal; the commands,
#: seeds and metrics are recorded inside it and in ``data/checkpoints/README.md``).
#: ``matchnet_large.pt`` beside it is its starting point.
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent.parent / "data" / "checkpoints" / "matchnet_large_ft_cities.pt"


def default_checkpoint() -> Path | None:
    """The shipped checkpoint's path (``$MMN_CHECKPOINT`` overrides it), or None when absent."""
    env = os.environ.get("MMN_CHECKPOINT")
    path = Path(env) if env else SHIPPED_CHECKPOINT
    return path if path.is_file() else None


def load_checkpoint(path: str | os.PathLike, map_location=None) -> tuple[MatchNet, dict]:
    """Rebuild the model from a checkpoint's stored config and load its weights: ``(model, ckpt)``."""
    ckpt = read_checkpoint(path, map_location=map_location)
    try:
        config = ModelConfig.from_dict(ckpt["model_config"])
    except (ConfigError, TypeError) as e:
        raise CheckpointError(f"checkpoint has an invalid model config ({e})", path) from e
    model = MatchNet(config)
    load_model_state(model, ckpt)
    if map_location is not None:
        model.to(map_location)
    model.eval()
    return model, ckpt


def export_checkpoint(src: str | os.PathLike, dst: str | os.PathLike, half: bool = True,
                      extra_metrics: dict | None = None) -> Path:
    """A small inference-only copy (no optimiser or RNG state; fp16 weights by default) to ship."""
    ckpt = read_checkpoint(src, map_location="cpu")
    state = {k: (v.half() if half and v.is_floating_point() else v) for k, v in ckpt["model_state"].items()}
    slim = {k: ckpt[k] for k in ("format", "model_config", "train_config", "metrics", "command", "seed",
                                 "epoch", "step", "versions") if k in ckpt}
    slim["model_state"] = state
    slim["exported_from"] = os.fspath(src)
    if extra_metrics:
        slim["metrics"] = {**slim.get("metrics", {}), **extra_metrics}
    return save_checkpoint(dst, slim)


def held_out_metrics(path: str | os.PathLike, dataset: str | None = None) -> dict:
    """The flat ``held_out_*`` metrics a shipped checkpoint carries, read from a JSON file holding a
    recall curve (:func:`mmn.retrieval.recall_curve`'s dict: ``ks``, ``recall``, ``chance``, ...),
    or a record holding one under ``heldout`` (a data-scaling study record) or ``recall`` (the
    ``results.json`` of ``python -m mmn evaluate`` or the demo).

    Raises:
        MissingFileError: no such file. DataFormatError: not JSON. ConfigError: no recall curve
        with K = 1 and 5 in it.

    Example:
        >>> extra = held_out_metrics("heldout-6400.json")           # doctest: +SKIP
        >>> export_checkpoint("run/best.pt", "shipped.pt", extra_metrics=extra)   # doctest: +SKIP
    """
    record = read_json(path)
    curve = record
    for key in ("heldout", "recall"):
        if isinstance(curve, dict) and isinstance(curve.get(key), dict):
            curve = curve[key]
    try:
        ks = [int(k) for k in curve["ks"]]
        recall = {k: float(r) for k, r in zip(ks, curve["recall"])}
        chance = {k: float(c) for k, c in zip(ks, curve["chance"])}
        out = {f"held_out_recall@{k}": recall[k] for k in (1, 5)}
        out.update({f"held_out_chance@{k}": chance[k] for k in (1, 5)})
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{path}: no recall curve with recall and chance at K = 1 and 5 ({e!r})") from e
    for key in ("pairs", "frames", "mean_volumes", "median_rank"):
        if key in curve:
            out[f"held_out_{key}"] = curve[key]
    stride = record.get("frame_stride", (record.get("info") or {}).get("frame_stride"))
    if stride is not None:
        out["held_out_frame_stride"] = stride
    if dataset is not None:
        out["held_out_dataset"] = dataset
    out["held_out_recall_curve"] = curve
    return out


def checkpoint_report(path: str | os.PathLike | None) -> str:
    """What a checkpoint records: how it was trained and every recall it carries, chance beside.

    ``path`` None or missing gives a one-line note instead of an error (notebooks show the shipped
    checkpoint when it exists: :func:`default_checkpoint`).
    """
    if path is None:
        return "no shipped checkpoint yet (mmn.checkpoint.default_checkpoint() is None): nothing to show"
    path = Path(path)
    if not path.is_file():
        return f"no checkpoint at {path}: nothing to show"
    ckpt = read_checkpoint(path, map_location="cpu")
    mc = ckpt["model_config"]
    lines = [f"checkpoint {path.name}: preset {mc.get('preset')}, D={mc.get('descriptor_dim')}, "
             f"epoch {ckpt.get('epoch')}, step {ckpt.get('step')}, seed {ckpt.get('seed')}",
             f"command: {ckpt.get('command', '?')}"]

    def walk(prefix: str, m) -> None:
        if not isinstance(m, dict):
            return
        if "recall@1" in m:
            line = _recall_line(prefix or "metrics", m)
            if "queries" in m:
                line += f", {m['queries']} queries"
            lines.append(line)
        for key, value in m.items():
            walk(f"{prefix}/{key}" if prefix else str(key), value)

    metrics = ckpt.get("metrics") or {}
    walk("", metrics)
    if "held_out_recall@1" in metrics:     # added at export (export_checkpoint's extra_metrics)
        m = {k[len("held_out_"):]: v for k, v in metrics.items() if k.startswith("held_out_")}
        details = [f"median rank {m['median_rank']:g} of ~{m.get('mean_volumes', float('nan')):.0f}"
                   if "median_rank" in m else "",
                   f"{m['pairs']} pairs of {m.get('frames', '?')} images" if "pairs" in m else "",
                   f"on {m['dataset']}" if "dataset" in m else ""]
        lines.append(", ".join([_recall_line("held-out", m, digits=4)] + [d for d in details if d]))
    return "\n".join(lines)


def _recall_line(label: str, m: dict, digits: int = 3) -> str:
    """``label: recall@1 r (chance c), recall@5 r (chance c)`` for what ``m`` holds."""
    line = f"{label}: recall@1 {m['recall@1']:.{digits}f}"
    if "chance@1" in m:
        line += f" (chance {m['chance@1']:.{digits}f})"
    if "recall@5" in m:
        line += f", recall@5 {m['recall@5']:.{digits}f}"
        if "chance@5" in m:
            line += f" (chance {m['chance@5']:.{digits}f})"
    return line


def resolve_checkpoint(path=None) -> Path:
    """``path`` if given, else the shipped checkpoint; a clear error when there is none."""
    if path is not None:
        p = Path(path)
        if not p.exists():
            raise MissingFileError("checkpoint not found", p)
        return p
    found = default_checkpoint()
    if found is None:
        raise CheckpointError("no shipped checkpoint found (data/checkpoints/matchnet_large.pt); "
                              "train one with 'python -m mmn train' and pass --checkpoint PATH")
    return found


def model_digest(model) -> str:
    """A short digest of a model's parameters (keys the descriptor cache)."""
    return parameter_hash(model)[:16]
