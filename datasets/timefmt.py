"""Formatting of times and of the td sign in words (t_imu = t_cam + td)."""
from __future__ import annotations


def td_words(td_s: float | None, sigma_s: float | None = None) -> str:
    """'td = -12.00 ms ± 0.10 (camera stamps are 12.00 ms late)'."""
    if td_s is None:
        return "td unknown"
    ms = td_s * 1e3
    sig = f" ± {sigma_s * 1e3:.2f}" if sigma_s is not None else ""
    if abs(ms) < 0.005:
        words = "camera and IMU stamps agree"
    elif ms < 0:
        words = f"camera stamps are {abs(ms):.2f} ms late"
    else:
        words = f"camera stamps are {ms:.2f} ms early"
    return f"td = {ms:+.2f}{sig} ms ({words})"
