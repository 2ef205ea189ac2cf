"""Atmosphere: SPECTRL2 against ASTM G173 and the 10:00 case, the sky distribution, the path anchors."""

import numpy as np
import pvlib
import pytest

from sim.atmosphere import (AtmosphericPath, Atmosphere, UNIFORM_SKY, estimate_turbidity_500nm,
                            precipitable_water_cm, sky_radiance, sky_radiance_shape, sky_view_weight,
                            solar_irradiance, water_vapour_density_g_m3)
from sim.pose import look_direction
from sim.radiometry import MODEL_WAVELENGTH_NM as WL

AUG28 = 240
TEN_ZENITH = 53.318
TEN = Atmosphere(pressure_hpa=990.0, temperature_c=22.0, relative_humidity_pct=60.0)
SUN = look_direction(68.07, 90.0 - TEN_ZENITH)


def _at(nm):
    return int(np.argmin(np.abs(WL - nm)))


def test_precipitable_water_and_vapour_density_are_plausible():
    assert 1.5 < precipitable_water_cm(22.0, 60.0) < 3.5
    # 20 degC saturated air holds 17.3 g m-3 (standard psychrometric tables)
    assert water_vapour_density_g_m3(20.0, 100.0) == pytest.approx(17.3, abs=0.2)


def test_spectrl2_direct_matches_astm_g173_by_100nm_bins():
    """G173 (SMARTS, AM1.5, tau500 0.084, 1.42 cm water, 0.34 atm-cm ozone) is an independent reference."""
    atm = Atmosphere(1013.25, 25.0, 50.0, ozone_cm=0.34, aerosol_turbidity_500nm=0.084,
                     precipitable_water_override_cm=1.42)
    irr = solar_irradiance(atm, 48.236, 80)
    ref = pvlib.spectrum.get_reference_spectra()
    x, d = ref.index.to_numpy(), 1000.0 * ref["direct"].to_numpy()
    for lo in range(400, 1100, 100):
        ours = irr.E_dir_normal[(WL > lo) & (WL < lo + 100)].mean()
        theirs = d[(x >= lo) & (x <= lo + 100)].mean()
        assert ours == pytest.approx(theirs, rel=0.06), lo


def test_ten_oclock_irradiance_is_plausible():
    irr = solar_irradiance(TEN, TEN_ZENITH, AUG28)
    assert 450.0 < irr.ghi_wm2 < 800.0
    mu = np.cos(np.radians(TEN_ZENITH))
    assert irr.dhi_wm2 < irr.dni_wm2 * mu
    vis_nir = WL > 450.0  # in the near UV the sky outshines the beam, as it should
    assert np.all(irr.E_diffuse[vis_nir] < irr.E_dir_normal[vis_nir] * mu)
    assert 900.0 < irr.E_dir_normal[_at(552.5)] < 1700.0  # W m-2 um-1
    # blue sky: the diffuse fraction falls with wavelength
    frac = irr.E_diffuse / irr.E_global_horizontal
    assert frac[_at(402.5)] > 2 * frac[_at(852.5)]
    night = solar_irradiance(TEN, 95.0, AUG28)
    assert not night.E_dir_normal.any() and night.ghi_wm2 == 0.0


def test_turbidity_fitted_to_global_radiation_round_trips():
    hazy = Atmosphere(990.0, 22.0, 60.0, aerosol_turbidity_500nm=0.3)
    g = solar_irradiance(hazy, TEN_ZENITH, AUG28).ghi_wm2
    assert estimate_turbidity_500nm(g, TEN, TEN_ZENITH, AUG28) == pytest.approx(0.3, abs=1e-3)
    assert estimate_turbidity_500nm(2000.0, TEN, TEN_ZENITH, AUG28) == 0.0
    assert estimate_turbidity_500nm(50.0, TEN, TEN_ZENITH, AUG28) == 2.0
    with pytest.raises(ValueError, match="radiation"):
        estimate_turbidity_500nm(float("nan"), TEN, TEN_ZENITH, AUG28)


@pytest.mark.parametrize("sky_type", [UNIFORM_SKY, 1, 12, 13])
@pytest.mark.parametrize("sun_zenith", [20.0, TEN_ZENITH, 80.0])
def test_sky_radiance_integrates_to_the_diffuse_irradiance(sky_type, sun_zenith):
    e_d = np.array([100.0, 250.0])
    sun = look_direction(68.07, 90.0 - sun_zenith)
    # a midpoint rule in (zenith, azimuth), independent of the module's Gauss-Legendre normalisation
    nz, na = 600, 720
    th = (np.arange(nz) + 0.5) * (np.pi / 2 / nz)
    ph = (np.arange(na) + 0.5) * (2 * np.pi / na)
    T, P = np.meshgrid(th, ph, indexing="ij")
    d = np.stack([np.sin(T) * np.sin(P), np.sin(T) * np.cos(P), np.cos(T)], -1)
    L = sky_radiance(d, sun, e_d, sky_type)
    e = np.sum(L * (np.cos(T) * np.sin(T))[..., None], axis=(0, 1)) * (np.pi / 2 / nz) * (2 * np.pi / na)
    np.testing.assert_allclose(e, e_d, rtol=2e-3)


def test_clear_sky_is_brightest_near_the_sun_and_uniform_sky_is_flat():
    near = SUN * np.cos(np.radians(3)) + np.array([0, 0, 1]) * np.sin(np.radians(3))
    near /= np.linalg.norm(near)
    anti = look_direction(68.07 + 180.0, 90.0 - TEN_ZENITH)
    s = sky_radiance_shape(np.stack([near, np.array([0, 0, 1.0]), anti]), SUN, 12)
    assert s[0] > 4 * s[1] and s[1] > s[2]
    np.testing.assert_allclose(sky_radiance_shape(np.stack([near, anti]), SUN, UNIFORM_SKY), 1 / np.pi)
    assert sky_radiance_shape(np.array([1.0, 0.0, -0.1]) / np.linalg.norm([1.0, 0.0, -0.1]), SUN, 12) == 0.0


def _cosine_samples(normal, k, rng):
    u = rng.random((k, 2))
    r, phi = np.sqrt(u[:, 0]), 2 * np.pi * u[:, 1]
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - r * r)], -1)
    n = np.asarray(normal, float)
    t = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    t /= np.linalg.norm(t)
    return local @ np.stack([t, np.cross(n, t), n])


def test_sky_view_weight_is_the_shape_factor_for_a_uniform_sky():
    rng = np.random.default_rng(1)
    up = _cosine_samples([0, 0, 1.0], 100000, rng)
    wall = _cosine_samples([1.0, 0, 0], 100000, rng)
    d = np.stack([up, wall])
    vis = d[..., 2] > 0  # nothing above the horizon blocks; the ground blocks below it
    w = sky_view_weight(d, vis, SUN, UNIFORM_SKY)
    assert w[0] == pytest.approx(1.0, abs=1e-12)
    assert w[1] == pytest.approx(0.5, abs=0.01)  # a vertical wall sees half the sky
    aniso = sky_view_weight(d, vis, SUN, 12)
    assert aniso[0] == pytest.approx(1.0, abs=0.01)  # the Monte Carlo estimate of the normalised integral


def test_path_transmission_over_35_m_follows_lowtran7_roughly():
    """LOWTRAN7 over ~35 m horizontal: T ~0.999 except 0.957 (762 nm, O2-A) and 0.987 (940 nm, water).

    SPECTRL2's band models on a 5 nm grid put the O2-A band within 0.03 of LOWTRAN's value and the
    940 nm water band deeper (0.91-0.92 at 60 % RH, 22 degC) than LOWTRAN's 0.987: hence the tolerances.
    """
    irr = solar_irradiance(TEN, TEN_ZENITH, AUG28)
    path = AtmosphericPath.build(TEN, irr, SUN)
    t = path.transmission(np.array([0.0, 35.0, 1000.0]))
    np.testing.assert_allclose(t[0], 1.0)
    t35 = t[1]
    for nm in (552.5, 652.5, 867.5, 1047.5):
        assert 0.99 < t35[_at(nm)] <= 1.0, nm
    assert abs(t35[_at(762.5)] - 0.957) < 0.03
    assert t35[_at(762.5)] < min(t35[_at(752.5)], t35[_at(777.5)]) - 0.005
    assert abs(t35[_at(937.5)] - 0.987) < 0.08
    assert t35[_at(937.5)] < min(t35[_at(882.5)], t35[_at(1002.5)]) - 0.005
    assert np.all(t[2] < t35)
    assert t35[_at(402.5)] < t35[_at(652.5)]  # Rayleigh and aerosol extinction fall with wavelength


def test_path_radiance_grows_with_range_and_peaks_forward():
    irr = solar_irradiance(TEN, TEN_ZENITH, AUG28)
    path = AtmosphericPath.build(TEN, irr, SUN)
    toward = np.stack([SUN, SUN, SUN])
    L = path.radiance(np.array([0.0, 35.0, 1000.0]), toward)
    np.testing.assert_allclose(L[0], 0.0)
    assert np.all(L[2] > L[1]) and np.all(L[1] > 0)
    back = path.radiance(np.array([1000.0]), -SUN[None, :])
    assert np.all(back[0] < L[2])
    with pytest.raises(ValueError, match="range_m"):
        path.transmission(np.array([-1.0]))


def test_bad_weather_values_name_the_field():
    with pytest.raises(ValueError, match="relative_humidity_pct"):
        Atmosphere(990.0, 20.0, 140.0)
    with pytest.raises(ValueError, match="pressure_hpa"):
        Atmosphere(float("nan"), 20.0, 40.0)


@pytest.mark.parametrize("sky_type", [1, 5, 8, 12, 15])
def test_the_compiled_sky_shape_is_sky_radiance_shape_ray_by_ray(sky_type):
    from sim.atmosphere import sky_radiance_shape, sky_shape_at, sky_shape_constants

    rng = np.random.default_rng(sky_type)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)             # both hemispheres: zero below the horizon
    for sun in ([0.3, -0.5, 0.8], [0.9, 0.1, 0.05], [0.0, 0.0, 1.0]):
        s = np.asarray(sun) / np.linalg.norm(sun)
        want = sky_radiance_shape(d, s, sky_type)
        k = sky_shape_constants(s, sky_type)
        got = np.array([sky_shape_at(x, y, z, s, k) for x, y, z in d])
        assert (want == 0).sum() > 100
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=0)
