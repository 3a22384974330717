"""vio.observations.FrameObservations: the per-frame tuples made on demand from compact storage
equal the ones made up front from the full-precision tracks (the reference below is the
straightforward construction), and the storage stays ~12 bytes per observation."""
from __future__ import annotations

import vio  # noqa: F401
import numpy as np

from vio.observations import FrameObservations
from vio.datasets.sim import core as sim_core
from vio.factors.camera import CameraModel


def _reference(seq, cam):
    """Frame by frame, in float64: (ids, xy, vel, row - H/2, uv)."""
    ft = seq.frames.t_ns
    t = (ft - ft[0]) * 1e-9
    out, prev = [], None
    for f, tf in enumerate(ft):
        m = seq.tracks.t_ns == tf
        ids, uv = seq.tracks.track_id[m], seq.tracks.uv[m]
        o = np.argsort(ids, kind="stable")      # the sort the compact store does not need
        ids, uv = ids[o], uv[o]
        xy = cam.undistort(uv) if len(uv) else np.zeros((0, 2))
        vel = np.zeros_like(xy)
        if prev is not None:
            _, ia, ib = np.intersect1d(ids, prev[0], return_indices=True)
            vel[ia] = (xy[ia] - prev[1][ib]) / (t[f] - t[f - 1])
        out.append((ids, xy, vel, uv[:, 1] - cam.height / 2.0, uv))
        prev = (ids, xy)
    return out


def test_frame_observations_match_the_full_precision_reference():
    sim = sim_core.simulate(route="slalom", speed=3.0, duration=2.0, seed=2)
    seq = sim.seq
    cam = CameraModel(seq.cam)
    ref = _reference(seq, cam)
    ft = seq.frames.t_ns
    order = np.lexsort((seq.tracks.track_id, seq.tracks.t_ns))
    fidx = np.searchsorted(ft, seq.tracks.t_ns[order])
    bounds = np.searchsorted(fidx, np.arange(ft.shape[0] + 1))
    obs = FrameObservations(seq.tracks.track_id[order], seq.tracks.uv[order], bounds,
                            (ft - ft[0]) * 1e-9, cam.undistort, cam.height)
    assert len(obs) == len(ref)
    # out of order, twice, and past the cache: the same values every time
    obs.CACHE_FRAMES = 3
    for f in list(range(len(ref)))[::-1] + list(range(len(ref))):
        got = obs[f]
        exp = ref[f]
        np.testing.assert_array_equal(got[0], exp[0])
        assert got[0].dtype == np.int64
        np.testing.assert_allclose(got[4], exp[4], atol=1e-4)            # float32 pixels
        np.testing.assert_allclose(got[3], exp[3], atol=1e-4)
        np.testing.assert_allclose(got[1], exp[1], atol=1e-6)            # ~1e-4 px / focal
        np.testing.assert_allclose(got[2], exp[2], atol=1e-6 / 0.05 * 2)
    assert np.count_nonzero(obs[5][2]) > 0                               # velocities made
    n = len(seq.tracks.t_ns)
    stored = obs._ids.nbytes + obs._uv.nbytes
    assert stored <= 12 * n, stored / n


def test_residuals_npz_streamed_from_the_part_file_equals_savez(tmp_path):
    # vio.pipeline writes residuals.npz block by block from the raw part file; it must read
    # back (np.load) exactly as np.savez_compressed of the whole arrays would
    from vio.pipeline import RESIDUAL_COLUMNS, _residuals_npz_from_part
    rng = np.random.default_rng(0)
    R = rng.normal(size=(1000, 10))
    R[:, 1] = rng.integers(0, 10**9, 1000)
    part = tmp_path / "r.part"
    R.tofile(part)
    _residuals_npz_from_part(part, tmp_path / "a.npz", 1.7e9, {"focal_px": 458.0}, block_rows=77)
    np.savez_compressed(tmp_path / "b.npz", focal_px=458.0,
                        **{k: f(R, 1.7e9) for k, (_, _, f) in RESIDUAL_COLUMNS.items()})
    a, b = np.load(tmp_path / "a.npz"), np.load(tmp_path / "b.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in b.files:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # the float-noise columns are stored (deflate saves ~5 % of them at most of the write's
    # CPU), the stamps and ids deflated
    import zipfile
    from vio.pipeline import RESIDUAL_STORED
    kinds = {i.filename[:-4]: i.compress_type for i in zipfile.ZipFile(tmp_path / "a.npz").infolist()}
    assert {k for k, c in kinds.items() if c == zipfile.ZIP_STORED} == set(RESIDUAL_STORED)
    assert kinds["t_cam_s"] == kinds["track_id"] == zipfile.ZIP_DEFLATED
