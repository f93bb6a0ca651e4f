"""u(ks) of a fisheye-measured ks takes the fisheye step's evaluated inputs (indirect level,
cell noise, hidden-cell fill); a journal from before the step stored them falls back to the
documented defaults and says which."""

from __future__ import annotations

import numpy as np
import pytest

from spherelab.protocols import compute

TH = np.linspace(0.0, 180.0, 37)
PH = np.linspace(0.0, 360.0, 73)


def _inputs(**fisheye):
    tt, _ = np.meshgrid(TH, PH, indexing="ij")
    i_dut = 1.0 + 0.8 * np.cos(np.radians(tt)) ** 2
    seen = tt > 20  # a hidden cap, filled
    srdf = 1.0 + 0.03 * np.cos(np.radians(tt))
    fac = {"ks_inputs": {"theta_deg": TH, "phi_deg": PH, "intensity_std": np.ones_like(tt),
                         "fisheye": {"direct_share": 0.05,
                                     "distribution": {"theta_deg": TH.tolist(),
                                                      "phi_deg": PH.tolist(),
                                                      "intensity_per_lm": i_dut.tolist(),
                                                      "seen": seen.tolist()},
                                     **fisheye}}}
    records = {"srdf": {"theta_deg": TH, "phi_deg": PH, "srdf": srdf, "u_srdf": 0.001,
                        "u_srdf_resolution_deg": 10.0},
               "camera_intrinsics": {"focal_x_px": 300.0, "u_focal_rel": 0.001}}
    return fac, records, srdf


def _ks_u(**fisheye):
    fac, records, srdf = _inputs(**fisheye)
    warnings: list[str] = []
    fu = compute.ks_component(fac, records, "d", srdf, warnings, cert_name="standard_lamp.s",
                              trials=4000)
    return fu, [w for w in warnings if w.startswith("fisheye")]


def test_evaluated_inputs_are_used_and_no_default_is_claimed():
    fu, warnings = _ks_u(indirect_u_rel=2e-4, cell_noise_rel=0.05, fill_u_rel=0.1)
    assert warnings == []
    assert fu.assumptions == ("fisheye indirect level, cell noise, hidden-cell fill: evaluated "
                              "by the fisheye step from the run's own images",)
    assert not any("default" in a for a in fu.assumptions)
    src = dict(fu.sources)
    # each part scales with its own input: half the stored value, half the part
    half, _ = _ks_u(indirect_u_rel=1e-4, cell_noise_rel=0.025, fill_u_rel=0.05)
    for part in ("indirect level", "distribution noise", "hidden-cell fill"):
        assert dict(half.sources)[part] == pytest.approx(src[part] / 2, rel=0.1), part


def test_an_old_journal_falls_back_to_the_defaults_naming_each():
    fu, warnings = _ks_u(cell_noise_rel=0.05)
    assert len(warnings) == 2
    assert any("indirect_u_rel" in w and str(compute.DEFAULT_INDIRECT_U_REL) in w
               for w in warnings)
    assert any("fill_u_rel" in w and str(compute.DEFAULT_FILL_U_REL) in w for w in warnings)
    assert fu.assumptions == (
        "fisheye cell noise: evaluated by the fisheye step from the run's own images",
        "fisheye indirect level, hidden-cell fill: documented defaults (the run stored none)")
    same, _ = _ks_u(cell_noise_rel=0.05, indirect_u_rel=compute.DEFAULT_INDIRECT_U_REL,
                    fill_u_rel=compute.DEFAULT_FILL_U_REL)
    assert fu.u_relative == pytest.approx(same.u_relative, rel=1e-12)
