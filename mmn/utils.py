"""Small shared helpers: atomic writes, progress bars, seeding, the data root, open3d import."""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from .errors import DataFormatError, DependencyError, MissingFileError, MMNError


# --------------------------------------------------------------------------------------- writing
_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it to ``path`` (never half-written).

    The temporary name keeps the file's extension (``suffix``) so that writers which infer the format
    from the name (``cv2.imwrite``, ``np.save``) still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp" + suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():
            os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the usual permissions
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


#: The environment of a worker process that computes on one core (set it around the pool's start:
#: spawned processes read it when their libraries load).
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                     "MMN_THREADS": "1"}


def format_percent(x, missing: str = "n/a") -> str:
    """``0.377`` -> ``"37.7 %"``; None -> ``missing``."""
    return missing if x is None else f"{100 * x:.1f} %"


@contextlib.contextmanager
def temporary_environ(updates: dict | None) -> Iterator[None]:
    """Set environment variables for the duration of a block (child processes inherit them), then
    restore the previous values (removing those that were unset)."""
    updates = dict(updates or {})
    saved = {k: os.environ.get(k) for k in updates}
    os.environ.update(updates)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int = 1) -> None:
    write_text_atomic(path, json.dumps(obj, indent=indent, default=json_default) + "\n")


def json_default(o: Any, strict: bool = True) -> Any:
    """``json.dumps``'s ``default`` for the kit's values: arrays become lists, numpy scalars
    Python numbers, paths strings; anything else raises ``TypeError`` (``strict``) or becomes its
    ``str`` (``strict=False``: records that carry free-form objects)."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if not strict:
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def round_floats(obj: Any, significant: int = 9) -> Any:
    """``obj`` with every float (also in nested dicts, lists and arrays) rounded to ``significant``
    significant digits.

    Derived quantities written to JSON (lengths, durations, RMS errors) keep what they mean and drop
    the last bits, which differ between CPUs' vectorised math; ints, strings and bools pass through.

    Example:
        >>> round_floats({"length_m": 37.36048590630888, "runs": [1, 2.0000000000000004]})
        {'length_m': 37.3604859, 'runs': [1, 2.0]}
    """
    if isinstance(obj, dict):
        return {k: round_floats(v, significant) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [round_floats(v, significant) for v in obj]
    if isinstance(obj, np.ndarray):
        return round_floats(obj.tolist(), significant)
    if isinstance(obj, (float, np.floating)) and not isinstance(obj, bool):
        value = float(obj)
        return float(f"{value:.{significant}g}") if math.isfinite(value) else value
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.exists():
        raise MissingFileError("file not found", path)

    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataFormatError(f"not valid JSON ({e})", path) from e


# -------------------------------------------------------------------------------------- progress
def progress(iterable: Iterable | None = None, desc: str | None = None, total: int | None = None,
             disable: bool | None = None, **kwargs):
    """A ``tqdm.auto`` progress bar (a widget in Jupyter, text in a terminal).

    ``MMN_PROGRESS=0`` turns bars off (useful in logs).
    """
    from tqdm.auto import tqdm

    if disable is None:
        disable = os.environ.get("MMN_PROGRESS", "1") == "0"
    return tqdm(iterable, desc=desc, total=total, disable=disable, dynamic_ncols=True, **kwargs)


# --------------------------------------------------------------------------------------- seeding
def derive_seed(seed: int, *keys: Any) -> int:
    """A 63-bit seed derived deterministically from ``seed`` and any keys (names, indices)."""
    h = hashlib.blake2b(repr((int(seed),) + tuple(keys)).encode(), digest_size=8)
    return int.from_bytes(h.digest(), "little") >> 1


def rng(seed: int, *keys: Any) -> np.random.Generator:
    """A numpy Generator for one named random step: ``rng(seed, "trees", run_index)``."""
    return np.random.default_rng(derive_seed(seed, *keys))


# ----------------------------------------------------------------------------------------- paths
def data_root() -> Path:
    """Where generated worlds live: ``$MMN_DATA_ROOT``, else ``~/.cache/mmn``."""
    return Path(os.environ.get("MMN_DATA_ROOT", Path.home() / ".cache" / "mmn")).expanduser()


def repo_data_dir() -> Path:
    """The repository's committed ``data/`` folder (fixtures, the shipped checkpoint)."""
    return Path(__file__).resolve().parent.parent / "data"


# ---------------------------------------------------------------------------------------- open3d
def import_open3d():
    """Import open3d, or explain the usual fix when its system library is missing."""
    # The kit draws with matplotlib; open3d's web visualiser only prints banners in Jupyter.
    os.environ.setdefault("OPEN3D_DISABLE_WEB_VISUALIZER", "true")
    try:
        import open3d as o3d  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the machine
        msg = str(e)
        hint = ""
        if "libusb" in msg:
            hint = (" open3d needs the system library libusb-1.0: on Debian/Ubuntu run "
                    "'sudo apt-get install -y libusb-1.0-0'.")
        elif "No module named" in msg:
            hint = " Install it with 'pip install open3d-cpu' (or 'open3d'; never both)."
        raise DependencyError(f"cannot import open3d ({msg}).{hint}") from e
    return o3d


# ------------------------------------------------------------------------------------ stages
def run_stage(main, stage: str, argv: list[str] | None = None) -> int:
    """Run a stage's ``main(argv, prog)`` as ``python -m mmn <stage>`` does, so that
    ``python -m mmn.<module>`` behaves the same: an :class:`~mmn.errors.MMNError` becomes one line
    ``mmn <stage>: error: ...`` on stderr and exit status 1.

    Example:
        >>> run_stage(lambda argv, prog: 0, "world", [])
        0
    """
    try:
        rc = main(argv, prog=f"python -m mmn {stage}")
    except MMNError as e:
        print(f"mmn {stage}: error: {e}", file=sys.stderr)
        return 1
    return int(rc or 0)
