"""Semantic classes of the synthetic world (ids are stored in ground-truth files and map points).

Id 0 is "no surface" (sky in an image); 255 is "unknown" (real RobotCar data has no labels).
``GROUPS`` gathers the classes the way the failure analysis reports them.
"""

from __future__ import annotations

import numpy as np

NAMES = (
    "sky",           # 0: no surface hit
    "road",          # 1
    "sidewalk",      # 2
    "kerb",          # 3
    "wall",          # 4: facade wall surface (brick, plaster, stone...)
    "window",        # 5: glass, recessed
    "window_frame",  # 6
    "door",          # 7
    "ledge",         # 8: string courses, sills, cornices
    "roof",          # 9: roof edges and parapets seen from the street
    "pole",          # 10: lamp posts, sign posts
    "sign",          # 11: sign plates
    "bollard",       # 12
    "car",           # 13: parked cars
    "tree_trunk",    # 14
    "tree_crown",    # 15
)
ID = {name: i for i, name in enumerate(NAMES)}
UNKNOWN = 255

GROUND = (ID["road"], ID["sidewalk"], ID["kerb"])

GROUPS = {
    "ground": GROUND,
    "facade": (ID["wall"], ID["door"], ID["ledge"], ID["roof"]),
    "window": (ID["window"], ID["window_frame"]),
    "pole": (ID["pole"], ID["sign"], ID["bollard"]),
    "car": (ID["car"],),
    "tree": (ID["tree_trunk"], ID["tree_crown"]),
}

# RGB in [0, 1] for figures (one per id).
COLORS = np.array([
    (0.55, 0.75, 0.95), (0.30, 0.30, 0.32), (0.65, 0.62, 0.58), (0.85, 0.85, 0.80),
    (0.80, 0.45, 0.35), (0.15, 0.35, 0.60), (0.95, 0.90, 0.70), (0.55, 0.30, 0.15),
    (0.90, 0.70, 0.40), (0.50, 0.20, 0.25), (0.20, 0.20, 0.20), (0.90, 0.10, 0.10),
    (0.95, 0.60, 0.00), (0.20, 0.60, 0.90), (0.45, 0.30, 0.15), (0.20, 0.65, 0.25),
])


def is_ground(labels: np.ndarray) -> np.ndarray:
    return np.isin(np.asarray(labels), GROUND)


def group_of(labels: np.ndarray) -> np.ndarray:
    """Group name per label (``"other"`` for sky/unknown)."""
    labels = np.asarray(labels)
    out = np.full(labels.shape, "other", dtype=object)
    for g, ids in GROUPS.items():
        out[np.isin(labels, ids)] = g
    return out


def color_of(labels: np.ndarray) -> np.ndarray:
    labels = np.asarray(labels)
    c = np.full(labels.shape + (3,), 0.5)
    ok = labels < len(NAMES)
    c[ok] = COLORS[labels[ok]]
    return c
