"""Between two re-cuts a change d of td (since a keyframe's interval was cut) is carried by the
first-order shift of each observation along its image velocity, z + d * v_img (Qin & Shen's
td factor; vio.factors.reprojection). What that leaves out is 1/2 (image acceleration) d^2.
The default td.recut_threshold_ms bounds d, so it must keep that term far below the pixel
noise on the hardest motion the simulator makes - and the check must be able to fail: a 5 ms
threshold breaks the bound on the same motion."""
from __future__ import annotations

import numpy as np
import pytest

from vio.configs.loader import load_config
from vio.datasets.sim.camera import Projector, default_calib
from vio.datasets.sim.routes import make_route
from vio.datasets.sim.world import make_world

BOUND_PX = 0.01          # 1 % of the 1 px pixel noise


def _worst_shift_error_px(route_name: str, speed: float, d: float) -> float:
    """Largest |z(t + d) - z(t) - d zdot(t)| in pixels over the route's visible landmarks
    (true motion, every 50 ms of 2..14 s; zdot by the central difference, so the value is
    |(z(t+d) + z(t-d)) / 2 - z(t)|: 1/2 zddot d^2 to third order)."""
    proj = Projector(default_calib())
    route = make_route(route_name, speed, 15.0, 1.0)
    X = make_world(route, np.random.default_rng(0)).points
    worst = 0.0
    for t in np.arange(2.0, 14.0, 0.05):
        s = route(np.array([t - d, t, t + d]))
        Pc = [proj.to_cam(X, s.p[i], s.R[i]) for i in range(3)]
        ok = proj.project_cam(Pc[1])[1]
        if not ok.any():
            continue
        z = [P[ok, :2] / P[ok, 2:3] for P in Pc]
        worst = max(worst, float(np.abs(0.5 * (z[2] + z[0]) - z[1]).max()) * proj.model.focal)
    return worst


@pytest.mark.parametrize("route_name,speed", [("slalom", 3.4), ("shake", 2.0)])
def test_the_default_recut_threshold_keeps_the_first_order_shift_below_a_hundredth_of_a_pixel(route_name, speed):
    d = float(load_config(None)["td"]["recut_threshold_ms"]) * 1e-3
    assert _worst_shift_error_px(route_name, speed, d) < BOUND_PX
    # the measure is not vacuous: the error grows as d^2 and at 5 ms it exceeds the bound
    assert _worst_shift_error_px(route_name, speed, 5e-3) > BOUND_PX
