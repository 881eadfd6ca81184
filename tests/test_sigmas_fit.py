"""towerwatch models sigmas: the σ fits recover what synthetic errors were drawn with."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_host.commands.sigmas import fit_dsf, fit_edge_sigma
from pipeline.gcdr import DEFAULT_DSF


def test_edge_sigma_fit_recovers_floor_and_growth():
    rng = np.random.default_rng(3)
    h = rng.uniform(8.0, 150.0, 6000)
    sigma = np.hypot(2.0, 0.08 * h)
    err = rng.laplace(0.0, sigma / math.sqrt(2.0))          # Laplace of std σ
    fit = fit_edge_sigma(np.stack([h, err], 1))
    assert fit["floor_px"] == pytest.approx(2.0, abs=0.4)
    assert fit["per_height"] == pytest.approx(0.08, abs=0.012)
    assert all(b["n"] >= 50 for b in fit["bins"])


def test_edge_sigma_fit_refuses_too_few_boxes():
    with pytest.raises(ValueError, match="no height bin"):
        fit_edge_sigma(np.array([[20.0, 1.0]] * 10))


def test_dsf_fit_measures_filled_bins_keeps_the_placeholder_elsewhere_and_never_falls():
    rng = np.random.default_rng(4)
    rows = []
    for z, true_factor in ((60.0, 3.0), (120.0, 2.0)):          # a dip the table must not copy
        base = 0.05
        err = rng.laplace(0.0, base * true_factor / math.sqrt(2.0), 4000)
        rows += [(z, e, base) for e in err]
    fit = fit_dsf(np.array(rows))
    by = {b["from_m"]: b for b in fit["bins"]}
    assert by[40.0]["measured"] and by[40.0]["factor"] == pytest.approx(3.0, rel=0.08)
    assert by[80.0]["measured"] and by[80.0]["factor"] == pytest.approx(2.0, rel=0.08)
    assert not by[0.0]["measured"] and by[0.0]["factor"] == DEFAULT_DSF.factors[0]
    assert fit["factors"] == sorted(fit["factors"])              # non-decreasing with range
    assert fit["factors"][4] == fit["factors"][3]                # the dip is lifted to the bin before
    assert fit["factors"][5] >= fit["factors"][4]


def test_the_command_names_a_missing_folder_and_writes_nothing(tmp_path, capsys):
    from firmware_host import cli
    out = tmp_path / "fit.json"
    assert cli.main(["models", "sigmas", "--work", str(tmp_path / "none"), "--json", str(out)]) == 2
    assert "none" in capsys.readouterr().err and not out.exists()
