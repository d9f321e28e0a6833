"""The 2D-3D patch dataset (like the paper's Oxford 2D-3D Patches, Sec. IV): build, split, stream.

Stage 3 of the pipeline (notebook 03)::

    python -m mmn dataset WORLD_DIR                       # -> WORLD_DIR/dataset
    python -m mmn dataset WORLD_DIR --conf authors-code   # -> WORLD_DIR/dataset-authors-code

builds the Lidar maps if they are missing, mines every submap (:mod:`mmn.mining`, at most 2
processes), writes one folder per submap atomically (so an interrupted build resumes where it
stopped), then the index and a report (pairs per run and per class, keypoint counts, rejections by
rule, mining precision against the world's truth with and without the occlusion test).
``--held-out-only`` mines just the held-out traversal (the test data a trained checkpoint is
evaluated on; what ``python -m mmn demo`` builds): the dataset is marked partial, its train and val
splits refuse to open, and a later build without the flag mines the rest.

**Split** (the paper's Sec. V-A): the world's ``test_run`` is held out whole, plus the last 10 % of the
submaps (at least one) of every other traversal -> ``test``. The validation split is carved out of the
rest: ``round(10 %)`` of the remaining submaps (at least one when two or more remain), taken from the
end of the training block of the training traversals in turn (the submap just before each
traversal's test block first). No submap is in two splits. All traversals drive the same route, so
validation and test measure new traversals of known places -- as the paper's test does.

**Layout** (format ``mmn-dataset/1``)::

    DATASET/dataset.json        schema below, splits, counts, the mining configuration
    DATASET/report.json         counts by rule, per run, per class; precision; timings
    DATASET/<split>_pairs.csv   the index for people (the loaders read the .npy files)
    DATASET/submaps/<run>/<NNN>/
        pairs.npy        structured (P,)   one row per (patch, volume) pair: mining.PAIR_DTYPE
        patches.npy      uint8 (P, 3, 128, 128) RGB, bicubic, centred on the SIFT keypoint
        keypoints.npy    structured (M,)   one row per 3D keypoint / volume: mining.KEYPOINT_DTYPE
        volumes.npy      float32 (M, 1024, 3) the map points within 1 m, centred on the keypoint,
                         x east, y north, z up (gravity-aligned from the INS); zero-padded at the end
                         (``keypoints["num_points"]`` real points), randomly subsampled (seeded) above
        stats.json       the unit's counters and precision; written last: marks the unit finished
        test/            test split only (Sec. IV-C): queries.npy (one row per kept frame, with the
                         INS and the true T_submap_camera), query_keypoints.npy (every usable SIFT
                         keypoint of every query, no suppression), keypoints.npy + volumes.npy (every
                         ISS keypoint with >= 100 points, no suppression; ISS with the denser
                         ``test_iss_non_max_radius``), gt_pairs.npy

Test-query patches are *not* stored (every SIFT patch of every query image would take ~50 KB each,
gigabytes for the tiny world): their geometry is, and :func:`load_test_queries` crops them from the
image on demand (optionally cached under ``DATASET/cache``).

**Loaders** (never read everything into memory: shards are opened with ``mmap_mode="r"``):
:class:`TripletDataset` (anchor patch, positive volume, negative volume) for training with the
authors' negative sampling (:class:`ConcatTripletDataset` joins the training splits of several worlds),
:class:`RetrievalSet` (all volumes of each submap) for validation, and
:func:`load_test_queries` for localisation.

**Volumes with fewer points.** Stored volumes hold up to 1024 points. Asking a loader for
``num_points`` < 1024 (the CPU presets use 256) draws that many of the real points without
replacement with a generator seeded by ``(seed, run, submap, keypoint)``: the same volume always gets
the same points for a given seed, in every loader and epoch. Volumes with fewer real points than asked
are zero-padded (as the authors did); the network fills padding itself.

The parts:

* :mod:`~mmn.dataset.reader` the format, :class:`DatasetInfo`, the training and validation loaders.
* :mod:`~mmn.dataset.queries` the test split's queries (:class:`TestQuery`, :func:`load_test_queries`).
* :mod:`~mmn.dataset.figures` the figures of notebook 03 (examples, statistics, precision).
* :mod:`~mmn.dataset.build` splits, building, the report, :func:`ensure_dataset`, the stages' inputs.
* :mod:`~mmn.dataset.cli` the command line (:func:`main`; ``python -m mmn.dataset``).
"""

from .reader import (_load_npy, ConcatTripletDataset, DatasetInfo, FORMAT, resample_volume, RetrievalSet, SCHEMA, select_units,
                     TEST_FILES, TripletDataset, unit_places, UNIT_FILES)
from .queries import load_test_queries, TestQuery
from .figures import find_examples, plot_examples, plot_precision, plot_statistics
from .build import (assign_splits, build_dataset, BuildReport, dataset_from_args, default_output,
                    ensure_dataset, format_report, resolve_dataset, write_unit)
from .cli import main

__all__ = [
    # reader
    "FORMAT", "UNIT_FILES", "TEST_FILES", "SCHEMA", "ConcatTripletDataset", "DatasetInfo", "resample_volume", "TripletDataset",
    "RetrievalSet", "unit_places", "select_units",
    # queries
    "TestQuery", "load_test_queries",
    # figures
    "find_examples", "plot_examples", "plot_statistics", "plot_precision",
    # build
    "assign_splits", "BuildReport", "write_unit", "default_output", "build_dataset", "format_report",
    "ensure_dataset", "resolve_dataset", "dataset_from_args",
    # cli
    "main",
    # used through this package by mmn.retrieval (the old module defined it)
    "_load_npy",
]
