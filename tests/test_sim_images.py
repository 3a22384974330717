"""Simulated images: blobs sit at the tracks and can be tracked, brightness follows exposure,
long exposures blur, PNGs are written and read back."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from vio.datasets.sim import simulate


@pytest.fixture(scope="module")
def slalom_fixed():
    return simulate("slalom", duration=3.0, images=True, exposure="fixed", exposure_ms=3.0,
                    pixel_noise_px=0.0, still_start_s=0.0)


def test_images_are_grey_uint8_one_per_frame(slalom_fixed):
    res = slalom_fixed
    assert sorted(res.images) == list(range(len(res.seq.frames)))
    img = res.images[0]
    assert img.dtype == np.uint8 and img.shape == (480, 752)


def test_klt_follows_the_blobs_to_the_next_frame(slalom_fixed):
    """Pyramidal LK started at the true track positions of frame j lands on the true
    positions in frame j+1 (median error well below a pixel)."""
    res = slalom_fixed
    tr = res.seq.tracks
    stamps = res.seq.frames.t_ns
    errs = []
    for j in range(5, len(stamps) - 1, 6):
        a = tr.t_ns == stamps[j]
        b = tr.t_ns == stamps[j + 1]
        ida, idb = tr.track_id[a], tr.track_id[b]
        common, ia, ib = np.intersect1d(ida, idb, return_indices=True)
        p0 = tr.uv[a][ia].astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(res.images[j], res.images[j + 1], p0, None,
                                             winSize=(15, 15), maxLevel=3)
        ok = st.ravel() == 1
        errs.append(np.linalg.norm(p1.reshape(-1, 2)[ok] - tr.uv[b][ib][ok], axis=1))
    e = np.concatenate(errs)
    assert len(e) > 300
    assert np.median(e) < 0.5, np.median(e)
    assert np.mean(e < 1.0) > 0.7


def test_brightness_follows_auto_exposure_without_saturating():
    res = simulate("corridor", duration=5.0, images=True, exposure="auto")
    e = res.seq.frames.exposure_ns.astype(float)
    m = np.array([res.images[j].mean() for j in range(len(e))])
    assert np.corrcoef(np.log(e), np.log(m))[0, 1] > 0.98
    assert m.max() / m.min() > 2.0                       # a visible swing
    sat = max(float((res.images[j] >= 255).mean()) for j in res.images)
    dark = max(float((res.images[j] <= 0).mean()) for j in res.images)
    assert sat < 0.01 and dark < 0.01


def test_long_exposure_blurs():
    def sharpness(ms):
        res = simulate("shake", duration=2.5, images=True, exposure="fixed", exposure_ms=ms,
                       still_start_s=0.0, speed=3.0)
        s = []
        for j in range(10, len(res.images)):
            img = res.images[j].astype(np.float32)
            s.append(cv2.Laplacian(cv2.GaussianBlur(img, (0, 0), 0.8), cv2.CV_32F).var() / img.mean() ** 2)
        return float(np.mean(s))
    assert sharpness(20.0) < 0.5 * sharpness(2.0)


def test_images_written_and_loaded(tmp_path):
    from vio.datasets.io import load_sequence

    res = simulate("shake", duration=1.5, images=True)
    out = tmp_path / "SEQ"
    res.write(out)
    seq = load_sequence(out, require_images=True)
    assert all(p is not None for p in seq.frames.paths)
    img = cv2.imread(str(seq.frames.paths[3]), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(img, res.images[3])
