"""Injection-recovery of the closed loop's attribution on small synthetic collections.

Each test builds a structured scene (materials with their own spectra, a
texture, dark lines at both ends, board-correlated noise from
``sim.sensor.correlated_noise``), renders a model twin with its own noise
realisation, injects effects into the "measured" cube with the effect
library's own operators, and checks what ``attribute`` finds.
"""

from functools import lru_cache

import numpy as np
import pytest
from scipy import ndimage

from sim.effects import Context, apply_all
from sim.sensor import correlated_noise
from validation.attribution import SearchSettings, attribute, coregister

MATERIALS = ("grass", "soil", "pine_top", "roof")
LINES, SAMPLES, BANDS, DARK = 96, 48, 16, 8


@lru_cache(maxsize=None)
def scene():
    rng = np.random.default_rng(1000)
    wl = np.linspace(450.0, 900.0, BANDS)
    closed = np.zeros(LINES, bool)
    closed[:DARK] = closed[-DARK:] = True
    yy, xx = np.mgrid[0:LINES, 0:SAMPLES]
    mat = np.zeros((LINES, SAMPLES), int)
    mat[:, 34:] = 1
    for cy, cx, r in ((24, 10, 6), (45, 24, 5), (64, 12, 6), (78, 28, 4)):
        mat[(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = 2
    mat[50:62, 36:45] = 3
    mat[closed] = -1
    # The red edge as bands 30 nm apart and about as wide see it (no band-integrated spectrum is sharper).
    veg = 8 + 45 / (1 + np.exp(-(wl - 710) / 30))
    spectra = np.stack([veg, 15 + 0.03 * (wl - 450), 0.6 * veg + 3, 30 + 0 * wl])  # W m-2 sr-1 um-1
    tex = ndimage.gaussian_filter(rng.standard_normal((LINES, SAMPLES)), 1.5)
    texture = 1 + 0.25 * tex / tex.std()
    radiance = spectra[np.clip(mat, 0, None)] * texture[:, :, None]
    gain = np.linspace(0.1, 0.2, BANDS)
    bias = np.linspace(180, 190, BANDS)
    sigma = 2.5 * np.ones(BANDS)
    board = np.arange(BANDS) % 2
    corr = np.where(board[:, None] == board[None, :], 0.5, 0.15)
    np.fill_diagonal(corr, 1.0)
    cov = corr * np.outer(sigma, sigma)
    lobe = np.exp(-((yy - 56) ** 2 + (xx - 40) ** 2) / (2 * 3.0 ** 2))
    lobe[closed] = 0
    ctx = Context(shutter_closed=closed, bias=bias, gain=gain, wavelength_nm=wl, line_rate_hz=20.0,
                  material=mat, material_names=MATERIALS, lobe=lobe, noise_covariance=cov)
    clean = radiance / gain + bias
    clean[closed] = bias
    return ctx, clean, cov


def collection(seed, effects=(), noise_scale=1.0, measured_clean=None):
    """(measured, synthetic, synthetic noise) counts: the twin and a truth with ``effects``, own noise each."""
    ctx, clean, cov = scene()
    rng = np.random.default_rng(seed)
    noise_s = correlated_noise(clean.shape, cov, rng)
    synthetic = np.rint(clean + noise_s)
    truth = measured_clean if measured_clean is not None else apply_all(effects, clean, ctx)
    measured = np.rint(truth + correlated_noise(clean.shape, cov * noise_scale ** 2, rng))
    return measured, synthetic, noise_s


def draw(name, rng):
    """Random parameters of an effect, large enough to matter, inside its bounds."""
    u = rng.uniform
    sign = rng.choice([-1.0, 1.0])
    return {
        "stray_light": {"counts": u(3, 12)},
        "dark_drift": {"start": u(-2, 2), "end": u(4, 10)},
        "gain": {"error": sign * u(0.03, 0.08)},
        "psf": {"sigma_px": u(0.5, 1.2)},
        "defocus": {"sigma_px": u(1.0, 2.0), "onset": u(0.4, 0.7)},
        "band_shift": {"d_lambda_nm": sign * u(1.5, 3.0)},
        "pose_lag": {"dt_s": sign * u(0.5, 2.0) / 20.0},
        "material_scale": {"material": str(rng.choice(MATERIALS)), "factor": u(1.1, 1.25)},
        "specular": {"amplitude": u(10, 30)},
        "missing_object": {"line_frac": u(0.2, 0.8), "sample_frac": u(0.15, 0.85), "radius_px": u(3, 5),
                           "radiance": u(50, 90)},
    }[name]


def names(result):
    return sorted(e.name for e in result.effects)


#: A 95 % interval misses its truth one time in 20, so the dozen these tests check, each on one draw, would
#: miss one more often than not: each is checked at 99.9 % (its 95 % half-widths stretched by 3.29 / 1.96
#: about the fit).
WIDEN = 3.2905 / 1.96


def covers(fit: float, ci, truth: float) -> bool:
    lo, hi = ci
    return fit - WIDEN * (fit - lo) <= truth <= fit + WIDEN * (hi - fit)


def within_floor(result, factor=1.2):
    d = result.diagnostics
    return d["rms_counts_after"]["rms"] <= factor * d["noise_floor_counts"]


MAIN = {"stray_light": ["counts"], "dark_drift": ["start", "end"], "gain": ["error"], "psf": ["sigma_px"],
        "defocus": ["sigma_px"], "band_shift": ["d_lambda_nm"], "pose_lag": ["dt_s"],
        "material_scale": ["factor"], "specular": ["amplitude"]}


@pytest.mark.parametrize("name", sorted(MAIN) + ["missing_object"])
def test_injected_effect_is_found_with_its_parameters(name):
    ctx, _, _ = scene()
    rng = np.random.default_rng(sum(map(ord, name)))
    params = draw(name, rng)
    measured, synthetic, noise = collection(7, [(name, params)])
    result = attribute(measured, synthetic, ctx, synthetic_noise=noise)
    assert names(result) == [name], result.diagnostics["candidates"][:5]
    (found,) = result.effects
    if name == "missing_object":
        lines = ctx.open_lines
        line = lines.start + params["line_frac"] * (lines.stop - lines.start - 1)
        sample = params["sample_frac"] * (SAMPLES - 1)
        assert found.interval["line"][0] <= line <= found.interval["line"][1]
        assert found.interval["sample"][0] <= sample <= found.interval["sample"][1]
        assert found.effect_params()["radius_px"] == pytest.approx(params["radius_px"], abs=0.5)
        # An occluder: "shaded" is one whose own light may vary from pixel to pixel (a uniform disc is one).
        assert found.provenance["kind"] in ("occluding", "shaded")
    else:
        for key in MAIN[name]:
            assert covers(found.effect_params()[key], found.interval[key], params[key]), \
                (key, params[key], found.effect_params()[key], found.interval[key])
        if name == "material_scale":
            assert found.effect_params()["material"] == params["material"]
    assert found.delta_bic > 10
    assert within_floor(result)
    assert not result.unexplained["flag"], result.unexplained["description"]


def test_noise_scale_is_found_on_the_dark_lines():
    ctx, _, _ = scene()
    measured, synthetic, noise = collection(3, noise_scale=1.6)
    result = attribute(measured, synthetic, ctx, synthetic_noise=noise)
    assert names(result) == ["noise"]
    lo, hi = result.effects[0].interval["scale"]
    assert lo <= 1.6 <= hi
    assert within_floor(result)  # the floor is the measured noise's, so the model's error stays at it


def test_sun_azimuth_found_through_the_rerender_hook():
    ctx, clean, cov = scene()
    rng = np.random.default_rng(0)
    facet = rng.uniform(0, 2 * np.pi, (LINES // 8 + 1, SAMPLES // 8 + 1))
    facet = np.kron(facet, np.ones((8, 8)))[:LINES, :SAMPLES]  # facet azimuths, 8 x 8 px each
    signal = clean - ctx.bias

    def render(d_phi_deg):
        shade = 0.6 + 0.4 * np.cos(facet - np.radians(40.0 + d_phi_deg))
        out = ctx.bias + signal * shade[:, :, None]
        out[ctx.shutter_closed] = ctx.bias
        return out

    noise_s = correlated_noise(clean.shape, cov, rng)
    measured = np.rint(render(3.0) + correlated_noise(clean.shape, cov, rng))
    synthetic = render(0.0) + noise_s

    def rerender(name, params):
        assert name == "sun_azimuth"
        return render(params["d_phi_deg"]) + noise_s

    result = attribute(measured, synthetic, ctx, synthetic_noise=noise_s, rerender=rerender)
    assert names(result) == ["sun_azimuth"]
    lo, hi = result.effects[0].interval["d_phi_deg"]
    assert lo - 0.1 <= 3.0 <= hi + 0.1  # the linearisation's own error is reported, and small
    assert result.diagnostics["linearisation_check"]["sun_azimuth"]["relative_error"] < 0.05
    assert within_floor(result)


@pytest.mark.parametrize("exact", [True, False], ids=["with_synthetic_noise", "without"])
@pytest.mark.parametrize("seed", [11, 12, 13])
def test_clean_truth_selects_nothing(seed, exact):
    ctx, _, _ = scene()
    measured, synthetic, noise = collection(seed)
    result = attribute(measured, synthetic, ctx, synthetic_noise=noise if exact else None)
    assert list(result.effects) == []
    assert abs(result.chi2_dof_after - 1.0) < 0.03
    assert not result.unexplained["flag"]
    assert result.chi2_dof_after == result.chi2_dof_before


@pytest.mark.parametrize("exact", [True, False], ids=["with_synthetic_noise", "without"])
def test_clean_truth_every_candidate_fitted_and_rejected(exact):
    ctx, _, _ = scene()
    measured, synthetic, noise = collection(14)
    result = attribute(measured, synthetic, ctx, synthetic_noise=noise if exact else None,
                       settings=SearchSettings(stop_at_noise=False))
    assert list(result.effects) == []
    table = result.diagnostics["candidates"]
    assert {row["candidate"].split("[")[0] for row in table} >= set(MAIN)
    assert all(row["delta_bic"] <= 10 or row["cv_gain"] <= 0 for row in table)


def test_stray_light_is_not_mistaken_for_gain_the_dark_lines_decide():
    ctx, _, _ = scene()
    measured, synthetic, noise = collection(21, [("stray_light", {"counts": 6.0})])
    result = attribute(measured, synthetic, ctx, synthetic_noise=noise)
    assert names(result) == ["stray_light"]
    after = result.diagnostics["before"]
    assert np.allclose(after["mean_residual_open_counts"], 6.0, atol=0.5)
    assert np.allclose(after["mean_residual_closed_counts"], 0.0, atol=0.5)
    # The same offset in the dark lines too is the bias, not stray light.
    _, clean, _ = scene()
    measured, synthetic, noise = collection(21, measured_clean=clean + 6.0)
    result = attribute(measured, synthetic, ctx, synthetic_noise=noise)
    assert names(result) == ["dark_drift"]
    assert result.effects[0].effect_params()["start"] == pytest.approx(6.0, abs=0.3)
    assert result.effects[0].effect_params()["end"] == pytest.approx(6.0, abs=0.3)


def test_stray_light_and_blur_found_without_the_synthetic_noise():
    ctx, _, _ = scene()
    truth = [("stray_light", {"counts": 7.0}), ("psf", {"sigma_px": 0.9})]
    measured, synthetic, _ = collection(31, truth)
    result = attribute(measured, synthetic, ctx)
    assert names(result) == ["psf", "stray_light"]
    found = {e.name: e for e in result.effects}
    assert found["stray_light"].effect_params()["counts"] == pytest.approx(7.0, abs=0.3)
    assert found["psf"].effect_params()["sigma_px"] == pytest.approx(0.9, abs=0.05)
    assert within_floor(result)


def test_two_effects_at_once_are_both_found():
    ctx, _, _ = scene()
    truth = [("stray_light", {"counts": 5.0}), ("gain", {"error": 0.05})]
    measured, synthetic, noise = collection(41, truth)
    result = attribute(measured, synthetic, ctx, synthetic_noise=noise)
    assert names(result) == ["gain", "stray_light"]
    for e in result.effects:
        key, value = {"gain": ("error", 0.05), "stray_light": ("counts", 5.0)}[e.name]
        assert covers(e.params[key], e.interval[key], value), (key, value, e.params[key], e.interval[key])
    assert within_floor(result)


def test_effect_outside_the_library_is_reported_unexplained():
    ctx, clean, _ = scene()
    ripple = 3.0 * np.sin(2 * np.pi * np.arange(BANDS) / 4)  # a band-to-band pattern, open lines only
    truth = clean.copy()
    truth[~ctx.shutter_closed] += ripple
    measured, synthetic, noise = collection(51, measured_clean=truth)
    result = attribute(measured, synthetic, ctx, synthetic_noise=noise)
    assert list(result.effects) == []
    assert result.unexplained["flag"]
    text = result.unexplained["description"]
    assert "band to band" in text and "open lines" in text
    assert np.allclose(result.unexplained["mean_spectrum_counts"], ripple, atol=0.5)


def test_coregistration_reports_the_shift():
    ctx, clean, _ = scene()
    a = clean[ctx.open_lines]
    b = np.roll(a, (2, -1), axis=(0, 1))  # b(i) = a(i - 2): a(i) = b(i + 2)
    shift = coregister(a, b)
    assert shift["line_shift_px"] == pytest.approx(2.0, abs=0.1)
    assert shift["sample_shift_px"] == pytest.approx(-1.0, abs=0.1)


def test_result_is_json_able():
    import json

    ctx, _, _ = scene()
    measured, synthetic, noise = collection(61, [("stray_light", {"counts": 7.0})])
    result = attribute(measured, synthetic, ctx, synthetic_noise=noise)
    text = json.dumps(result.to_dict())
    assert "stray_light" in text
    assert result.model_counts_after.shape == measured.shape


def test_a_negligible_effect_is_neither_selected_nor_applied():
    """A fit judged physically negligible stays in the candidate table, marked, and is never chosen
    (so never applied to the twin after the loop)."""
    ctx, _, _ = scene()
    measured, synthetic, noise = collection(7, [("pose_lag", {"dt_s": 1.2 / 20.0})])
    result = attribute(measured, synthetic, ctx, synthetic_noise=noise,
                       negligible=lambda name, p: name == "pose_lag")
    assert "pose_lag" not in names(result)
    marked = [c for c in result.diagnostics["candidates"] if c["candidate"] == "pose_lag" and c["negligible"]]
    assert marked and not marked[0]["chosen"]


def test_the_models_own_error_at_mixed_pixels_is_whitened_with_its_band_shape():
    """A twin that mixes the wrong fraction of the neighbouring material into its edge pixels (what finite
    sub-pixel sampling does) has an error spectrum of its own there. Told its per-pixel variance and band
    covariance, the fit of an injected gain is unbiased and chi2/dof is 1; left out, the gain is biased."""
    ctx, clean, cov = scene()
    mat = ctx.material
    edge = (ndimage.morphological_gradient(np.clip(mat, 0, None), size=3) > 0) & ~ctx.shutter_closed[:, None]
    wl = ctx.wavelength_nm
    delta = ((8 + 45 / (1 + np.exp(-(wl - 710) / 15))) - (15 + 0.03 * (wl - 450))) / ctx.gain  # grass - soil
    f = np.where(edge, np.random.default_rng(7).normal(0, 0.15, mat.shape), 0.0)
    measured, synthetic, noise = collection(3, [("gain", {"error": 0.05})])
    twin = synthetic + f[:, :, None] * delta
    unit = float((delta ** 2).mean())
    told = attribute(measured, twin, ctx, candidates=["gain"], synthetic_noise=noise,
                     pixel_variance=np.where(edge, 0.15 ** 2 * unit, 0.0),
                     pixel_covariance=np.outer(delta, delta) / unit)
    blind = attribute(measured, twin, ctx, candidates=["gain"], synthetic_noise=noise)
    assert told.effects[0].effect_params()["error"] == pytest.approx(0.05, rel=0.02)
    assert abs(told.chi2_dof_after - 1) < 0.05
    assert abs(blind.effects[0].effect_params()["error"] - 0.05) > 0.05 * 0.05 and blind.chi2_dof_after > 3
    with pytest.raises(ValueError, match="pixel_covariance: shape"):
        attribute(measured, twin, ctx, candidates=["gain"], pixel_variance=np.zeros(mat.shape),
                  pixel_covariance=np.eye(3))


def test_a_large_scan_is_fitted_on_blocks_of_lines_and_finds_what_every_pixel_finds(monkeypatch):
    """Above ``FIT_PX`` usable pixels the global effects are searched, refitted and given their intervals on
    blocks of whole lines (some of each dark region's lines kept, margins as far as the operators reach left
    out of the fit); the twin after and the residual's report see every pixel. It must choose what the search
    over every pixel chooses, each parameter of that search inside its interval."""
    from validation.attribution import select

    measured, synthetic, noise = collection(21, [("stray_light", {"counts": 7.0}), ("psf", {"sigma_px": 0.8})])
    ctx, _, _ = scene()
    full = attribute(measured, synthetic, ctx, synthetic_noise=noise)
    monkeypatch.setattr(select, "FIT_PX", 1000)
    monkeypatch.setattr(select, "FIT_BLOCK_LINES", 24)
    monkeypatch.setattr(select, "FIT_MARGIN_LINES", 8)
    monkeypatch.setattr(select, "FIT_DARK_LINES", 4)
    part = attribute(measured, synthetic, ctx, synthetic_noise=noise)
    diag = part.diagnostics["fit_lines"]
    assert (diag["lines"], diag["of_lines"], diag["fitted_lines"]) == (2 * 4 + 40, LINES, 2 * 4 + 24)
    assert "fit_lines" not in full.diagnostics
    got = {e.name: e for e in part.effects}
    assert set(got) == {e.name for e in full.effects} == {"stray_light", "psf"}
    for e in full.effects:
        for k, v in e.effect_params().items():
            lo, hi = got[e.name].interval[k]
            assert lo <= v <= hi, (e.name, k, v, (lo, hi))
    assert part.chi2_dof_after == pytest.approx(full.chi2_dof_after, rel=1e-2)


def test_the_models_bias_error_is_not_taken_for_an_unexplained_mean_spectrum():
    """The loop's twin takes its bias from the measured start dark lines: the mean of 8 x 48 noisy pixels,
    off by a little in every band and the same for every pixel, so the mean residual over 3840 open pixels
    does not average it away. Told how many pixels the bias came from, a clean truth is not flagged."""
    from dataclasses import replace

    ctx, clean, cov = scene()
    flags = []
    for seed in (61, 62, 63):
        measured, synthetic, noise = collection(seed)
        est = measured[:DARK].mean(axis=(0, 1))
        twin, ctx_est = synthetic + (est - ctx.bias), replace(ctx, bias=est)
        told = attribute(measured, twin, ctx_est, synthetic_noise=noise, bias_pixels=DARK * SAMPLES)
        blind = attribute(measured, twin, ctx_est, synthetic_noise=noise)
        assert not told.unexplained["flag"], told.unexplained["description"]
        flags.append(blind.unexplained["flag"])
    assert any(flags)  # without it, the bias's error reads as a residual spectrum


def test_a_missing_object_with_lit_and_shaded_faces_is_found_whole():
    """A rock-like object the twin lacks: one spectrum whose light falls from its lit to its shaded face
    (x 1.6 to x 0.4 across it). One occluding spectrum leaves the shading behind; the shaded kind takes it."""
    ctx, clean, _ = scene()
    yy, xx = np.mgrid[0:LINES, 0:SAMPLES]
    cl, cs, r = 52.0, 20.0, 5.0
    cover = np.clip(r + 0.5 - np.hypot(yy - cl, xx - cs), 0.0, 1.0)[:, :, None]
    light = (1.0 + 0.6 * np.clip((xx - cs) / r, -1, 1))[:, :, None]          # lit side toward higher samples
    obj = ctx.bias + light * (70.0 + 0.02 * (ctx.wavelength_nm - 450.0)) / ctx.gain
    truth = (1 - cover) * clean + cover * obj
    measured, synthetic, noise = collection(11, measured_clean=truth)
    result = attribute(measured, synthetic, ctx, synthetic_noise=noise)
    assert names(result) == ["missing_object"], result.diagnostics["candidates"][:5]
    (found,) = result.effects
    assert found.provenance["kind"] == "shaded"
    assert found.interval["line"][0] <= cl <= found.interval["line"][1]
    assert found.interval["sample"][0] <= cs <= found.interval["sample"][1]
    assert within_floor(result)
    assert not result.unexplained["flag"], result.unexplained["description"]
    # The object's patch, on its box, is what the twin after adds to the twin: the site model carries it so.
    (patch,) = result.objects
    added = result.model_counts_after - synthetic
    assert np.allclose(added[patch.box], patch.counts, atol=1e-3)
    outside = np.ones(added.shape[:2], bool)
    outside[patch.box] = False
    assert np.abs(added[outside]).max() < 1e-9
    assert patch.box[0].start <= cl < patch.box[0].stop and patch.box[1].start <= cs < patch.box[1].stop


def test_candidates_fitted_on_threads_find_what_one_thread_finds():
    """A round's candidates are fitted side by side on threads: the effects, their values and intervals and
    the residual left are those of the same search on one thread."""
    measured, synthetic, noise = collection(31, [("stray_light", {"counts": 6.0}),
                                                 ("material_scale", {"material": "pine_top", "factor": 1.2})])
    ctx, _, _ = scene()
    one = attribute(measured, synthetic, ctx, synthetic_noise=noise, settings=SearchSettings(workers=1))
    two = attribute(measured, synthetic, ctx, synthetic_noise=noise, settings=SearchSettings(workers=2))
    assert [e.name for e in two.effects] == [e.name for e in one.effects]
    for a, b in zip(one.effects, two.effects):
        assert b.material == a.material
        for k, v in a.numeric_params().items():
            assert b.numeric_params()[k] == pytest.approx(v, rel=1e-9, abs=1e-9), (a.name, k)
        for k, (lo, hi) in a.interval.items():
            assert b.interval[k] == pytest.approx((lo, hi), rel=1e-9, abs=1e-9), (a.name, k)
    assert two.chi2_dof_after == pytest.approx(one.chi2_dof_after, rel=1e-12)


@pytest.mark.timeout(300)
def test_candidates_fitted_on_a_dask_cluster_find_what_local_threads_find():
    """``SearchSettings.scheduler``: a round's candidates are fitted by a Dask cluster's workers (other
    processes): the same effects, values, intervals and candidate table as on the local threads, field for
    field."""
    import distributed

    measured, synthetic, noise = collection(31, [("stray_light", {"counts": 6.0}),
                                                 ("material_scale", {"material": "pine_top", "factor": 1.2})])
    ctx, _, _ = scene()
    here = attribute(measured, synthetic, ctx, synthetic_noise=noise, settings=SearchSettings(workers=2))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1", timeout=60) as cluster:
        there = attribute(measured, synthetic, ctx, synthetic_noise=noise,
                          settings=SearchSettings(workers=2, scheduler=cluster.scheduler_address))
    assert [e.to_json() for e in there.effects] == [e.to_json() for e in here.effects]
    assert there.diagnostics["candidates"] == here.diagnostics["candidates"]
    assert there.chi2_dof_after == here.chi2_dof_after and there.unexplained == here.unexplained


def test_a_float32_collection_is_attributed_as_its_float64_copy():
    """The loop holds a full panorama's counts in float32 (integers, exact in it): the search finds what it
    finds on the same cubes in float64."""
    measured, synthetic, noise = collection(32, [("stray_light", {"counts": 7.0})])
    ctx, _, _ = scene()
    wide = attribute(measured, synthetic, ctx, synthetic_noise=noise)
    narrow = attribute(measured.astype(np.float32), synthetic.astype(np.float32), ctx,
                       synthetic_noise=noise.astype(np.float32))
    assert [e.name for e in narrow.effects] == [e.name for e in wide.effects] == ["stray_light"]
    assert narrow.effects[0].effect_params()["counts"] == pytest.approx(
        wide.effects[0].effect_params()["counts"], rel=1e-5)
    assert narrow.chi2_dof_after == pytest.approx(wide.chi2_dof_after, rel=1e-5)


def test_fit_lines_keep_blocks_with_their_margins_and_dark_lines_spread_over_each_region(monkeypatch):
    """The lines a large scan is fitted on: ``k`` blocks centred in ``k`` equal parts of the open block, each
    with its margins kept but not fitted, and ``FIT_DARK_LINES`` of each dark region evenly spaced (both ends
    of each region among them), all fitted."""
    from validation.attribution import select

    closed = np.zeros(400, bool)
    closed[:50] = closed[-50:] = True
    valid = np.ones((400, 10), bool)
    monkeypatch.setattr(select, "FIT_PX", 400)
    monkeypatch.setattr(select, "FIT_BLOCK_LINES", 20)
    monkeypatch.setattr(select, "FIT_MARGIN_LINES", 5)
    monkeypatch.setattr(select, "FIT_DARK_LINES", 6)
    keep, fitted = select.fit_lines(closed, valid)
    dark = keep[closed[keep]]
    assert len(dark) == 12 and {0, 49, 350, 399} <= set(dark.tolist())
    open_kept, open_fitted = keep[~closed[keep]], keep[fitted & ~closed[keep]]
    assert len(open_fitted) == 2 * 20 and len(open_kept) == 2 * (20 + 2 * 5)
    assert fitted[closed[keep]].all()
    monkeypatch.setattr(select, "FIT_PX", 10 ** 6)
    assert select.fit_lines(closed, valid) is None  # a small scan: every line


@pytest.mark.filterwarnings("ignore:Mean of empty slice")  # the oracle's invalid pixels: NaN, as the sums give
def test_residual_sums_a_block_at_a_time_are_the_whole_scan_means():
    """The diagnostics' sums, made a few lines at a time (the full panorama's cubes), against numpy's nanmeans
    over the whole cube as the diagnostics once took them."""
    from validation.attribution.diagnostics import _residual_sums

    rng = np.random.default_rng(7)
    w, resid = rng.normal(size=(11, 6, 4)).astype(np.float32), rng.normal(size=(11, 6, 4)).astype(np.float32)
    var = rng.uniform(0.5, 2.0, 4)
    closed = np.zeros(11, bool)
    closed[:2] = closed[-2:] = True
    valid = rng.random((11, 6)) > 0.2
    s = _residual_sums(resid, w, var, closed, valid, block_lines=3)
    e = np.where(valid[:, :, None], np.asarray(w, float) ** 2, np.nan)
    ev = np.where(valid[:, :, None], np.asarray(resid, float) ** 2 / var, np.nan)
    r = np.where(valid[:, :, None], np.asarray(resid, float), np.nan)
    for k, lines in enumerate((~closed, closed)):
        assert s.chi2[k] / s.pixels[k] == pytest.approx(np.nanmean(e[lines]), rel=1e-12)
        np.testing.assert_allclose(s.band_chi2[k] / s.pixels[k], np.nanmean(ev[lines], axis=(0, 1)), rtol=1e-12)
        np.testing.assert_allclose(s.residual[k] / s.pixels[k], np.nanmean(r[lines], axis=(0, 1)), rtol=1e-10)
    np.testing.assert_allclose(s.pixel_chi2, np.nanmean(e, axis=2), rtol=1e-12)


def test_rms_a_block_at_a_time_is_the_whole_scan_rms():
    """The before/after RMS (counts, and radiance less the dark lines' mean), made 64 lines at a time, against
    the whole open-and-valid selection at once."""
    from types import SimpleNamespace

    from validation.attribution.diagnostics import _rms

    rng = np.random.default_rng(11)
    resid = rng.normal(size=(150, 5, 3)).astype(np.float32)
    closed = np.zeros(150, bool)
    closed[:10] = closed[-10:] = True
    valid, gain = rng.random((150, 5)) > 0.3, np.array([0.5, 1.0, 2.0])
    ctx = SimpleNamespace(shutter_closed=closed)
    for g in (None, gain):
        r = resid if g is None else g * (resid - resid[closed].mean(axis=(0, 1)))
        x = np.asarray(r, float)[~closed][valid[~closed]]
        got = _rms(resid, ctx, valid, g)
        assert got["rms"] == pytest.approx(np.sqrt((x * x).mean()), rel=1e-6)
        np.testing.assert_allclose(got["rms_by_band"], np.sqrt((x * x).mean(axis=0)), rtol=1e-6)
