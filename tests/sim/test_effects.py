"""The effect library's operators and the truth profiles that name them."""

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from controller.config import ConfigError, load, load_data
from sim.effects import EFFECTS, Context, apply, apply_all, blur, check_params, heat_kernel, spectral_values
from sim.truth_profile import TruthProfile

LINES, SAMPLES, BANDS = 40, 30, 6
TRUTH = Path(__file__).resolve().parents[2] / "configs" / "truth"


def truth_profiles(pattern: str) -> list[Path]:
    """The profiles matching *pattern*; none is a broken path, not a pass."""
    found = sorted(TRUTH.glob(pattern))
    assert found, f"no truth profile matches {TRUTH / pattern}"
    return found


def context(**kw):
    closed = np.zeros(LINES, bool)
    closed[:5] = closed[-5:] = True
    mat = np.zeros((LINES, SAMPLES), int)
    mat[10:20, 5:15] = 1
    lobe = np.zeros((LINES, SAMPLES))
    lobe[20:25, 20:25] = 0.5
    base = dict(shutter_closed=closed, bias=np.full(BANDS, 100.0), gain=np.linspace(0.1, 0.2, BANDS),
                wavelength_nm=np.linspace(500, 750, BANDS), line_rate_hz=20.0, material=mat,
                material_names=("grass", "pine_top"), lobe=lobe, noise_covariance=np.eye(BANDS) * 4.0,
                linearisation={"sun_azimuth": np.ones((LINES, SAMPLES, BANDS))})
    base.update(kw)
    return Context(**base)


def counts(ctx, seed=0):
    rng = np.random.default_rng(seed)
    c = 100.0 + rng.uniform(50, 400, (LINES, SAMPLES, BANDS))
    c[ctx.shutter_closed] = 100.0
    return c


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_neutral_parameters_change_nothing(name):
    ctx = context()
    cube = counts(ctx)
    params = dict(EFFECTS[name].params)
    if name == "material_scale":
        params["material"] = "pine_top"
    assert np.allclose(apply(name, params, cube, ctx, rng=np.random.default_rng(0)), cube)


def test_parameters_are_bounded_and_named():
    with pytest.raises(ValueError, match="outside"):
        check_params("psf", {"sigma_px": -1.0})
    with pytest.raises(ValueError, match="no parameter 'sigma'"):
        check_params("psf", {"sigma": 1.0})
    with pytest.raises(ValueError, match="not one of"):
        check_params("glare", {})


def test_stray_light_only_while_the_shutter_is_open():
    ctx = context()
    cube = counts(ctx)
    out = apply("stray_light", {"counts": 7.0, "counts_p1": 1.0}, cube, ctx)
    d = out - cube
    assert np.all(d[ctx.shutter_closed] == 0)
    assert np.allclose(d[~ctx.shutter_closed], 7.0 + np.linspace(-1, 1, BANDS))
    with pytest.raises(ValueError, match="raw counts"):
        apply("stray_light", {"counts": 7.0}, cube, ctx, domain="radiance")


def test_dark_drift_is_linear_between_the_dark_region_centres():
    ctx = context()
    cube = counts(ctx)
    d = apply("dark_drift", {"start": 1.0, "end": 8.0}, cube, ctx) - cube
    assert d[2, 0, 0] == pytest.approx(1.0)  # centre of lines 0-4
    assert d[LINES - 3, 0, 0] == pytest.approx(8.0)  # centre of the last 5 lines
    assert np.allclose(np.diff(d[:, 0, 0]), 7.0 / (LINES - 5))


def test_gain_multiplies_the_signal_above_bias():
    ctx = context()
    cube = counts(ctx)
    out = apply("gain", {"error": 0.1}, cube, ctx)
    assert np.allclose(out - 100.0, 1.1 * (cube - 100.0))
    assert np.allclose(out[ctx.shutter_closed], 100.0)


def test_blur_is_a_gaussian_of_the_declared_variance():
    k = heat_kernel(1.3)
    x = np.arange(len(k)) - len(k) // 2
    assert k.sum() == pytest.approx(1.0)
    assert (k * x * x).sum() == pytest.approx(1.69, rel=1e-3)  # truncated at 4 sigma + 1
    img = ndimage.gaussian_filter(np.random.default_rng(1).normal(size=(60, 60, 1)), (2, 2, 0))
    # A wide discrete Gaussian approaches the sampled one of scipy.ndimage
    ref = ndimage.gaussian_filter(img, (3.0, 3.0, 0), mode="reflect", truncate=6)
    assert np.abs(blur(img, 3.0) - ref).max() < 0.01 * np.abs(ref).max()
    assert blur(np.ones((10, 10, 2)), 2.0) == pytest.approx(np.ones((10, 10, 2)))


def test_psf_and_defocus_leave_the_dark_lines_and_defocus_the_far_field_alone():
    ctx = context()
    cube = counts(ctx)
    psf = apply("psf", {"sigma_px": 1.5}, cube, ctx)
    assert np.array_equal(psf[ctx.shutter_closed], cube[ctx.shutter_closed])
    assert psf[~ctx.shutter_closed].std() < cube[~ctx.shutter_closed].std()
    dfc = apply("defocus", {"sigma_px": 1.5, "onset": 0.5}, cube, ctx)
    assert np.allclose(dfc[:, :10], cube[:, :10])  # far field (first samples) sharp
    assert np.array_equal(dfc[ctx.shutter_closed], cube[ctx.shutter_closed])
    assert dfc[~ctx.shutter_closed][:, -5:].std() < cube[~ctx.shutter_closed][:, -5:].std()


def _defocus_by_columns(signal, sigma_px, onset):
    """The defocus as its docstring states it, one column at a time with scipy.ndimage: each sample blurred along
    the lines by the discrete Gaussian of its own variance, then each output sample gathered along the line by
    its own."""
    lines, samples, _ = signal.shape
    frac = np.arange(samples) / (samples - 1)
    t = (sigma_px * np.clip((frac - onset) / (1 - onset), 0, None)) ** 2
    along = np.stack([ndimage.correlate1d(signal[:, s], heat_kernel(np.sqrt(t[s])), axis=0, mode="reflect")
                      if t[s] > 0 else signal[:, s] for s in range(samples)], axis=1)
    out = np.empty_like(signal)
    for s in range(samples):
        if t[s] == 0:
            out[:, s] = along[:, s]
            continue
        k = heat_kernel(np.sqrt(t[s]))
        h = len(k) // 2
        cols = np.arange(s - h, s + h + 1)
        cols = np.where(cols < 0, -cols - 1, np.where(cols >= samples, 2 * samples - cols - 1, cols))
        out[:, s] = np.einsum("j,ljb->lb", k, along[:, cols])
    return out


@pytest.mark.parametrize("sigma_px, onset", [(1.5, 0.6), (3.0, 0.2), (0.4, 0.0)])
def test_defocus_blurs_each_sample_by_its_own_gaussian(sigma_px, onset):
    """Against the per-column definition made with scipy: each sample's own kernel, not a blend of a few."""
    ctx = context()
    cube = counts(ctx)
    got = apply("defocus", {"sigma_px": sigma_px, "onset": onset}, cube, ctx)
    sl = ~ctx.shutter_closed
    bias = 100.0  # the context's bias in every band
    want = _defocus_by_columns(cube[sl] - bias, sigma_px, onset) + bias
    # The kernels differ in their far tails only: the definition cuts each at its own 4 sigma + 1, the operator
    # all at the widest one's (a few 1e-6 of the weight at the smallest widths).
    np.testing.assert_allclose(got[sl], want, rtol=0, atol=1e-5 * np.abs(want).max())


def cubic_spectrum(wl):
    """A spectrum cubic in wavelength [nm]: the band shift's spline reproduces it exactly."""
    x = (np.asarray(wl) - 600.0) / 100.0
    return 20.0 + 4.0 * x + 3.0 * x ** 2 - 1.5 * x ** 3


def test_band_shift_is_exact_for_a_spectrum_cubic_in_wavelength():
    ctx = context()
    wl = ctx.wavelength_nm
    rad = np.broadcast_to(cubic_spectrum(wl), (LINES, SAMPLES, BANDS)).copy()
    out = apply("band_shift", {"d_lambda_nm": 3.0}, rad, ctx, domain="radiance")
    assert np.allclose(out[~ctx.shutter_closed], cubic_spectrum(wl + 3.0))
    assert np.array_equal(out[ctx.shutter_closed], rad[ctx.shutter_closed])


def test_pose_lag_shifts_along_lines():
    ctx = context()
    cube = counts(ctx)
    out = apply("pose_lag", {"dt_s": 0.1}, cube, ctx)  # two lines at 20 Hz
    o = ctx.open_lines
    assert np.allclose(out[o][:-2], cube[o][2:])
    ramp = np.broadcast_to((np.arange(LINES) * 3.0)[:, None, None], cube.shape) + 100.0
    half = apply("pose_lag", {"dt_s": 0.025}, ramp, ctx)
    assert np.allclose(half[o][:-1], ramp[o][:-1] + 1.5)


def test_material_specular_missing_object_and_sun_azimuth():
    ctx = context()
    cube = counts(ctx)
    out = apply("material_scale", {"material": "pine_top", "factor": 1.2}, cube, ctx)
    m = ctx.material == 1
    assert np.allclose(out[m] - 100, 1.2 * (cube[m] - 100))
    assert np.allclose(out[~m], cube[~m])
    spec = apply("specular", {"amplitude": 10.0}, cube, ctx) - cube
    assert np.allclose(spec, ctx.lobe[:, :, None] * 10.0 / ctx.gain)
    obj = apply("missing_object", {"line_frac": 0.5, "sample_frac": 0.5, "radius_px": 4.0, "radiance": 20.0},
                cube, ctx)
    covered = np.isclose(obj, 100 + 20.0 / ctx.gain).all(axis=2)
    assert abs(covered.sum() - np.pi * 3.5 ** 2) < 12
    sun = apply("sun_azimuth", {"d_phi_deg": 2.0}, cube, ctx) - cube
    assert np.allclose(sun[~ctx.shutter_closed], 2.0)
    with pytest.raises(ValueError, match="re-render"):
        apply("sun_azimuth", {"d_phi_deg": 2.0}, cube, context(linearisation={}))


def test_noise_adds_the_missing_variance():
    ctx = context()
    cube = np.full((LINES, SAMPLES, BANDS), 100.0)
    out = apply("noise", {"scale": 2.0}, cube, ctx, rng=np.random.default_rng(3))
    assert (out - cube).var() == pytest.approx(3 * 4.0, rel=0.05)


def test_apply_all_orders_optics_before_electronics():
    ctx = context()
    cube = counts(ctx)
    effects = [("stray_light", {"counts": 5.0}), ("psf", {"sigma_px": 1.0})]
    expect = apply("stray_light", {"counts": 5.0}, apply("psf", {"sigma_px": 1.0}, cube, ctx), ctx)
    assert np.allclose(apply_all(effects, cube, ctx), expect)


def test_spectral_values_are_legendre_over_the_band_range():
    v = spectral_values({"c": 1.0, "c_p1": 2.0, "c_p2": 3.0}, "c", [400.0, 500.0, 600.0])
    assert np.allclose(v, [1 - 2 + 3, 1 - 1.5, 1 + 2 + 3])


def test_pose_lag_is_scipys_not_a_knot_spline_read_between_lines():
    from scipy.interpolate import CubicSpline

    ctx = context()
    cube = counts(ctx, seed=3)
    out = apply("pose_lag", {"dt_s": 0.037}, cube, ctx)  # 0.74 line at 20 Hz
    sl = ctx.open_lines
    block = cube[sl] - 100.0
    n = block.shape[0]
    ref = CubicSpline(np.arange(n), block, axis=0)(np.clip(np.arange(n) + 0.74, 0, n - 1)) + 100.0
    assert np.allclose(out[sl], ref, atol=1e-9)


@pytest.mark.parametrize("name", ["stray_light", "gain", "dark_drift", "band_shift", "material_scale", "psf"])
def test_a_context_narrowed_to_some_bands_applies_the_same_effect_there(name):
    ctx = context()
    cube = counts(ctx)
    params = {"stray_light": {"counts": 5.0, "counts_p1": 2.0, "counts_p2": -1.0},
              "gain": {"error": 0.05, "error_p1": 0.02, "error_p2": 0.01},
              "dark_drift": {"start": 1.0, "end": 3.0, "end_p1": 1.0, "start_p2": 0.5},
              "band_shift": {"d_lambda_nm": 2.0}, "material_scale": {"material": "pine_top", "factor": 1.2},
              "psf": {"sigma_px": 0.8}}[name]
    if name == "band_shift":  # the spline runs through the bands present: equal where both are exact
        cube = np.where(ctx.shutter_closed[:, None, None], 100.0, 100.0 + cubic_spectrum(ctx.wavelength_nm) / ctx.gain)
    keep = np.array([1, 2, 3, 4])  # the end bands dropped: the Legendre variable must keep its span
    sub = ctx.select_bands(keep)
    assert sub.span_nm == (500.0, 750.0)
    full = apply(name, params, cube, ctx)[:, :, keep]
    part = apply(name, params, cube[:, :, keep], sub)
    assert np.allclose(full, part)


def test_linear_effects_are_affine_in_their_parameters():
    ctx = context()
    cube = counts(ctx)
    for name, spec in EFFECTS.items():
        if not spec.linear or name == "material_scale":
            continue
        keys = list(spec.bounds)
        lo = {k: spec.bounds[k][0] + 0.1 * (spec.bounds[k][1] - spec.bounds[k][0]) for k in keys}
        hi = {k: spec.bounds[k][0] + 0.6 * (spec.bounds[k][1] - spec.bounds[k][0]) for k in keys}
        mid = {k: 0.5 * (lo[k] + hi[k]) for k in keys}
        a, b, c = (apply(name, p, cube, ctx) for p in (lo, hi, mid))
        assert np.allclose(c, 0.5 * (a + b)), name


@pytest.mark.parametrize("path", truth_profiles("*.toml"), ids=lambda p: p.name)
def test_every_truth_profile_loads(path):
    profile = load(path, TruthProfile)
    for name, params in profile.effect_pairs():
        check_params(name, params)


def test_thesis_profile_holds_what_the_thesis_found():
    profile = load(TRUTH / "thesis.toml", TruthProfile)
    byname = {e.name: e for e in profile.effects}
    assert byname["stray_light"].params["counts"] == pytest.approx(7.0)
    assert byname["material_scale"].material == "pine_top"
    assert {"defocus", "missing_object"} <= set(byname)
    assert {e.object for e in profile.effects if e.name == "missing_object"} == {"flags", "rock"}
    singles = {p.stem.removeprefix("only_") for p in truth_profiles("only_*.toml")}
    assert singles == set(EFFECTS)


def test_bad_truth_profile_names_the_key():
    with pytest.raises(ConfigError, match=r"effects\[0\].params: .*psf.sigma_px"):
        load_data({"name": "x", "effects": [{"name": "psf", "params": {"sigma_px": 99.0}}]}, TruthProfile)
    with pytest.raises(ConfigError, match=r"effects\[0\].name"):
        load_data({"name": "x", "effects": [{"name": "glare"}]}, TruthProfile)
    with pytest.raises(ConfigError, match=r"effects\[0\].material"):
        load_data({"name": "x", "effects": [{"name": "material_scale", "params": {"factor": 1.1}}]}, TruthProfile)


@pytest.mark.parametrize("name,params", [("dark_drift", {"start": 1.0, "end": 6.0, "end_p1": 1.0}),
                                         ("stray_light", {"counts": 5.0}),
                                         ("material_scale", {"material": "pine_top", "factor": 1.2})])
def test_a_context_cut_to_some_lines_applies_the_same_effect_on_them(name, params):
    """Every dark line and a block of open ones, as the attribution's fit lines cut a scan: the lines keep
    their numbers, so the drift between the dark regions is the same line for line."""
    ctx = context()
    cube = counts(ctx)
    keep = np.r_[0:5, 12:22, LINES - 5:LINES]
    part = apply(name, params, cube[keep], ctx.take_lines(keep))
    assert np.allclose(part, apply(name, params, cube, ctx)[keep])
    assert ctx.take_lines(keep).lines.tolist() == keep.tolist()


def test_material_scale_scales_the_materials_own_light_then_blurs_it_as_the_model_did():
    """A pine-top patch covering part of its edge pixels, next to a bright roof: the change is the patch's
    own light (its share of each pixel's sub-samples) scaled and spread by the model's PSF; the roof's light
    is never scaled, however close."""
    from sim.sensor import apply_psf

    ctx = context()
    rad = np.zeros((LINES, SAMPLES, BANDS))
    rad[:, :, :] = 10.0
    rad[10:20, 15:20] = 80.0                                   # the roof, right of the patch
    frac = np.zeros((LINES, SAMPLES))
    frac[10:20, 5:15] = 1.0
    frac[10:20, 14] = 0.5                                      # the patch's edge column is half pine top
    ctx = Context(**{**{f.name: getattr(ctx, f.name) for f in ctx.__dataclass_fields__.values() if f.init},
                     "material_fraction": np.where(ctx.material == 1, frac, 0.0), "psf_px": (0.87, 0.86, 7),
                     "scene_radiance": rad})
    signal = apply_psf(rad, 0.87, 0.86)
    out = apply("material_scale", {"material": "pine_top", "factor": 1.2}, signal, ctx, domain="radiance")
    open_ = ~ctx.shutter_closed
    want = signal + 0.2 * apply_psf(frac[:, :, None] * rad, 0.87, 0.86)
    assert np.allclose(out[open_], want[open_])
    assert np.allclose(out[12, 18], signal[12, 18])            # the roof, past the 7 x 7 kernel: unchanged
    assert out[12, 15, 0] > signal[12, 15, 0]                  # next to the patch: its light spills in


def test_material_scale_blurs_with_the_models_own_kernel_side():
    """A model rendered with an 11 px PSF kernel: the material's change spreads as far as that kernel (to the
    roof 5 px past the patch), not as far as the default 7 px one."""
    from sim.sensor import apply_psf

    ctx = context()
    rad = np.full((LINES, SAMPLES, BANDS), 10.0)
    frac = np.zeros((LINES, SAMPLES))
    frac[10:20, 5:15] = 1.0
    ctx = Context(**{**{f.name: getattr(ctx, f.name) for f in ctx.__dataclass_fields__.values() if f.init},
                     "material_fraction": np.where(ctx.material == 1, frac, 0.0), "psf_px": (2.0, 2.0, 11),
                     "scene_radiance": rad})
    signal = apply_psf(rad, 2.0, 2.0, 11)
    out = apply("material_scale", {"material": "pine_top", "factor": 1.2}, signal, ctx, domain="radiance")
    open_ = ~ctx.shutter_closed
    want = signal + 0.2 * apply_psf(frac[:, :, None] * rad, 2.0, 2.0, 11)
    assert np.allclose(out[open_], want[open_])
    assert out[15, 19, 0] > signal[15, 19, 0] + 1e-3           # 5 px past the patch: only the 11 px kernel reaches
