"""TUM and td.csv readers: forgiving about form, strict about content; td report figures."""
import numpy as np
import pytest

from vio.errors import SequenceError
from vio.eval import tdreport as TR
from vio.eval.tum import read_tum, write_tum
from test_eval_synth import camera_stamps, slalom


def test_tum_roundtrip_keeps_nanoseconds_and_quaternion_order(tmp_path):
    p = slalom(camera_stamps(5.0))
    write_tum(tmp_path / "a.tum", p, header="timestamp tx ty tz qx qy qz qw")
    q = read_tum(tmp_path / "a.tum")
    assert np.allclose(q.t_s, p.t_s, atol=1e-9, rtol=0) and np.allclose(q.p, p.p, atol=1e-9)
    assert np.allclose(q.q, p.q, atol=1e-9)
    line = (tmp_path / "a.tum").read_text().splitlines()[1].split()
    assert float(line[7]) == pytest.approx(p.q[0, 0], abs=1e-9)     # qw last on disk


def test_tum_forgiving_about_form(tmp_path):
    f = tmp_path / "b.tum"
    f.write_bytes(b"# comment\r\n\r\n1.0 0 0 0 0 0 0 1\r\n  2.0\t1  0 0   0 0 0 1  \r\n3.0,2,0,0,0,0,0.7071068,0.7071068\r\n")
    q = read_tum(f)
    assert len(q) == 3 and q.p[2, 0] == 2.0
    assert q.q[2] == pytest.approx([0.7071068, 0, 0, 0.7071068], abs=1e-6)   # renormalised, w first


@pytest.mark.parametrize("body,line,msg", [
    ("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n", 2, "8 fields"),
    ("1 0 0 0 0 0 0 1\n2 0 0 x 0 0 0 1\n", 2, "not a number"),
    ("1 0 0 0 0 0 0 1\n2 0 0 nan 0 0 0 1\n", 2, "non-finite"),
    ("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 2\n", 2, "quaternion norm"),
    ("# c\n1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", 3, "does not increase"),
])
def test_tum_strict_about_content(tmp_path, body, line, msg):
    f = tmp_path / "c.tum"
    f.write_text(body)
    with pytest.raises(SequenceError, match=msg) as e:
        read_tum(f)
    assert e.value.line == line


def test_tum_binary_file_is_an_error_naming_the_line(tmp_path):
    # a bag or a zip named as the ground truth once ended in a UnicodeDecodeError traceback
    f = tmp_path / "b.tum"
    f.write_bytes(b"# gt\r\n1 0 0 0 0 0 0 1\r\n\x89PNG\x00\xff\n2 0 0 0 0 0 0 1\n")
    with pytest.raises(SequenceError, match="is not text") as e:
        read_tum(f)
    assert e.value.line == 3


def test_tum_empty_is_an_error(tmp_path):
    (tmp_path / "d.tum").write_text("# only a comment\n")
    with pytest.raises(SequenceError, match="no poses"):
        read_tum(tmp_path / "d.tum")


def _td_csv(path, rows):
    path.write_text("#t [s],td [s],sigma [s],excitation,status\n" + "".join(f"{r}\n" for r in rows))
    return path


def test_td_csv_reader_and_summary(tmp_path):
    rows = [f"{10 + 0.05 * k:.3f}, {-0.012 + 0.001 * np.exp(-k):.6f}, 0.0005, 1.0, "
            f"{'held' if 20 <= k < 30 else 'estimating'}" for k in range(60)]
    s = TR.read_td_csv(_td_csv(tmp_path / "td.csv", rows))
    assert len(s) == 60 and s.status[25] == "held"
    d = TR.td_summary(s)
    assert d["n_held"] == 10 and d["held_intervals_s"] == [(pytest.approx(11.0), pytest.approx(11.5))]
    assert "camera stamps are 12.00 ms late" in d["words"]
    assert d["td_final_s"] == pytest.approx(-0.012, abs=1e-6)


@pytest.mark.parametrize("row,msg", [("1.0,0,0,1", "5 fields"), ("1.0,0,0,1,guessing", "status"), ("1.0,a,0,1,held", "not a number")])
def test_td_csv_strict(tmp_path, row, msg):
    with pytest.raises(SequenceError, match=msg):
        TR.read_td_csv(_td_csv(tmp_path / "td.csv", [row]))


def test_td_vs_exposure_recovers_slope_and_writes_figures(tmp_path):
    # frames at 20 Hz with a varying exposure; td follows td0 + 0.5 * exposure (stamp at start
    # of exposure), td.csv rows stamped in the IMU clock (t_cam + td)
    n = 400
    t_ns = np.int64(10**18) + (np.arange(n) * 50_000_000).astype(np.int64)
    ex_ns = (4e6 + 3e6 * np.sin(np.arange(n) / 25.0)).astype(np.int64)
    td = -0.012 + 0.5 * ex_ns * 1e-9 + np.random.default_rng(0).normal(0, 1e-5, n)
    t_imu = t_ns * 1e-9 + td
    rows = [f"{t_imu[k]:.9f},{td[k]:.9f},0.0002,2.0,estimating" for k in range(n)]
    _td_csv(tmp_path / "td.csv", rows)
    rep = TR.td_report(tmp_path, t_ns, ex_ns, plots=True)
    vx = rep["vs_exposure"]
    assert vx["n"] == n
    assert vx["slope"] == pytest.approx(0.5, abs=0.01) and vx["rho"] > 0.99
    assert vx["intercept_s"] == pytest.approx(-0.012, abs=1e-4)
    for f in ("td_over_time.png", "td_vs_exposure.png"):
        assert (tmp_path / f).stat().st_size > 10_000
    # constant exposure: no slope, and it says why
    rep = TR.td_report(tmp_path, t_ns, np.full(n, 5_000_000), plots=False)
    assert rep["vs_exposure"]["slope"] is None and "does not vary" in rep["vs_exposure"]["reason"]
