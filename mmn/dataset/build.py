"""Building a dataset: the train/val/test split (:func:`assign_splits`), mining every submap into
its folder (:func:`write_unit`, :func:`build_dataset`), the index, the CSV files and the report
(:func:`format_report`), :func:`ensure_dataset` (built if missing), and the datasets a stage's
inputs name (:func:`resolve_dataset`, :func:`dataset_from_args`).
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import io
import os
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import classes, configs, mining
from ..errors import ConfigError, DataFormatError, MissingFileError, MMNWarning
from ..inputs import folder_of
from ..lidar_map import build_map, load_map
from ..pools import local_workers, process_pool, scheduler_address
from ..utils import format_percent, progress, read_json, temporary_environ, write_json_atomic, write_text_atomic
from ..sources import open_source, RUNS_FILE
from ..world import ensure_world
from .reader import _load_npy, _save_npy, DatasetInfo, FORMAT, SCHEMA, TEST_FILES, UNIT_FILES


_BUILDING = "building.json"


# ======================================================================================== splits
def assign_splits(num_submaps: dict[str, int], test_run: str, test_fraction: float = 0.1,
                  val_fraction: float = 0.1) -> dict[tuple[str, int], str]:
    """``{(run, submap): "train" | "val" | "test"}`` by the rule in :mod:`mmn.dataset`'s docstring.

    ``num_submaps`` maps every run (in world order) to its number of submaps.
    """
    if test_run not in num_submaps:
        raise ConfigError(f"test run {test_run!r} is not among the runs {sorted(num_submaps)}")
    split: dict[tuple[str, int], str] = {}
    remaining: dict[str, list[int]] = {}
    for run, n in num_submaps.items():
        if run == test_run:
            for k in range(n):
                split[(run, k)] = "test"
            continue
        n_test = max(1, int(np.ceil(test_fraction * n - 1e-9))) if n else 0
        for k in range(n - n_test, n):
            split[(run, k)] = "test"
        remaining[run] = list(range(n - n_test))
    total = sum(len(v) for v in remaining.values())
    n_val = int(round(val_fraction * total))
    if total >= 2:
        n_val = max(1, n_val)
    n_val = min(n_val, max(total - 1, 0))            # keep at least one training submap
    order = [r for r in num_submaps if r in remaining]
    taken = 0
    while taken < n_val:
        progressed = False
        for run in order:
            if taken < n_val and remaining[run]:
                split[(run, remaining[run].pop())] = "val"
                taken += 1
                progressed = True
        if not progressed:
            break
    for run, ks in remaining.items():
        for k in ks:
            split[(run, k)] = "train"
    return split


# ==================================================================================== building
@dataclass
class BuildReport:
    """What :func:`build_dataset` did (also written to ``report.json``)."""

    path: Path
    report: dict

    def table(self) -> str:
        return format_report(self.report)


def _unit_dir(root: Path, run: str, k: int) -> Path:
    return root / "submaps" / run / f"{k:03d}"


def write_unit(unit: Path, result: mining.SubmapMining, digest: str, split: str) -> dict:
    """Write one submap's mining result atomically (stats.json last) and return its stats."""
    unit.mkdir(parents=True, exist_ok=True)
    _save_npy(unit / "pairs.npy", result.pairs)
    _save_npy(unit / "patches.npy", result.patches)
    _save_npy(unit / "keypoints.npy", result.keypoints)
    _save_npy(unit / "volumes.npy", result.volumes)
    if result.test is not None:
        for name in TEST_FILES:
            _save_npy(unit / "test" / name, result.test[name.removesuffix(".npy")])
    labels, counts = np.unique(result.keypoints["label"][result.pairs["keypoint"]], return_counts=True) \
        if len(result.pairs) else (np.zeros(0, int), np.zeros(0, int))
    stats = {"run": result.run, "submap": result.submap, "split": split, "config_digest": digest,
             "counts": result.counts, "precision": result.precision, "skipped": result.skipped,
             "pairs_per_class": {mining.class_names([lab])[0]: int(c) for lab, c in zip(labels, counts)},
             "test": None if result.test is None else {
                 "queries": int(len(result.test["queries"])),
                 "query_keypoints": int(len(result.test["query_keypoints"])),
                 "volumes": int(len(result.test["keypoints"])),
                 "gt_pairs": int(len(result.test["gt_pairs"])),
                 "gt_pairs_correct": int((result.test["gt_pairs"]["correct"] == 1).sum()),
                 "gt_pairs_known": int((result.test["gt_pairs"]["correct"] >= 0).sum())}}
    write_json_atomic(unit / "stats.json", stats)
    return stats


# --- worker side (one process mines whole submaps; state cached per process)
_WORKER: dict = {}


def _mine_task(task: dict) -> dict:
    key = (task["world"], task["run"])
    if key not in _WORKER:
        lmap = load_map(Path(task["maps"]) / task["run"])
        truth = open_source(task["world"]).truth(task["run"]) if task["has_truth"] else None
        _WORKER.clear()                               # one run at a time: tasks come sorted by run
        _WORKER[key] = (lmap, truth)
    lmap, truth = _WORKER[key]
    cfg = mining.MiningConfig.from_dict(task["config"])
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MMNWarning)
        result = mining.mine_submap(lmap, task["submap"], cfg, truth=truth, test=task["test"],
                                    cameras=task["cameras"], show_progress=False)
    stats = write_unit(Path(task["unit"]), result, task["digest"], task["split"])
    return {"stats": stats, "seconds": time.perf_counter() - t,
            "warnings": [str(w.message) for w in caught if issubclass(w.category, MMNWarning)]}


def _unit_done(unit: Path, digest: str, test: bool) -> dict | None:
    path = unit / "stats.json"
    if not path.exists():
        return None
    try:
        stats = read_json(path)
    except DataFormatError:
        return None
    if stats.get("config_digest") != digest:
        return None
    files = list(UNIT_FILES) + ([f"test/{n}" for n in TEST_FILES] if test else [])
    if not all((unit / f).exists() for f in files):
        return None
    return stats


def default_output(world_dir: str | os.PathLike, conf: str = "paper", occlusion: bool | None = None,
                   suppression_3d_m="default") -> Path:
    """``WORLD/dataset`` for the default mining, ``WORLD/dataset-<conf>[-<occlusion>][-s3d<m>]``
    otherwise (every non-default choice of the CLI gets its own folder)."""
    name = "dataset" if conf == "paper" else f"dataset-{conf}"
    base = configs.get("mining", conf) if conf in configs.names("mining") else mining.MiningConfig()
    if occlusion is not None and occlusion != base.occlusion:
        name += "-occlusion" if occlusion else "-no-occlusion"
    if suppression_3d_m != "default" and suppression_3d_m != base.suppression_3d_m:
        name += "-s3d-off" if suppression_3d_m is None else f"-s3d{suppression_3d_m:g}m"
    return Path(world_dir) / name


def build_dataset(world_dir: str | os.PathLike, out: str | os.PathLike | None = None,
                  conf: str = "paper", workers: int = 2, overwrite: bool = False,
                  config: mining.MiningConfig | None = None, show_progress: bool | None = None,
                  held_out_only: bool = False, scheduler: str | None = None, **overrides) -> BuildReport:
    """Mine every submap of a run source (a synthetic world or a RobotCar workspace,
    :mod:`mmn.sources`) and write the dataset (resumable; see :mod:`mmn.dataset`). Without ground
    truth (RobotCar runs) the precision against the truth is "not available".

    ``conf`` names a mining configuration (``mmn.configs.names("mining")``); ``overrides`` change its fields
    (``occlusion=False`` ...); ``config`` replaces both. ``held_out_only`` mines only the submaps of
    the held-out traversal (``world.test_run``): what localisation with a trained checkpoint needs
    (``python -m mmn demo``), about a fifth of the work. Such a dataset is marked partial
    (``dataset.json`` ``partial``); its train and val splits refuse to open, and building again
    without the flag mines the rest (the mined submaps are kept). The submaps are mined in
    ``workers`` local processes (at most the machine's cores), or on the workers of a Dask cluster
    (``scheduler``, default ``$MMN_SCHEDULER``: :mod:`mmn.pools`); the files are the same either way.
    """

    t_start = time.perf_counter()
    world = open_source(world_dir)
    cfg = config or configs.get("mining", conf, **overrides)
    out = Path(out) if out is not None else default_output(world.path, conf, overrides.get("occlusion"),
                                                           overrides.get("suppression_3d_m", "default"))
    digest = cfg.digest()
    if out.exists() and overwrite:
        if not ((out / "dataset.json").exists() or (out / _BUILDING).exists()):
            if any(out.iterdir()):
                raise ConfigError("refusing to overwrite a folder that is not an mmn dataset "
                                  "(no dataset.json or building.json)", out)
        shutil.rmtree(out)
    if (out / _BUILDING).exists():
        previous = read_json(out / _BUILDING)
        if previous.get("config_digest") != digest:
            raise ConfigError(f"this folder holds a dataset mined with other settings (conf "
                              f"{previous.get('conf')!r}); use --overwrite or another --out", out)
    elif out.exists() and any(out.iterdir()):
        raise ConfigError("output folder exists and is not an mmn dataset in progress", out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / _BUILDING, {"conf": cfg.name, "config_digest": digest,
                                        "config": cfg.to_dict()})

    # ---- maps (only the missing ones: an existing map is used as it is)
    disable = True if show_progress is False else None
    maps_dir = world.path / "maps"
    t_maps = time.perf_counter()
    # the map builder's bars follow the environment
    with temporary_environ({"MMN_PROGRESS": "0"} if show_progress is False else None):
        for run in world.runs:
            if not (maps_dir / run / "index.json").exists():
                build_map(world.run(run), maps_dir / run)
    t_maps = time.perf_counter() - t_maps
    lmaps = {run: load_map(maps_dir / run) for run in world.runs}
    splits = assign_splits({r: len(m) for r, m in lmaps.items()}, world.test_run)

    tasks, done = [], {}
    for run in world.runs:
        for k in range(len(lmaps[run])):
            split = splits[(run, k)]
            unit = _unit_dir(out, run, k)
            stats = None if overwrite else _unit_done(unit, digest, split == "test")
            if stats is not None:
                done[(run, k)] = stats
                continue
            if held_out_only and run != world.test_run:
                continue
            tasks.append({"world": str(world.path), "has_truth": world.has_truth, "maps": str(maps_dir),
                          "run": run, "cameras": world.cameras,
                          "submap": k, "config": cfg.to_dict(), "digest": digest, "split": split,
                          "test": split == "test", "unit": str(unit)})
    reused = len(done)
    seconds: dict = {}
    bar = progress(total=len(tasks) + reused, initial=reused, desc="mining submaps", unit="submap",
                   disable=disable)
    workers = local_workers(workers, len(tasks))

    def finished(res: dict) -> None:
        st = res["stats"]
        done[(st["run"], st["submap"])] = st
        seconds[f"{st['run']}/{st['submap']:03d}"] = res["seconds"]
        for msg in res["warnings"]:
            warnings.warn(msg, MMNWarning, stacklevel=3)
        bar.update(1)

    t_mine = time.perf_counter()
    with process_pool(workers if tasks else 1, scheduler=scheduler if tasks else None) as pool:
        if pool is None:
            for task in tasks:
                finished(_mine_task(task))
            _WORKER.clear()
        else:
            futures = [pool.submit(_mine_task, t) for t in tasks]
            for fut in cf.as_completed(futures):
                finished(fut.result())
    t_mine = time.perf_counter() - t_mine
    bar.close()

    meta = _write_index(out, world, cfg, splits, done)
    complete = meta.get("partial") is None
    report = _report(out, world, cfg, splits, done, meta)
    report["timing"] = {"maps_s": t_maps, "mining_s": t_mine, "total_s": time.perf_counter() - t_start,
                        "workers": workers, "scheduler": scheduler_address(scheduler), "mined_submaps": len(tasks), "reused_submaps": reused,
                        "seconds_per_submap": seconds}
    write_json_atomic(out / "report.json", report)
    (out / _BUILDING).unlink(missing_ok=True)
    write_json_atomic(out / _BUILDING, {"conf": cfg.name, "config_digest": digest,
                                        "config": cfg.to_dict(), "complete": complete,
                                        "held_out_complete": all(
                                            key in done for key in splits if key[0] == world.test_run)})
    return BuildReport(out, report)


def _write_index(out: Path, world, cfg: mining.MiningConfig, splits: dict, done: dict) -> dict:
    cameras = world.cameras
    entries: dict[str, list] = {"train": [], "val": [], "test": []}
    missing = [key for key in splits if key not in done]      # a held-out-only (partial) build
    for run in world.runs:
        ks = sorted(k for (r, k) in splits if r == run and (r, k) in done)
        for k in ks:
            st = done[(run, k)]
            e = {"run": run, "submap": k, "dir": f"submaps/{run}/{k:03d}",
                 "pairs": st["counts"]["pairs"], "volumes": st["counts"]["volumes"]}
            if st.get("test"):
                e["test"] = {key: st["test"][key] for key in ("queries", "query_keypoints", "volumes",
                                                              "gt_pairs")}
            entries[splits[(run, k)]].append(e)
    counts = {s: {"submaps": len(v), "pairs": sum(e["pairs"] for e in v),
                  "volumes": sum(e["volumes"] for e in v)} for s, v in entries.items()}
    counts["test"]["queries"] = sum(e.get("test", {}).get("queries", 0) for e in entries["test"])
    counts["test"]["gt_pairs"] = sum(e.get("test", {}).get("gt_pairs", 0) for e in entries["test"])
    meta = {"format": FORMAT, "conf": cfg.name, "config": cfg.to_dict(), "config_digest": cfg.digest(),
            "world": {"path": os.path.relpath(world.path, out), "preset": world.preset, "seed": world.seed,
                      "kind": "synthetic" if world.has_truth else "robotcar",
                      "has_truth": world.has_truth, "runs": world.runs, "test_run": world.test_run,
                      "conditions": {t["name"]: t.get("conditions")
                                     for t in world.meta.get("traversals", [])}},
            "cameras": cameras, "patch_size": cfg.patch_size, "volume_points": cfg.volume_points,
            "volume_frame": "centred on the keypoint; x east, y north, z up (INS attitude)",
            "split_rule": "test: the world's test_run + the last 10% of submaps (>= 1) of every other "
                          "traversal; val: 10% of the rest (>= 1 when >= 2 remain) from the end of the "
                          "training block of each training traversal in turn; train: the rest",
            "splits": entries, "counts": counts, "files": SCHEMA,
            "classes": list(classes.NAMES),
            "partial": ({"mined_runs": sorted({r for (r, _) in done}), "missing_submaps": len(missing),
                         "why": "built for evaluation only (held_out_only): the held-out traversal's "
                                "submaps; build again without it to mine the rest"}
                        if missing else None)}
    write_json_atomic(out / "dataset.json", meta)
    for split, units in entries.items():
        _write_csv(out, split, units, cameras)
    return meta


def _write_csv(out: Path, split: str, units: list, cameras: list) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["pair", "run", "submap", "camera", "timestamp", "u", "v", "scale", "side_px",
                "keypoint", "iss_index", "x", "y", "z", "class", "num_points", "correct"])
    n = 0
    for e in units:
        pairs = _load_npy(out / e["dir"] / "pairs.npy")
        kps = _load_npy(out / e["dir"] / "keypoints.npy")
        for p in pairs:
            kp = kps[p["keypoint"]]
            w.writerow([n, e["run"], e["submap"], cameras[p["camera"]], int(p["timestamp"]),
                        f"{p['xy'][0]:.2f}", f"{p['xy'][1]:.2f}", f"{p['scale']:.3f}", f"{p['side']:.1f}",
                        int(p["keypoint"]), int(kp["iss_index"]), *[f"{c:.3f}" for c in kp["position"]],
                        mining.class_names([kp["label"]])[0], int(kp["num_points"]), int(p["correct"])])
            n += 1
    write_text_atomic(out / f"{split}_pairs.csv", buf.getvalue())


# ====================================================================================== report
def _sum_counts(stats: list[dict]) -> dict:
    total: dict = {}
    for st in stats:
        for k, v in st["counts"].items():
            total[k] = total.get(k, 0) + int(v)
    return total


def _sum_precision(stats: list[dict]) -> dict:
    out: dict = {}
    for st in stats:
        for variant, d in (st.get("precision") or {}).items():
            acc = out.setdefault(variant, {})
            for k, v in d.items():
                if k != "precision" and v is not None:
                    acc[k] = acc.get(k, 0) + int(v)
    for variant, acc in out.items():
        n = acc.get("pairs", 0)
        acc["precision"] = acc["correct"] / n if n else None
    return out


def _report(out: Path, world, cfg, splits: dict, done: dict, meta: dict) -> dict:
    by_split: dict[str, list] = {"train": [], "val": [], "test": []}
    for key, st in done.items():
        by_split[splits[key]].append(st)
    runs = {}
    for run in world.runs:
        sts = [done[(r, k)] for (r, k) in sorted(done) if r == run]
        runs[run] = {"submaps": len(sts),
                     "pairs": {s: sum(st["counts"]["pairs"] for st in sts if st["split"] == s)
                               for s in ("train", "val", "test")},
                     "volumes": sum(st["counts"]["volumes"] for st in sts),
                     "precision": _sum_precision(sts)}
    per_class: dict = {}
    for s, sts in by_split.items():
        for st in sts:
            for c, n in st["pairs_per_class"].items():
                per_class.setdefault(c, {"train": 0, "val": 0, "test": 0})[s] += n
    skipped = [{"run": st["run"], "submap": st["submap"], "why": st["skipped"]}
               for st in done.values() if st.get("skipped")]
    all_stats = list(done.values())
    test_stats = [st["test"] for st in by_split["test"] if st.get("test")]
    test = {k: sum(t[k] for t in test_stats) for k in ("queries", "query_keypoints", "volumes",
                                                       "gt_pairs", "gt_pairs_correct", "gt_pairs_known")}
    known = test["gt_pairs_known"]
    test["gt_precision"] = test["gt_pairs_correct"] / known if known else None
    return {"format": FORMAT + "-report", "dataset": str(out), "conf": cfg.name,
            "occlusion_test": cfg.occlusion, "counts": meta["counts"], "partial": meta.get("partial"),
            "rejections": _sum_counts(all_stats), "per_run": runs, "per_class": per_class,
            "precision": _sum_precision(all_stats),
            "precision_per_split": {s: _sum_precision(sts) for s, sts in by_split.items()},
            "test_data": test, "skipped_submaps": skipped, "has_truth": world.has_truth}


def format_report(report: dict) -> str:
    """The report as a printed table."""
    lines = []
    c = report["counts"]
    lines.append(f"dataset {report['dataset']}  (conf {report['conf']}, occlusion test "
                 f"{'on' if report['occlusion_test'] else 'off'})")
    lines.append(f"  pairs: train {c['train']['pairs']:,}  val {c['val']['pairs']:,}  test "
                 f"{c['test']['pairs']:,}   volumes: train {c['train']['volumes']:,}  val "
                 f"{c['val']['volumes']:,}  test {c['test']['volumes']:,}")
    if report.get("partial"):
        lines.append(f"  partial: held-out traversal only ({report['partial']['missing_submaps']} submaps "
                     f"not mined; build again without --held-out-only to finish it)")
    truth = report.get("has_truth", True)
    na = "not available (no ground truth: RobotCar runs)"
    pct = (lambda x: format_percent(x, "-")) if truth else (lambda x: "n/a")
    lines.append("")
    lines.append(f"  precision vs truth with the occlusion test ('occl. on') and without ('occl. off'); "
                 f"the data is mined {'with' if report['occlusion_test'] else 'without'} it"
                 if truth else f"  precision vs truth: {na}")
    lines.append(f"  {'run':<22}{'submaps':>8}{'train':>8}{'val':>7}{'test':>7}{'volumes':>9}"
                 f"{'occl. on':>10}{'occl. off':>11}")
    for run, r in report["per_run"].items():
        p = r["precision"]
        on = p.get("occlusion_on", {}).get("precision")
        off = p.get("occlusion_off", {}).get("precision")
        lines.append(f"  {run:<22}{r['submaps']:>8}{r['pairs']['train']:>8}{r['pairs']['val']:>7}"
                     f"{r['pairs']['test']:>7}{r['volumes']:>9}{pct(on):>10}{pct(off):>11}")
    lines.append("")
    if truth:
        lines.append(f"  {'class':<16}{'train':>8}{'val':>7}{'test':>7}")
        for name, d in sorted(report["per_class"].items(), key=lambda kv: -sum(kv[1].values())):
            lines.append(f"  {name:<16}{d['train']:>8}{d['val']:>7}{d['test']:>7}")
    else:
        lines.append(f"  pairs per semantic class: {na}")
    lines.append("")
    lines.append("  candidates and rejections by rule")
    for k, v in report["rejections"].items():
        lines.append(f"    {k:<40}{v:>12,}")
    p = report["precision"]
    if p:
        lines.append("")
        lines.append("  mining precision against the world's truth "
                     "(visible, and within 3 px under the true pose)")
        for variant in ("occlusion_on", "occlusion_off", "candidates"):
            if variant in p:
                d = p[variant]
                edge = d.get("visible_within_4px", 0) - d["correct"]
                lines.append(f"    {variant:<16} {pct(d['precision']):>8} of {d['pairs']:,} "
                             f"(occluded in truth {d['occluded_in_truth']:,}, visible but > 3 px "
                             f"{d['visible_but_over_3px']:,}, {edge:,} of them within 4 px)")
    t = report.get("test_data")
    if t and t.get("queries"):
        lines.append("")
        lines.append(f"  test data: {t['queries']:,} query images, {t['query_keypoints']:,} SIFT keypoints, "
                     f"{t['volumes']:,} ISS volumes, {t['gt_pairs']:,} ground-truth pairs from the INS "
                     f"(correct vs truth {pct(t['gt_precision']) if truth else na})")
    if report.get("skipped_submaps"):
        lines.append(f"  skipped submaps: {len(report['skipped_submaps'])} "
                     f"({', '.join(s['run'] + '/' + str(s['submap']) for s in report['skipped_submaps'])})")
    if report.get("timing"):
        tm = report["timing"]
        lines.append(f"  time: maps {tm['maps_s']:.1f} s, mining {tm['mining_s']:.1f} s "
                     f"({tm['mined_submaps']} mined, {tm['reused_submaps']} reused, {tm['workers']} workers)")
    return "\n".join(lines)




def ensure_dataset(world, conf: str = "paper", out=None, workers: int = 2, held_out_only: bool = False,
                   **overrides) -> "DatasetInfo":
    """The dataset of ``world`` (a :class:`mmn.world.World` or its folder), built if missing,
    resumed if unfinished, rebuilt (with a warning) if it was mined with other settings. A dataset
    is derived data: calling this again is cheap. ``held_out_only``: the held-out traversal's
    submaps suffice (see :func:`build_dataset`); a complete dataset serves as well."""
    world_dir = Path(getattr(world, "path", world))
    root = Path(out) if out is not None else default_output(world_dir, conf, overrides.get("occlusion"),
                                                          overrides.get("suppression_3d_m", "default"))
    cfg = configs.get("mining", conf, **overrides)
    overwrite = False
    if (root / _BUILDING).exists():
        building = read_json(root / _BUILDING)
        if building.get("config_digest") == cfg.digest():
            ready = building.get("complete") or (held_out_only and building.get("held_out_complete"))
            if ready and (root / "dataset.json").exists():
                return DatasetInfo(root)
        else:
            warnings.warn(f"{root}: mined with other settings (conf {building.get('conf')!r}); "
                          "rebuilding it", MMNWarning, stacklevel=2)
            overwrite = True
    build_dataset(world_dir, root, config=cfg, workers=workers, overwrite=overwrite,
                  held_out_only=held_out_only)
    return DatasetInfo(root)


# ===================================================================================== inputs
def resolve_dataset(path=None, preset: str | None = None, seed: int = 0, *,
                    held_out_only: bool = False) -> DatasetInfo:
    """A :class:`mmn.dataset.DatasetInfo` from a dataset folder, a world folder (its dataset is
    built if missing) or a preset and seed (the world is generated if missing).

    Raises:
        MissingFileError: ``path`` is neither a dataset nor a world folder.
        ConfigError: neither a folder nor a preset.
    """
    if path is not None:
        p = Path(path)
        if (p / "dataset.json").exists():
            return DatasetInfo(p)
        if (p / "world.json").exists() or (p / RUNS_FILE).exists():
            return ensure_dataset(open_source(p), held_out_only=held_out_only)
        raise MissingFileError(f"neither a dataset (dataset.json), a world (world.json) nor a RobotCar "
                               f"workspace ({RUNS_FILE}) folder", p)
    if preset is None:
        raise ConfigError("give a dataset or world folder (--dataset, --world), or --world-preset (and --world-seed)")
    return ensure_dataset(ensure_world(preset, seed=seed), held_out_only=held_out_only)


def dataset_from_args(args, held_out_only: bool = False) -> DatasetInfo:
    """The dataset that :func:`mmn.inputs.add_input_arguments`' options name (see :func:`resolve_dataset`)."""
    return resolve_dataset(folder_of(args), args.world_preset, args.world_seed, held_out_only=held_out_only)
