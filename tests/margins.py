"""Bounds of closed-loop results, each with the margin its test derives.

A closed-loop run (servo, extractor, estimator) is chaotic in its last bits: another CPU's or BLAS kernel's rounding
gives another trajectory, equally valid. Its tests therefore assert what the run says of itself (its stated 1-sigma)
or a bound with a stated reason, never one draw a few percent under a fixed number. ``within`` asserts a bound and,
with ``USROBOT_MARGINS=FILE`` set, appends value / bound of every check to FILE (JSON lines), so that runs under
several kernels show how much margin each check keeps (``tools/margins.py``).
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

from benchmarks.worlds import compare
from usrobot.spatial import SpatialCalibration

#: Error / sigma allowed per parameter. The worlds benchmark measures error / sigma RMS <= 1.4 per parameter over
#: its labs (docs/benchmarks.md); |z| > 5 is then a 3.6-sigma event of that spread (p ~ 3e-4 per parameter, ~2e-3
#: for the 8 of one campaign): a test failing it shows a stated uncertainty that is not honest, not a kernel's rounding.
Z_MAX = 5.0
#: The physical bound on top: an error a user would call wrong whatever its sigma (the worlds benchmark's
#: "silently wrong" line, which a trusted calibration must never cross).
WRONG = {"translation_mm": 0.5, "rotation_deg": 0.3, "sx_percent": 0.5, "sy_percent": 0.5}


def _log(record: dict[str, Any]) -> None:
    path = os.environ.get("USROBOT_MARGINS")
    if path:
        record["test"] = os.environ.get("PYTEST_CURRENT_TEST", "?").split(" ")[0]
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")


def within(name: str, value: float, bound: float, why: str = "") -> None:
    """Assert ``value <= bound`` (a closed-loop figure against its derived bound); the ratio is logged."""
    value, bound = float(value), float(bound)
    _log({"check": name, "value": value, "bound": bound, "ratio": value / bound if bound else math.inf})
    assert value <= bound, f"{name} = {value:.6g} over its bound {bound:.6g}" + (f" ({why})" if why else "")


def at_least(name: str, value: float, bound: float, why: str = "") -> None:
    """Assert ``value >= bound``; logged as bound / value (<= 1 passes, as for ``within``)."""
    value, bound = float(value), float(bound)
    _log({"check": name, "value": value, "bound": bound, "ratio": bound / value if value else math.inf})
    assert value >= bound, f"{name} = {value:.6g} under its bound {bound:.6g}" + (f" ({why})" if why else "")


def calibration_z(calib: dict[str, Any], truth: SpatialCalibration) -> dict[str, float]:
    """Signed error / stated 1-sigma of every parameter of a ``calibration.json`` against the truth (the worlds
    benchmark's own comparison)."""
    return compare(calib, truth)["z"]


def stated_sigma(calib: dict[str, Any]) -> dict[str, float]:
    """The stated 1-sigma of the error norms: translation (mm) and rotation (deg) as the root sum of squares of
    their components' sigmas (the RMS of the norm), the scales' in percent."""
    s = calib["std"]
    return {
        "translation_mm": 1e3 * math.sqrt(s["tx_m"] ** 2 + s["ty_m"] ** 2 + s["tz_m"] ** 2),
        "rotation_deg": math.sqrt(s["euler_a_deg"] ** 2 + s["euler_b_deg"] ** 2 + s["euler_c_deg"] ** 2),
        "sx_percent": 100 * s["sx_m_per_px"] / calib["sx_m_per_px"],
        "sy_percent": 100 * s["sy_m_per_px"] / calib["sy_m_per_px"],
    }


def assert_calibration_honest(
    calib: dict[str, Any], truth: SpatialCalibration, sigma_max: dict[str, float] | None = None
) -> None:
    """The calibration is as accurate as it says, and says it is accurate: every parameter within ``Z_MAX`` stated
    sigmas of the truth, every error norm under the wrong line, and each stated sigma of the norms under
    ``sigma_max`` (default half the wrong line: a 2-sigma error is not wrong; a test of a campaign that must reach
    a target passes its own, with the reason)."""
    compared = compare(calib, truth)
    for k, z in compared["z"].items():
        within(f"|error| / sigma {k}", abs(z), Z_MAX, "the stated uncertainty is honest")
    for k, e in compared["error"].items():
        within(f"error {k}", e, WRONG[k], "never wrong")
    limits = {k: v / 2 for k, v in WRONG.items()} | (sigma_max or {})
    for k, s in stated_sigma(calib).items():
        within(f"stated sigma {k}", s, limits[k], "accurate")


def campaign_truth(campaign_dir: Any) -> SpatialCalibration:
    """The simulated world's truth of a campaign folder (its ``campaign.yaml`` copy of the config)."""
    import yaml

    with open(f"{campaign_dir}/campaign.yaml", encoding="utf-8") as f:
        return SpatialCalibration(**yaml.safe_load(f)["sim"]["truth"])


#: ``sigma_max`` of a full campaign on B-mode frames that must be accurate: each stated 1-sigma of the norms within
#: the 0.1 mm / 0.1 deg / 0.1 % the worlds benchmark asks of a lab. The error itself is one draw of a distribution
#: that wide (0.03-0.07 mm over the kernels for a stated 0.04 mm), so it is bounded through ``Z_MAX``, not against
#: 0.1; the stated sigma is a mean over the samples and varies less (0.024-0.049 deg over the kernels: half the bound)
ACCURATE = {"translation_mm": 0.1, "rotation_deg": 0.1, "sx_percent": 0.1, "sy_percent": 0.1}
