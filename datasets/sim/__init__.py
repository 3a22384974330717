"""The simulator behind ``vio simulate``: analytic routes, IMU, landmarks, camera tracks,
images and injectable timing effects. Import ``simulate`` from here; it writes nothing
until ``SimResult.write`` is called (through vio.datasets.io)."""
from .core import SimResult, load_truth, simulate, truth_path, T0_NS  # noqa: F401
from .effects import EFFECT_PARAMS, ORDER as EFFECT_ORDER, parse_effect  # noqa: F401
from .routes import ROUTES  # noqa: F401
