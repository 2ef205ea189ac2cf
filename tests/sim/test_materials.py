"""The spectral library: physical bounds, the red edge, resampling, families."""

import numpy as np
import pytest

from sim.materials import (MATERIALS, NATIVE_WAVELENGTH_NM, family_curve, material_table, pick_family_member,
                           prospect_d, resample)
from sim.radiometry import MODEL_WAVELENGTH_NM as WL

REQUIRED = ["deciduous_leaf", "conifer_needle", "pine_top", "grass_blade", "grass_canopy", "dirt", "white_tarp",
            "black_tarp", "humvee_green", "humvee_tan", "camo_net", "camo_net_back", "shed_wall", "shingle_roof",
            "panel_black", "panel_gray", "panel_white", "concrete", "brick_facade", "asphalt", "metal", "rock",
            "flag_red", "flag_orange", "bark"]


def _at(nm):
    return int(np.argmin(np.abs(WL - nm)))


def test_every_material_is_physical_on_the_model_grid_and_says_where_it_comes_from():
    assert set(REQUIRED) <= set(MATERIALS)
    tab = material_table(list(MATERIALS))
    assert tab.reflectance.shape == (len(MATERIALS), WL.size)
    for arr in (tab.reflectance, tab.transmittance):
        assert np.isfinite(arr).all() and arr.min() >= 0.0 and arr.max() <= 1.0
    assert np.all(tab.reflectance + tab.transmittance <= 1.0)
    assert np.all(tab.reflectance + tab.specular_rho[:, None] <= 1.0)
    for m in MATERIALS.values():
        assert len(m.source) > 20, m.name
        fam = m.family_at()
        assert np.isfinite(fam).all() and fam.min() >= 0 and fam.max() <= 1, m.name


@pytest.mark.parametrize("name", ["deciduous_leaf", "conifer_needle", "pine_top", "grass_blade", "grass_canopy"])
def test_vegetation_shows_the_red_edge_and_the_green_peak(name):
    r = MATERIALS[name].reflectance_at()
    assert r[_at(802.5)] > 5 * r[_at(672.5)]
    assert r[_at(552.5)] > r[_at(472.5)] and r[_at(552.5)] > r[_at(672.5)]
    assert 0.3 < r[_at(852.5)] < 0.7


def test_leaves_transmit_in_the_nir_and_the_brighter_pine_top_is_brighter():
    for name in ("deciduous_leaf", "conifer_needle", "pine_top", "grass_blade"):
        t = MATERIALS[name].transmittance_at()
        assert t[_at(852.5)] > 0.3 and t[_at(672.5)] < 0.1
    top, needle = MATERIALS["pine_top"].reflectance_at(), MATERIALS["conifer_needle"].reflectance_at()
    assert top[_at(552.5)] > needle[_at(552.5)]


def test_more_chlorophyll_darkens_the_red_and_not_the_nir():
    r_lo, _ = prospect_d(1.5, 20.0, 8.0, 0.0, 0.0, 0.01, 0.005)
    r_hi, _ = prospect_d(1.5, 70.0, 8.0, 0.0, 0.0, 0.01, 0.005)
    red, nir = NATIVE_WAVELENGTH_NM == 670, NATIVE_WAVELENGTH_NM == 850
    assert r_hi[red] < 0.7 * r_lo[red]
    assert r_hi[nir] == pytest.approx(r_lo[nir], rel=0.02)


def test_man_made_pigment_edges():
    white, red, black = (MATERIALS[n].reflectance_at() for n in ("white_tarp", "flag_red", "black_tarp"))
    assert white[_at(382.5)] < 0.6 * white[_at(502.5)]  # TiO2 absorbs in the near UV
    assert red[_at(652.5)] > 5 * red[_at(502.5)]
    assert black.max() < 0.1


def test_resample_averages_bins_exactly_for_linear_curves():
    line = 0.2 + 4e-4 * (NATIVE_WAVELENGTH_NM - 350.0)
    np.testing.assert_allclose(resample(line, WL), 0.2 + 4e-4 * (WL - 350.0), atol=1e-12)
    # a 1 nm spike is spread over its 5 nm bin, its integral kept
    spike = np.zeros_like(NATIVE_WAVELENGTH_NM)
    spike[NATIVE_WAVELENGTH_NM == 500] = 1.0
    assert resample(spike, WL).sum() * 5.0 == pytest.approx(1.0)
    with pytest.raises(ValueError, match="outside"):
        resample(line, np.arange(300.0, 400.0, 5.0))


def test_material_table_indexes_and_double_sided_net():
    tab = material_table(["grass_canopy", "camo_net", "camo_net_back", "dirt"])
    assert tab.names[1] == "camo_net"
    assert list(tab.back_index) == [-1, 2, 1, -1]
    assert tab.transmittance[1].max() > 0 and tab.transmittance[0].max() == 0
    np.testing.assert_allclose(tab.reflectance[3], MATERIALS["dirt"].reflectance_at())
    with pytest.raises(KeyError, match="unobtainium"):
        material_table(["dirt", "unobtainium"])


def test_family_curves_and_member_picking():
    grass = MATERIALS["grass_canopy"]
    fam = grass.family_at()
    np.testing.assert_allclose(family_curve(grass, 0.0), fam.mean(axis=0))
    hi, lo = family_curve(grass, np.array([2.0, -2.0]))
    assert np.all(hi >= lo) and hi[_at(852.5)] > lo[_at(852.5)]
    # a texel with a member's own z-scores picks that member, single- and multi-band
    bands = np.array([552.5, 852.5])
    vals = np.stack([np.interp(bands, NATIVE_WAVELENGTH_NM, r) for r in grass.family_at(NATIVE_WAVELENGTH_NM)])
    z = (vals - vals.mean(0)) / vals.std(0)
    assert list(pick_family_member(grass, z, bands)) == list(range(len(z)))
    assert list(pick_family_member(grass, z[:, 1], bands[1:])) == list(range(len(z)))
    with pytest.raises(ValueError, match="texture bands"):
        pick_family_member(grass, z, bands[:1])
