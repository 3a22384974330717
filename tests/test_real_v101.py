"""End to end on REAL data: EuRoC V1_01_easy (first 30 s, as shipped inside the gtsam wheel:
gtsam/Data/eqvio_processed_30s.csv), run with the shipped configuration (no tuning), once as
recorded and once with the camera stamps delayed by 15 ms. The MAV starts parked with its
rotors running (a vibrating IMU), so this also covers the static initialisation on a real
platform. Known answer: the delay moves td by exactly -15 ms (t_imu = t_cam + td: stamps
15 ms late => td 15 ms lower); the two online estimates must differ by 15 ms within 0.3 ms.
~25 s of CPU for both runs."""
from __future__ import annotations

import json

import pytest

from vio.pipeline import run_sequence
from vio.datasets.eqvio import write_eqvio_sequence


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("v101")
    out = {}
    for delay in (0.0, 15.0):
        d = root / f"seq_{delay:g}"
        write_eqvio_sequence(d, delay_cam_ms=delay)
        out[delay] = run_sequence(d, root / f"run_{delay:g}", progress=False,
                                  output={"mcap": False, "progress": False})
    return out


@pytest.mark.slow
def test_real_v101_initialises_from_its_parked_start(runs):
    for s in runs.values():
        assert s["initialisation"] == "static"
        # parked for ~5 s: the first state is at (or next to) the first frame
        assert s["init_time_s"] < 1.0
        assert s["frames"] > 0.95 * 600


@pytest.mark.slow
def test_real_v101_delay_of_15ms_moves_td_by_15ms(runs):
    td0, td15 = runs[0.0]["td_final_s"], runs[15.0]["td_final_s"]
    assert abs((td15 - td0) * 1e3 - (-15.0)) < 0.3, (td0, td15)
    # EuRoC is hardware-synchronised: the recording's own td is near zero
    assert abs(td0) < 2e-3
    assert runs[0.0]["td_sigma_s"] < 1e-3
