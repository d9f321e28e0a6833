"""ISS and SIFT keypoints on synthetic inputs whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from mmn import keypoints as K
from mmn.errors import DataFormatError


def _box_surface(size=(2.0, 1.5, 1.0), spacing=0.04, noise=0.002, seed=0):
    """Points on the six faces of an axis-aligned box at the origin (its 8 corners are the only
    places without a repeated principal direction)."""
    g = np.random.default_rng(seed)
    sx, sy, sz = size
    faces = []
    for axis, extent in enumerate(size):
        others = [i for i in range(3) if i != axis]
        a = np.arange(0, size[others[0]] + 1e-9, spacing)
        b = np.arange(0, size[others[1]] + 1e-9, spacing)
        A, B = np.meshgrid(a, b, indexing="ij")
        for level in (0.0, extent):
            p = np.zeros((A.size, 3))
            p[:, others[0]] = A.ravel()
            p[:, others[1]] = B.ravel()
            p[:, axis] = level
            faces.append(p)
    pts = np.unique(np.round(np.concatenate(faces), 6), axis=0)
    return pts + g.normal(0, noise, pts.shape), np.array([[x, y, z] for x in (0, sx) for y in (0, sy)
                                                          for z in (0, sz)])


def test_iss_finds_the_box_corners_and_returns_map_indices():
    pts, corners = _box_surface()
    kp = K.iss_keypoints(pts, K.IssConfig(salient_radius=0.2, non_max_radius=0.2))
    assert len(kp) >= 8
    # every keypoint is a map point, and its index says which
    np.testing.assert_array_equal(kp.positions, pts[kp.index])
    assert np.all(np.diff(kp.index) > 0)                         # sorted by index, no repeats
    # keypoints prefer edges (near two faces at once): 15 cm bands along the edges are 37 % of the
    # surface, but hold most keypoints
    to_faces = np.sort(np.minimum(np.abs(kp.positions), np.abs(np.array([2.0, 1.5, 1.0]) - kp.positions)),
                       axis=1)
    assert np.mean(to_faces[:, 1] < 0.15) >= 0.6
    # the corners are found
    dist = np.linalg.norm(corners[:, None] - kp.positions[None], axis=2).min(1)
    assert np.mean(dist < 0.25) >= 0.75


def test_iss_is_deterministic_and_voxel_option_keeps_valid_indices():
    pts, _ = _box_surface(seed=1)
    cfg = K.IssConfig(salient_radius=0.2, non_max_radius=0.2)
    a, b = K.iss_keypoints(pts, cfg), K.iss_keypoints(pts, cfg)
    np.testing.assert_array_equal(a.index, b.index)
    v = K.iss_keypoints(pts, K.IssConfig(salient_radius=0.2, non_max_radius=0.2, voxel_m=0.08))
    assert len(v) > 0
    np.testing.assert_array_equal(v.positions, pts[v.index])


def test_iss_on_empty_and_flat_clouds_and_bad_input():
    assert len(K.iss_keypoints(np.zeros((0, 3)))) == 0
    g = np.random.default_rng(0)
    plane = np.column_stack([g.uniform(0, 5, 5000), g.uniform(0, 5, 5000), np.zeros(5000)])
    assert len(K.iss_keypoints(plane)) == 0                       # a plane has no ISS keypoint
    with pytest.raises(DataFormatError):
        K.iss_keypoints(np.full((10, 3), np.nan))
    with pytest.raises(DataFormatError):
        K.iss_keypoints(np.zeros((10, 2)))


def test_neighbour_counts_and_repeatability():
    pts = np.array([[0, 0, 0], [0.5, 0, 0], [2, 0, 0]], float)
    np.testing.assert_array_equal(K.neighbour_counts(pts, pts[:1], 1.0), [2])
    a = np.array([[0, 0, 0], [10, 0, 0]], float)
    b = np.array([[0.1, 0, 0]], float)
    assert K.repeatability(a, b, 0.2) == 0.5
    assert K.repeatability(a, np.zeros((0, 3)), 0.2) == 0.0
    assert np.isnan(K.repeatability(np.zeros((0, 3)), b, 0.2))


def _blob_image(centres, sigmas, size=200):
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    img = np.full((size, size), 40.0)
    for (cx, cy), s in zip(centres, sigmas):
        img += 180.0 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    return np.clip(img, 0, 255).astype(np.uint8)


def test_sift_finds_blobs_with_their_scale():
    centres = [(60.0, 60.0), (140.0, 130.0)]
    sigmas = [3.0, 6.0]
    img = _blob_image(centres, sigmas)
    kp = K.sift_keypoints(np.repeat(img[:, :, None], 3, axis=2))    # RGB input works
    assert len(kp) >= 2
    found = []
    for (cx, cy), s in zip(centres, sigmas):
        d = np.hypot(kp.xy[:, 0] - cx, kp.xy[:, 1] - cy)
        i = int(np.argmin(d))
        assert d[i] < 1.0
        found.append(kp.scale[i])
    # scale = sigma / 1.6 follows the blob size: twice the blob, twice the scale
    assert 1.6 < found[1] / found[0] < 2.5
    assert 0.7 < found[0] * K.SIFT_BASE_SIGMA / sigmas[0] < 1.4
    # deterministic order: by decreasing response; one keypoint per location
    assert np.all(np.diff(kp.response) <= 0)
    assert len(np.unique(kp.xy, axis=0)) == len(kp)
    assert np.all((kp.orientation >= 0) & (kp.orientation < 360))
    np.testing.assert_array_equal(K.sift_keypoints(img).as_array(), kp.as_array())


def test_sift_on_a_blank_image_and_bad_input():
    assert len(K.sift_keypoints(np.full((64, 64), 128, np.uint8))) == 0
    with pytest.raises(DataFormatError):
        K.sift_keypoints(np.zeros((8, 8, 4), np.uint8))
    with pytest.raises(DataFormatError):
        K.sift_keypoints(np.zeros((8, 8), np.float32))


def test_sift_mask_and_valid_pixels_of_an_undistorted_image():
    img = _blob_image([(60.0, 60.0), (140.0, 130.0)], [3.0, 3.0])
    mask = np.zeros(img.shape, np.uint8)
    mask[:, 100:] = 1
    kp = K.sift_keypoints(img, mask=mask)
    assert len(kp) >= 1 and np.all(kp.xy[:, 0] >= 99)

    class Model:  # a LUT whose left quarter maps outside the raw image (undistortion's black edge)
        h = w = 40
        u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        u = u - 10
        lut = np.stack([u.ravel(), v.ravel()])

    valid = K.valid_pixel_mask(Model, (40, 40), border_px=2)
    assert valid[:, :12].sum() == 0 and valid[5:-5, 15:-5].all()
    assert valid[:2].sum() == 0 and valid[-2:].sum() == 0
