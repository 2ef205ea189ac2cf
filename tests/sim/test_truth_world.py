"""The emulated truth world: the clean truth agrees with the model, and each injected effect leaves its
signature where it should (open lines only for stray light, the near field for defocus, a shift along the
lines for pose lag, a drift between the dark regions)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from controller.collection.collection_config import CollectionConfig
from controller.config import config_path, load, load_data
from controller.collection.truth import DEFAULT_EMULATED_TIME
from sim import atmosphere as atmos
from sim.instrument import Instrument
from sim.pose import mount_pose
from sim.render import RenderContext, SceneWorld, render_lines
from sim.scene.config import SceneConfig
from sim.sensor import SensorEffects, apply_psf
from sim.site import Site
from sim.truth_profile import TruthProfile
from sim.truth_world import TruthSpec, TruthWorld

A0 = 40.0  # turntable angle of the first line [deg]: the shed and the panels


def profile(*effects) -> TruthProfile:
    return load_data({"name": "t", "effects": [dict(e) for e in effects]}, TruthProfile)


@pytest.fixture(scope="module")
def setup():
    coll = load(config_path("collection", "hourly.toml"), CollectionConfig)
    site = load(config_path("site", "microscene.toml"), Site)
    base = load(config_path("sensors", "misi.toml"), Instrument)
    inst = base.scaled(pixels_per_line=24, lines_per_scan=32, sweep_deg=6.0, scan_angle_start_deg=-26.0, dark_lines=4)
    spec = TruthSpec(instrument=inst, site=site, mount=coll.mount.mount(site),
                     scene=load(config_path("scenes", "microscene.toml"), SceneConfig), profile=profile(),
                     atmosphere=atmos.Atmosphere(pressure_hpa=1000.0, temperature_c=20.0, relative_humidity_pct=50.0),
                     time_utc=np.datetime64(DEFAULT_EMULATED_TIME.replace(tzinfo=None), "us"),
                     angle_range_deg=(A0, A0 + 6.0), seed=5)
    return spec, TruthWorld(spec)


def angles(inst, n):
    return A0 + (np.arange(n) + 0.5) * inst.ifov_deg


def test_clean_truth_agrees_with_the_model(setup):
    """Model (3x3 stratified sub-samples, the render's PSF) against the truth (8x8 regular, PSF over true
    neighbours) on the same lines: they differ by sub-pixel sampling only."""
    spec, world = setup
    inst = spec.instrument
    a = angles(inst, inst.lines_per_scan)
    poses = tuple(mount_pose(float(x), spec.mount) for x in a)
    ctx = RenderContext(instrument=inst, site=spec.site, mount=spec.mount, poses=poses,
                        times_utc=np.full(len(a), spec.time_utc), shutter_closed=np.zeros(len(a), bool),
                        atmosphere=spec.atmosphere, world=SceneWorld(spec.scene), seed=1,
                        effects=SensorEffects(noise=False))
    model = apply_psf(render_lines(ctx, range(len(a)))["radiance"].astype(float), inst.psf_sigma_x_px,
                      inst.psf_sigma_y_px, 7)
    truth = np.stack([world.radiance_line(x) for x in a])
    inner = (slice(3, -3), slice(3, -3))
    m, t = model[inner], truth[inner]
    rel = np.abs(m - t).mean(axis=(0, 1)) / t.mean(axis=(0, 1))
    assert t.mean() > 1.0                      # a lit scene, not a dark one
    assert np.median(rel) < 0.03, rel           # per-band mean absolute difference under 3 %
    assert abs(m.mean() / t.mean() - 1) < 0.01  # no overall bias


def test_stray_light_only_while_the_shutter_is_open(setup):
    spec, clean = setup
    sl = TruthWorld(replace(spec, profile=profile({"name": "stray_light", "params": {"counts": 7.0}})),
                    panorama=clean.fine_panorama)
    for i, x in ((10, A0 + 2.0), (20, A0 + 3.0)):
        d_open = sl.line(i, x, True).astype(float) - clean.line(i, x, True)
        d_dark = sl.line(i, x, False).astype(float) - clean.line(i, x, False)
        assert abs(d_open.mean() - 7.0) < 0.05 and np.abs(d_open - 7.0).max() <= 1.0
        assert np.all(d_dark == 0)


def test_pose_lag_images_the_angle_reached_later(setup):
    spec, clean = setup
    lag = TruthWorld(replace(spec, profile=profile({"name": "pose_lag", "params": {"dt_s": 0.1}})),
                     panorama=clean.fine_panorama)
    shift = 0.1 * spec.instrument.angular_velocity_deg_s
    np.testing.assert_allclose(lag.radiance_line(A0 + 2.0), clean.radiance_line(A0 + 2.0 + shift), rtol=1e-12)
    assert not np.allclose(lag.radiance_line(A0 + 2.0), clean.radiance_line(A0 + 2.0), rtol=1e-3)


def test_dark_drift_between_the_dark_regions(setup):
    spec, clean = setup
    inst = spec.instrument
    dd = TruthWorld(replace(spec, profile=profile({"name": "dark_drift", "params": {"start": 0.0, "end": 12.0}})),
                    panorama=clean.fine_panorama)
    c0, c1 = dd.dark_centres
    assert (c0, c1) == ((inst.dark_lines_start - 1) / 2, inst.dark_lines_start + inst.lines_per_scan
                        + (inst.dark_lines_end - 1) / 2)
    for i, want in ((int(c0), 12.0 * (int(c0) - c0) / (c1 - c0)),
                    (int(round(c1)), 12.0 * (round(c1) - c0) / (c1 - c0))):
        d = dd.line(i, A0, False).astype(float) - clean.line(i, A0, False)
        assert abs(d.mean() - want) < 0.1


def test_defocus_blurs_the_near_field_only(setup):
    spec, clean = setup
    df = TruthWorld(replace(spec, profile=profile({"name": "defocus", "params": {"sigma_px": 2.0, "onset": 0.5}})),
                    panorama=clean.fine_panorama)
    x = A0 + 3.0
    a, b = clean.radiance_line(x), df.radiance_line(x)
    s = spec.instrument.pixels_per_line
    # far field: untouched (but for the longer truncation of the same Gaussian taps, < 1e-4)
    np.testing.assert_allclose(b[: s // 2 - 4], a[: s // 2 - 4], rtol=1e-4)

    def roughness(img):
        return np.abs(np.diff(img, axis=0)).mean()

    assert roughness(b[-6:]) < 0.8 * roughness(a[-6:])                       # near field: smoother


def test_specular_is_refused_with_its_reason(setup):
    spec, _ = setup
    with pytest.raises(ValueError, match="does not inject 'specular'"):
        replace(spec, profile=profile({"name": "specular", "params": {"amplitude": 5.0}}))


def test_band_shift_moves_the_band_centres_of_the_truth(setup):
    """The truth's bands, integrated from the fine spectrum with centres d nm longer than declared, are what
    ``sim.effects``' band_shift operator predicts from the declared bands; a first-order step is not."""
    from scipy import optimize

    from sim.effects import Context, apply

    spec, clean = setup
    d = 2.0
    shifted = TruthWorld(replace(spec, profile=profile({"name": "band_shift", "params": {"d_lambda_nm": d}})))
    a = np.stack([clean.radiance_line(A0 + 0.5 * k) for k in range(8)])
    b = np.stack([shifted.radiance_line(A0 + 0.5 * k) for k in range(8)])
    wl = np.asarray(spec.instrument.band_center_nm)
    ctx = Context(shutter_closed=np.zeros(len(a), bool), bias=np.zeros(len(wl)), gain=np.ones(len(wl)),
                  wavelength_nm=wl, line_rate_hz=spec.instrument.line_rate_hz)
    inner = (Ellipsis, slice(1, -1))  # the end bands are extrapolated

    def fitted(model):
        """The shift whose prediction is closest to the truth's change (least squares)."""
        return optimize.minimize_scalar(lambda x: np.sum((b - a - model(x))[inner] ** 2), bounds=(-10, 10),
                                        method="bounded", options={"xatol": 1e-4}).x

    spline = fitted(lambda x: apply("band_shift", {"d_lambda_nm": x}, a, ctx, domain="radiance") - a)
    first_order = fitted(lambda x: x * np.gradient(a, wl, axis=-1))
    assert spline == pytest.approx(d, rel=0.02)
    assert abs(first_order - d) > 0.1 * d   # what a first-order operator would have reported
    miss = np.linalg.norm((b - apply("band_shift", {"d_lambda_nm": d}, a, ctx, domain="radiance"))[inner])
    assert miss < 0.2 * np.linalg.norm((b - a)[inner])  # sub-band structure (the O2 line) is what it misses


def test_the_sun_follows_the_exposure_time(setup):
    """A line exposed t seconds after the world's time is lit by the sun of that moment, as the model renders a
    line at its own time: a world frozen at its time was darker than every twin, whose scan starts 5-20 s later
    (the sun ~0.05 deg higher: 0.36 counts on the quick view's open lines, taken from the stray light)."""
    spec, world = setup
    inst = spec.instrument
    a = angles(inst, inst.lines_per_scan)
    poses = tuple(mount_pose(float(x), spec.mount) for x in a)
    dt = 20.0

    def model(after_s):
        # At the truth's own sampling, the same draws at both times: their difference is the sun's (the model's
        # 3 x 3 rays a pixel flip whole ninths of a pixel at a moving shadow edge: +25 % here).
        times = np.full(len(a), spec.time_utc) + np.timedelta64(int(after_s * 1e6), "us")
        ctx = RenderContext(instrument=inst, site=spec.site, mount=spec.mount, poses=poses, times_utc=times,
                            shutter_closed=np.zeros(len(a), bool), atmosphere=spec.atmosphere,
                            world=SceneWorld(spec.scene), seed=1, sky_rays=spec.sky_rays,
                            effects=SensorEffects(noise=False, oversampling=spec.subsamples, jitter=False))
        return apply_psf(render_lines(ctx, range(len(a)))["radiance"].astype(float), inst.psf_sigma_x_px,
                         inst.psf_sigma_y_px, 7)

    inner = (slice(3, -3), slice(3, -3))
    m0, m1 = model(0.0)[inner], model(dt)[inner]
    t0 = np.stack([world.radiance_line(x) for x in a])[inner]
    t1 = np.stack([world.radiance_line(x, t_s=dt) for x in a])[inner]
    change_model, change_truth = (m1 - m0).mean(), (t1 - t0).mean()
    assert change_model / m0.mean() > 2e-4                    # the sun rises at 10:00 EDT: a visible change
    assert abs(change_truth / change_model - 1) < 0.05, (change_truth, change_model)
    # per band too, and the frozen world (t_s = 0) keeps its old lines bit for bit
    per_band = (t1 - t0).mean(axis=(0, 1)) / (m1 - m0).mean(axis=(0, 1))
    assert np.all(np.abs(per_band - 1) < 0.1), per_band
    np.testing.assert_array_equal(world.line(3, A0 + 1.0, True), world.line(3, A0 + 1.0, True, t_s=0.0))


def test_each_part_of_the_panorama_is_lit_when_the_table_reaches_it(setup):
    """The table passes the sweep's first angle at the world's time and one IFOV a line after it, so each fine
    line is lit by the sun of its own exposure: a line exposed on that schedule takes nothing of the sun's rate
    (lit at one time, the full view's tree shadows, 5 pixels on over a scan, were drawn twice at half strength)."""
    spec, world = setup
    inst = spec.instrument
    start = spec.angle_range_deg[0]
    np.testing.assert_allclose(spec.exposure_offset_s(start + np.arange(4) * inst.ifov_deg),
                               np.arange(4) / inst.line_rate_hz)
    x = start + 2.0
    on_time = world.radiance_line(x, t_s=float(spec.exposure_offset_s(x)))
    still = TruthWorld(spec, panorama=(world.a0, world.panorama, np.zeros_like(world.sun_rate)))
    np.testing.assert_allclose(on_time, still.radiance_line(x, t_s=123.0), rtol=1e-6, atol=1e-6)
    assert not np.allclose(world.radiance_line(x, t_s=20.0), on_time, rtol=1e-4)


def test_the_emulator_images_each_line_at_its_world_time(setup):
    """The spectrometer emulator's truth source hands the world each exposure's time on the emulated clock
    (the shared state's offset, the controller's), in seconds after the world's own time."""
    from drivers.emulators.state import SharedState
    from drivers.emulators.truth_source import TruthSource

    spec, world = setup
    seen = []

    class Spy:
        def __init__(self, spec):
            self.spec = spec

        def line(self, index, angle, shutter_open, t_s=0.0):
            seen.append(t_s)

    src = TruthSource(Spy(spec))
    t_world = float((spec.time_utc - np.datetime64(0, "us")) / np.timedelta64(1, "s"))
    src.line(0, A0, t_world + 12.5, True)
    assert seen == [pytest.approx(12.5, abs=1e-6)]
    state = SharedState.create()
    try:
        import time

        assert state.clock_offset_s == 0.0                  # the host's clock until told otherwise
        state.clock_offset_s = t_world - time.time()         # the world's clock starts now at the world's time
        m = time.monotonic()
        assert state.world_time(m + 10.0) - state.world_time(m) == pytest.approx(10.0, abs=1e-3)
        assert abs(state.world_time(m) - t_world) < 60.0     # (not a timing assertion: the clock it runs on)
    finally:
        state.close()
