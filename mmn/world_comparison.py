"""Do two world folders hold the same world? A numerical comparison within stated tolerances.

The same seed gives the same bytes on one machine. On another CPU the vectorised math (numpy's
SIMD trigonometry, Embree's ray casting in float32) takes other paths: a lidar range lands on the
other side of a millimetre step, a ray that grazes a triangle edge hits its neighbour, and a pixel
of a rendered image changes. :func:`compare_worlds` says whether such differences stay what they
are, rare and tiny, by comparing every file with the reader of its format:

=================================  ============================================================
file                               compared as
=================================  ============================================================
``gps/ins.csv``, ``ins_true.csv``  positions, angles, velocities, latitude/longitude per row
``lms_front/<ts>.bin``             returns matched by beam angle: range and reflectance
``lms_front_labels.npz``           the class of every matched return
``<camera>/<ts>.png`` (raw)        pixel levels: outlier fraction and mean absolute difference
``<ts>_class.png``                 fraction of pixels whose class differs
``<ts>_depth.png``                 fraction of pixels whose depth differs by more than 1 mm
``scene.npz``                      vertex positions; integer arrays exactly
``*.json``                         the same structure, numbers to a relative tolerance
``models/``, ``extrinsics/``       intrinsics, LUT and extrinsics numerically
``*.timestamps``, anything else    byte for byte
=================================  ============================================================

Each quantity has a per-file limit (no single file may be far off) and, for the sampled data, a
limit on the fraction of outliers over the whole world. :class:`WorldTolerances` holds them all.

Example:
    >>> from mmn.world_comparison import compare_worlds
    >>> report = compare_worlds("data/fixture", "/tmp/fixture-again")   # doctest: +SKIP
    >>> report.ok, print(report.table())                                # doctest: +SKIP

Command line: ``python -m mmn compare EXPECTED ACTUAL`` prints the table; exit status 1 if a check
fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DataFormatError, MissingFileError
from .robotcar import read_camera_model, read_ins, read_lms_scan
from .utils import run_stage


IGNORED = ("README.md",)            # notes a person keeps beside a world


@dataclass(frozen=True)
class WorldTolerances:
    """How far two generations of one world may differ and still count as the same world.

    The limits sit a few times above what two CPUs produce and far below any real change (a pose off
    by a millimetre, a scan scaled by 0.1 %, an image one level brighter).
    """

    ins_position_m: float = 2e-6        # two units of the last printed digit (1 um)
    ins_angle_rad: float = 2e-6         # two units of the last printed digit (1 urad)
    ins_velocity_mps: float = 1e-4
    ins_latlon_deg: float = 2e-9
    scan_range_m: float = 0.0015        # one 1 mm quantisation step, plus the um rounding of x, y
    scan_reflectance: float = 1.0       # one count
    scan_outliers: float = 0.005        # fraction of returns (all scans) off or in one scan only
    scan_outliers_per_file: float = 0.05
    image_level: int = 2                # raw 8-bit levels
    image_outliers: float = 0.005       # fraction of pixels further off than image_level
    image_outliers_per_file: float = 0.03
    image_mean_abs_level: float = 0.25  # per image
    class_outliers: float = 0.002       # fraction of pixels with another class
    class_outliers_per_file: float = 0.01
    depth_mm: int = 1
    depth_outliers: float = 0.002       # fraction of pixels off by more than depth_mm
    depth_outliers_per_file: float = 0.01
    label_outliers: float = 0.005       # fraction of matched lidar returns with another class
    scene_position_m: float = 2e-6
    json_relative: float = 1e-6
    json_count_relative: float = 0.005  # counts of sampled data (lidar returns) move with it
    model_relative: float = 1e-9
    lut_px: float = 1e-6


@dataclass
class Check:
    """One compared quantity: its worst file, what was measured and the limit."""

    what: str
    files: int
    measured: float
    limit: float
    worst: str = ""
    detail: str = ""

    @property
    def ok(self) -> bool:
        return bool(self.measured <= self.limit)


@dataclass
class WorldComparison:
    """The result of :func:`compare_worlds`."""

    expected: Path
    actual: Path
    checks: list = field(default_factory=list)
    missing: list = field(default_factory=list)     # in expected only
    extra: list = field(default_factory=list)       # in actual only

    @property
    def ok(self) -> bool:
        return not self.missing and not self.extra and all(c.ok for c in self.checks)

    @property
    def failures(self) -> list:
        return [c for c in self.checks if not c.ok]

    def table(self) -> str:
        rows = [f"{'quantity':<34} {'files':>6} {'measured':>11} {'limit':>11}  ok   worst file"]
        for c in self.checks:
            rows.append(f"{c.what:<34} {c.files:>6} {c.measured:>11.3g} {c.limit:>11.3g}  "
                        f"{'yes' if c.ok else 'NO ':<4} {c.worst}{'  (' + c.detail + ')' if c.detail else ''}")
        for name, paths in (("only in expected", self.missing), ("only in actual", self.extra)):
            if paths:
                rows.append(f"{name}: {len(paths)} files, e.g. {', '.join(paths[:5])}")
        rows.append(f"{self.expected} vs {self.actual}: "
                    f"{'the same world within tolerances' if self.ok else 'DIFFERENT'}")
        return "\n".join(rows)

    def to_dict(self) -> dict:
        return {"expected": str(self.expected), "actual": str(self.actual), "ok": self.ok,
                "missing": self.missing, "extra": self.extra,
                "checks": [{**dataclasses.asdict(c), "ok": c.ok} for c in self.checks]}


class _Accumulator:
    """Per-quantity worst file (for per-file limits) and pooled outlier counts."""

    def __init__(self):
        self.worst: dict[str, tuple[float, str, str]] = {}
        self.files: dict[str, int] = {}
        self.pooled: dict[str, list[float]] = {}

    def value(self, what: str, measured: float, path: str, detail: str = "") -> None:
        self.files[what] = self.files.get(what, 0) + 1
        measured = float(measured)
        if what not in self.worst or measured > self.worst[what][0] or not math.isfinite(measured):
            self.worst[what] = (measured if math.isfinite(measured) else math.inf, path, detail)

    def pool(self, what: str, outliers: int, total: int) -> None:
        acc = self.pooled.setdefault(what, [0, 0])
        acc[0] += int(outliers)
        acc[1] += int(total)

    def checks(self, limits: dict[str, float]) -> list[Check]:
        out = []
        for what, (measured, path, detail) in self.worst.items():
            out.append(Check(what, self.files[what], measured, limits[what], path, detail))
        for what, (bad, total) in self.pooled.items():
            out.append(Check(what, self.files.get(what.replace("(all files)", "(per file)"), 0),
                             bad / total if total else 0.0, limits[what], "",
                             f"{bad} of {total}"))
        return sorted(out, key=lambda c: c.what)


# ----------------------------------------------------------------------------------- per format
def _compare_ins(a: Path, b: Path, rel: str, acc: _Accumulator, tol: WorldTolerances) -> None:
    ia, ib = read_ins(a), read_ins(b)
    if not np.array_equal(ia.timestamps, ib.timestamps):
        acc.value("ins timestamps (rows differing)", math.inf, rel, "other timestamps")
        return
    acc.value("ins timestamps (rows differing)", 0, rel)
    d = np.abs(ia.xyzrpy - ib.xyzrpy)
    yaw = np.abs((ia.xyzrpy[:, 5] - ib.xyzrpy[:, 5] + math.pi) % (2 * math.pi) - math.pi)
    acc.value("ins position (m)", d[:, :3].max(initial=0.0), rel)
    acc.value("ins roll/pitch/yaw (rad)", max(d[:, 3:5].max(initial=0.0), yaw.max(initial=0.0)), rel)
    vel = [f"velocity_{c}" for c in ("north", "east", "down")]
    va = np.stack([ia.columns[c] for c in vel], 1)
    vb = np.stack([ib.columns[c] for c in vel], 1)
    acc.value("ins velocity (m/s)", np.abs(va - vb).max(initial=0.0), rel)
    ll = np.abs(np.stack([ia.columns[c] - ib.columns[c] for c in ("latitude", "longitude")], 1))
    acc.value("ins latitude/longitude (deg)", ll.max(initial=0.0), rel)


def _beam_keys(xyr: np.ndarray, step_deg: float) -> np.ndarray:
    return np.round(np.degrees(np.arctan2(xyr[:, 1], xyr[:, 0])) / step_deg).astype(np.int64)


class _LidarPairs:
    """Scans matched by beam angle, kept for the labels' comparison."""

    def __init__(self, step_deg: float):
        self.step_deg = step_deg
        self.matches: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}

    def compare(self, a: Path, b: Path, rel: str, acc: _Accumulator, tol: WorldTolerances) -> None:
        sa, sb = read_lms_scan(a), read_lms_scan(b)
        ka, kb = _beam_keys(sa, self.step_deg), _beam_keys(sb, self.step_deg)
        if len(np.unique(ka)) != len(ka) or len(np.unique(kb)) != len(kb):
            raise DataFormatError("two returns share one beam angle: not a push-broom scan", a)
        common, ia, ib = np.intersect1d(ka, kb, return_indices=True)
        ra, rb = np.hypot(sa[ia, 0], sa[ia, 1]), np.hypot(sb[ib, 0], sb[ib, 1])
        off = (np.abs(ra - rb) > tol.scan_range_m) | \
            (np.abs(sa[ia, 2] - sb[ib, 2]) > tol.scan_reflectance + 1e-9)
        bad = int(off.sum()) + (len(ka) - len(common)) + (len(kb) - len(common))
        total = max(len(ka), len(kb), 1)
        acc.value("scan returns off (per file)", bad / total, rel,
                  f"{bad} of {total}" if bad else "")
        acc.pool("scan returns off (all files)", bad, total)
        run = Path(rel).parts[0]
        self.matches[(run, int(Path(rel).stem))] = (ia, ib)


def _compare_labels(a: Path, b: Path, rel: str, acc: _Accumulator, lidar: _LidarPairs) -> None:
    def load(p):
        with np.load(p, allow_pickle=False) as z:
            return z["timestamps"], z["offsets"], z["labels"]

    (ta, oa, la), (tb, ob, lb) = load(a), load(b)
    if not np.array_equal(ta, tb):
        acc.value("lidar labels off (per file)", math.inf, rel, "other scan timestamps")
        return
    run = Path(rel).parts[1]
    bad = total = 0
    for k, t in enumerate(ta):
        match = lidar.matches.get((run, int(t)))
        if match is None:
            continue
        ia, ib = match
        ya, yb = la[oa[k]:oa[k + 1]], lb[ob[k]:ob[k + 1]]
        if ia.size and (ia.max() >= ya.size or ib.max() >= yb.size):
            raise DataFormatError(f"labels of scan {t} do not match its returns", a)
        bad += int((ya[ia] != yb[ib]).sum())
        total += ia.size
    acc.value("lidar labels off (per file)", bad / max(total, 1), rel, f"{bad} of {total}")
    acc.pool("lidar labels off (all files)", bad, total)


def _read_png(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataFormatError("not a readable PNG", path)
    return img


def _compare_png(a: Path, b: Path, rel: str, acc: _Accumulator, tol: WorldTolerances) -> None:
    ia, ib = _read_png(a), _read_png(b)
    kind = "class" if a.stem.endswith("_class") else "depth" if a.stem.endswith("_depth") else "image"
    if ia.shape != ib.shape or ia.dtype != ib.dtype:
        acc.value(f"{kind} pixels off (per file)", math.inf, rel,
                  f"{ia.shape} {ia.dtype} vs {ib.shape} {ib.dtype}")
        return
    d = np.abs(ia.astype(np.int64) - ib.astype(np.int64))
    if kind == "class":
        bad = int((d > 0).sum())
    elif kind == "depth":
        bad = int((d > tol.depth_mm).sum())
    else:
        bad = int((d > tol.image_level).sum())
        acc.value("image mean |level difference|", d.mean(), rel)
    acc.value(f"{kind} pixels off (per file)", bad / d.size, rel, f"{bad} of {d.size}" if bad else "")
    acc.pool(f"{kind} pixels off (all files)", bad, d.size)


def _compare_npz(a: Path, b: Path, rel: str, acc: _Accumulator, tol: WorldTolerances) -> None:
    with np.load(a, allow_pickle=False) as za, np.load(b, allow_pickle=False) as zb:
        if sorted(za.files) != sorted(zb.files):
            acc.value("scene arrays (mismatching)", math.inf, rel, "other arrays")
            return
        worst, differing = 0.0, []
        for k in za.files:
            x, y = za[k], zb[k]
            if x.shape != y.shape or x.dtype != y.dtype:
                differing.append(k)
            elif x.dtype.kind == "f":
                worst = max(worst, float(np.abs(x.astype(np.float64) - y).max(initial=0.0)))
            elif not np.array_equal(x, y):
                differing.append(k)
    acc.value("scene arrays (mismatching)", len(differing), rel, ", ".join(differing))
    acc.value("scene positions (m)", worst, rel)


def _json_difference(x, y, tol: WorldTolerances, where: str = "") -> tuple[float, str]:
    """The largest difference between two JSON values relative to its limit (inf on a structural
    change): floats to ``json_relative``, integer counts to ``json_count_relative``."""
    if isinstance(x, bool) or isinstance(y, bool) or isinstance(x, str) or x is None:
        return (0.0, "") if x == y else (math.inf, where or "/")
    if isinstance(x, (int, float)) and isinstance(y, (int, float)):
        limit = tol.json_count_relative if isinstance(x, int) and isinstance(y, int) else \
            tol.json_relative
        return abs(x - y) / max(abs(x), abs(y), 1e-12) / limit, where
    if isinstance(x, dict) and isinstance(y, dict):
        if x.keys() != y.keys():
            return math.inf, f"{where}/ keys"
        pairs = [(x[k], y[k], f"{where}/{k}") for k in x]
    elif isinstance(x, list) and isinstance(y, list):
        if len(x) != len(y):
            return math.inf, f"{where}/ length"
        pairs = [(u, v, f"{where}/{i}") for i, (u, v) in enumerate(zip(x, y))]
    else:
        return math.inf, where or "/"
    best = (0.0, "")
    for u, v, w in pairs:
        d = _json_difference(u, v, tol, w)
        if d[0] > best[0]:
            best = d
    return best


def _compare_json(a: Path, b: Path, rel: str, acc: _Accumulator, tol: WorldTolerances) -> None:
    try:
        x, y = json.loads(a.read_text()), json.loads(b.read_text())
    except json.JSONDecodeError as e:
        raise DataFormatError(f"not valid JSON ({e})", a) from e
    d, where = _json_difference(x, y, tol)
    acc.value("json numbers (share of limit)", d, rel, where if d else "")


def _numbers(path: Path) -> np.ndarray:
    try:
        return np.array([float(v) for v in path.read_text().split()])
    except ValueError as e:
        raise DataFormatError(f"not a list of numbers ({e})", path) from e


def _compare_model_file(a: Path, b: Path, rel: str, acc: _Accumulator, tol: WorldTolerances) -> None:
    if a.name.endswith("_distortion_lut.bin"):
        name = a.name[:-len("_distortion_lut.bin")]
        la, lb = read_camera_model(a.parent, name).lut, read_camera_model(b.parent, name).lut
        d = math.inf if la.shape != lb.shape else float(np.abs(la - lb).max(initial=0.0))
        acc.value("distortion LUT (px)", d, rel)
        return
    x, y = _numbers(a), _numbers(b)
    d = math.inf if x.shape != y.shape else \
        float((np.abs(x - y) / np.maximum(np.maximum(np.abs(x), np.abs(y)), 1e-12)).max(initial=0.0))
    acc.value("models and extrinsics (relative)", d, rel)


def _limits(tol: WorldTolerances) -> dict[str, float]:
    return {
        "ins timestamps (rows differing)": 0, "ins position (m)": tol.ins_position_m,
        "ins roll/pitch/yaw (rad)": tol.ins_angle_rad, "ins velocity (m/s)": tol.ins_velocity_mps,
        "ins latitude/longitude (deg)": tol.ins_latlon_deg,
        "scan returns off (per file)": tol.scan_outliers_per_file,
        "scan returns off (all files)": tol.scan_outliers,
        "lidar labels off (per file)": tol.label_outliers,
        "lidar labels off (all files)": tol.label_outliers,
        "image pixels off (per file)": tol.image_outliers_per_file,
        "image pixels off (all files)": tol.image_outliers,
        "image mean |level difference|": tol.image_mean_abs_level,
        "class pixels off (per file)": tol.class_outliers_per_file,
        "class pixels off (all files)": tol.class_outliers,
        "depth pixels off (per file)": tol.depth_outliers_per_file,
        "depth pixels off (all files)": tol.depth_outliers,
        "scene arrays (mismatching)": 0, "scene positions (m)": tol.scene_position_m,
        "json numbers (share of limit)": 1.0,
        "distortion LUT (px)": tol.lut_px, "models and extrinsics (relative)": tol.model_relative,
        "other files (differing bytes)": 0,
    }


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")
            if p.is_file() and p.name not in IGNORED and not p.name.startswith(".")}


def _beam_step_deg(root: Path) -> float:
    meta = root / "world.json"
    if meta.exists():
        lidar = json.loads(meta.read_text()).get("config", {}).get("lidar", {})
        if lidar.get("beams", 0) > 1:
            return float(lidar["fov_deg"]) / (int(lidar["beams"]) - 1)
    return 0.5                                                 # the LMS-151


def compare_worlds(expected, actual, tolerances: WorldTolerances | None = None) -> WorldComparison:
    """Compare every file of two world folders numerically (see the module docstring).

    Args:
        expected: the reference folder (e.g. the committed ``data/fixture``).
        actual: the folder to check (e.g. the same command run again on this machine).
        tolerances: the limits; default :class:`WorldTolerances`.

    Returns:
        A :class:`WorldComparison`: ``.ok``, ``.failures``, ``.table()``.

    Raises:
        MissingFileError: a folder does not exist.
        DataFormatError: a file cannot be read as its format.
    """
    tol = tolerances or WorldTolerances()
    a_root, b_root = Path(expected), Path(actual)
    for root in (a_root, b_root):
        if not root.is_dir():
            raise MissingFileError("world folder not found", root)
    fa, fb = _files(a_root), _files(b_root)
    report = WorldComparison(a_root, b_root, missing=sorted(fa - fb), extra=sorted(fb - fa))
    acc = _Accumulator()
    lidar = _LidarPairs(_beam_step_deg(a_root))
    common = sorted(fa & fb)
    # scans before their labels: the labels are compared on the returns matched by beam angle
    common.sort(key=lambda r: r.endswith("lms_front_labels.npz"))
    for rel in common:
        a, b = a_root / rel, b_root / rel
        parts = Path(rel).parts
        if rel.endswith(".csv") and a.name in ("ins.csv", "ins_true.csv"):
            _compare_ins(a, b, rel, acc, tol)
        elif rel.endswith(".bin") and len(parts) >= 2 and parts[-2] == "lms_front":
            lidar.compare(a, b, rel, acc, tol)
        elif rel.endswith("lms_front_labels.npz"):
            _compare_labels(a, b, rel, acc, lidar)
        elif rel.endswith(".png"):
            _compare_png(a, b, rel, acc, tol)
        elif rel.endswith(".npz"):
            _compare_npz(a, b, rel, acc, tol)
        elif rel.endswith(".json"):
            _compare_json(a, b, rel, acc, tol)
        elif parts[0] in ("models", "extrinsics"):
            _compare_model_file(a, b, rel, acc, tol)
        else:
            acc.value("other files (differing bytes)", int(a.read_bytes() != b.read_bytes()), rel)
    report.checks = acc.checks(_limits(tol))
    return report


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog or "python -m mmn.world_comparison", description=(
        "Compare two world folders numerically (poses, ranges, image values, depth, ...) within "
        "the tolerances of mmn.world_comparison.WorldTolerances; exit status 1 if they differ."))
    ap.add_argument("expected", help="the reference world folder (e.g. data/fixture)")
    ap.add_argument("actual", help="the world folder to check")
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    args = ap.parse_args(argv)
    report = compare_worlds(args.expected, args.actual)
    print(json.dumps(report.to_dict(), indent=1) if args.json else report.table())
    return 0 if report.ok else 1


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "compare"))
