"""The MISI sensor model against the thesis (Fig. 3.21, sec. 3.2.7), SPy and SciPy, and geometry by hand."""

import numpy as np
import pytest
import spectral
from scipy import ndimage

from controller.config import config_path, load
from sim.instrument import Instrument
from sim.pose import Mount, Pose, look_direction, mount_pose, rotation_matrix
from sim.sensor import (apply_psf, correlated_noise, covariance_from_dark, dark_lines, line_noise,
                        pixel_directions, principal_components, psf_kernel, subpixel_offsets, to_counts)

# Thesis Fig. 3.21: the MISI PSF kernel (sigma_x 0.871707 px, sigma_y 0.864910 px), as printed.
FIG_3_21 = np.array([
    [0.000001, 0.000037, 0.000267, 0.000515, 0.000267, 0.000037, 0.000001],
    [0.000039, 0.001048, 0.007544, 0.014567, 0.007544, 0.001048, 0.000039],
    [0.000290, 0.007783, 0.056032, 0.108194, 0.056032, 0.007783, 0.000290],
    [0.000566, 0.015185, 0.109323, 0.211095, 0.109323, 0.015185, 0.000566],
    [0.000290, 0.007783, 0.056032, 0.108194, 0.056032, 0.007783, 0.000290],
    [0.000039, 0.001048, 0.007544, 0.014567, 0.007544, 0.001048, 0.000039],
    [0.000001, 0.000037, 0.000267, 0.000515, 0.000267, 0.000037, 0.000001]])


@pytest.fixture(scope="module")
def misi() -> Instrument:
    return load(config_path("sensors", "misi.toml"), Instrument)


# --- PSF ---

def test_psf_kernel_is_fig_3_21():
    k = psf_kernel(0.871707, 0.864910, 7)
    assert k.shape == (7, 7)
    assert np.abs(k - FIG_3_21).max() <= 1e-6
    assert k[3, 3] == pytest.approx(0.211095, abs=5e-7)
    assert k.sum() == pytest.approx(0.99996, abs=5e-6)


def test_psf_kernel_rejects_bad_sizes():
    with pytest.raises(ValueError, match="odd"):
        psf_kernel(1.0, 1.0, 6)
    with pytest.raises(ValueError, match="positive"):
        psf_kernel(0.0, 1.0, 7)


def test_flat_field_through_psf_keeps_its_mean():
    flat = np.full((20, 30, 4), 37.25, np.float32)
    out = apply_psf(flat, 0.871707, 0.864910)
    assert out.dtype == np.float32
    assert out.mean() == pytest.approx(37.25, rel=1e-6)
    np.testing.assert_allclose(out, 37.25, rtol=1e-6)


def test_apply_psf_equals_scipy_2d_convolution_with_the_normalised_kernel():
    rng = np.random.default_rng(0)
    cube = rng.random((25, 33, 3))
    k = psf_kernel(1.3, 0.7, 7)
    want = np.stack([ndimage.convolve(cube[..., b], k / k.sum(), mode="reflect") for b in range(3)], -1)
    np.testing.assert_allclose(apply_psf(cube, 1.3, 0.7, 7), want, rtol=1e-12, atol=1e-14)


def test_apply_psf_is_scipys_two_1d_passes_bit_for_bit():
    # The numba passes against scipy.ndimage.correlate1d (mode "reflect"), the reference they replace: a
    # panorama-like block and one shorter than the kernel, where the reflection folds more than once.
    rng = np.random.default_rng(1)
    for shape, size in (((40, 120, 5), 7), ((3, 2, 4), 7), ((12, 9, 2), 5)):
        cube = rng.random(shape) * 50
        want = cube
        for axis, sigma in ((0, 0.864910), (1, 0.871707)):
            k = np.exp(-((np.arange(size) - size // 2) ** 2) / (2 * sigma**2)) / (np.sqrt(2 * np.pi) * sigma)
            want = ndimage.correlate1d(want, k / k.sum(), axis=axis, mode="reflect")
        assert apply_psf(cube, 0.871707, 0.864910, size).tobytes() == want.tobytes(), shape


def test_psf_sigma_x_blurs_along_samples_and_zero_sigma_leaves_an_axis_alone():
    cube = np.zeros((9, 9, 1))
    cube[4, 4, 0] = 1.0
    out = apply_psf(cube, 1.5, 0.0)[..., 0]
    assert np.count_nonzero(out[:, 4] != 0) == 1      # lines (y) untouched
    assert np.count_nonzero(out[4, :] != 0) == 7      # samples (x) blurred over the 7-wide kernel
    assert out.sum() == pytest.approx(1.0)


# --- noise ---

def test_correlated_noise_reproduces_the_configured_covariance(misi):
    cov = misi.noise_covariance_counts2()
    noise = correlated_noise((200, 250, misi.bands), cov, np.random.default_rng(1))
    x = noise.reshape(-1, misi.bands)
    n = len(x)
    est = np.cov(x, rowvar=False)
    # The sampling standard error of a Gaussian covariance element is sqrt((c_ii c_jj + c_ij^2) / n).
    se = np.sqrt((np.outer(np.diag(cov), np.diag(cov)) + cov ** 2) / n)
    assert np.all(np.abs(est - cov) < 5 * se)
    assert np.abs(x.mean(0)).max() < 5 * np.sqrt(np.diag(cov) / n).max()


def test_correlated_noise_has_the_configured_principal_components_by_spy(misi):
    cov = misi.noise_covariance_counts2()
    noise = correlated_noise((200, 250, misi.bands), cov, np.random.default_rng(2))
    pc = spectral.principal_components(noise)          # SPy: eigenvalues descending, eigenvectors in columns
    w, v = principal_components(cov)
    n = noise.shape[0] * noise.shape[1]
    # The four board components stand well apart from the rest (110.9, 53.0, 43.2, 37.6, then 5.6 counts^2).
    np.testing.assert_allclose(pc.eigenvalues[:4], w[:4], rtol=5 * np.sqrt(2 / n))
    for k in range(4):
        assert abs(pc.eigenvectors[:, k] @ v[:, k]) > 0.99
    # The remaining variance is spread as configured.
    assert pc.eigenvalues[4:].sum() == pytest.approx(w[4:].sum(), rel=0.01)


def test_covariance_from_dark_matches_spy_and_pools_regions_with_their_own_means(misi):
    cov = misi.noise_covariance_counts2()
    rng = np.random.default_rng(3)
    start = 180.0 + correlated_noise((50, 60, misi.bands), cov, rng)
    end = 187.0 + correlated_noise((50, 60, misi.bands), cov, rng)
    np.testing.assert_allclose(covariance_from_dark(start), spectral.calc_stats(start).cov, rtol=1e-10)
    pooled = covariance_from_dark([start, end])
    # A 7-count bias step between the regions must not leak into the noise covariance.
    se = np.sqrt((np.outer(np.diag(cov), np.diag(cov)) + cov ** 2) / (2 * 50 * 60))
    assert np.all(np.abs(pooled - cov) < 5 * se)
    assert not np.all(np.abs(covariance_from_dark(np.concatenate([start, end])) - cov) < 5 * se)


def test_thesis_noise_pipeline_from_a_dark_region_of_counts(misi):
    """Dark counts -> covariance -> PCA noise reproduces the dark statistics (with quantisation's 1/12)."""
    cov = misi.noise_covariance_counts2()
    dark, saturated = dark_lines(80, 100, misi.bias_counts, misi.bit_depth,
                                 correlated_noise((80, 100, misi.bands), cov, np.random.default_rng(4)))
    assert dark.dtype == np.uint16 and not saturated.any()
    np.testing.assert_allclose(dark.mean(axis=(0, 1)), misi.bias_counts, atol=0.1)
    est = covariance_from_dark(dark)
    n = 80 * 100
    expect = cov + np.eye(misi.bands) / 12.0          # Sheppard: rounding adds a uniform 1/12 count^2
    se = np.sqrt((np.outer(np.diag(expect), np.diag(expect)) + expect ** 2) / n)
    assert np.all(np.abs(est - expect) < 5 * se)
    synth = correlated_noise((80, 100, misi.bands), est, np.random.default_rng(5)).reshape(-1, misi.bands)
    assert np.all(np.abs(np.cov(synth, rowvar=False) - est) < 5 * se)


def test_line_noise_depends_only_on_the_line_index(misi):
    cov = misi.noise_covariance_counts2()
    whole = line_noise(np.arange(10), 16, cov, seed=7)
    parts = np.concatenate([line_noise([0, 1, 2], 16, cov, 7), line_noise(np.arange(3, 10), 16, cov, 7)])
    assert np.array_equal(whole, parts)
    assert not np.array_equal(whole, line_noise(np.arange(10), 16, cov, seed=8))


def test_covariance_must_be_square_and_symmetric():
    with pytest.raises(ValueError, match="symmetric"):
        correlated_noise((4, 2), np.array([[1.0, 0.5], [0.0, 1.0]]), np.random.default_rng())
    with pytest.raises(ValueError, match="bands"):
        correlated_noise((4, 3), np.eye(2), np.random.default_rng())


# --- counts ---

def test_to_counts_quantises_and_reports_saturation(misi):
    gain, bias = np.asarray(misi.gain), np.asarray(misi.bias_counts)
    radiance = np.zeros((3, 2, misi.bands))
    radiance[0] = 100.0 * gain                      # 100 counts above bias
    radiance[1, 0, 5] = 1e6                         # far above full scale
    radiance[2, 1, 9] = -1e4                        # below zero counts
    counts, saturated = to_counts(radiance, gain, bias, misi.bit_depth)
    assert counts.dtype == np.uint16
    np.testing.assert_array_equal(counts[0], np.rint(100 + bias)[None, :].repeat(2, 0))
    assert counts[1, 0, 5] == 4095 and counts[2, 1, 9] == 0
    assert saturated.sum() == 2 and saturated[1, 0, 5] and saturated[2, 1, 9]


def test_to_counts_takes_a_bias_per_line():
    counts, _ = to_counts(np.zeros((2, 3, 2)), [1.0, 1.0], [[10, 20], [30, 40]], 12)
    np.testing.assert_array_equal(counts[:, 0, :], [[10, 20], [30, 40]])


def test_a_cube_is_quantised_as_the_array_formula_writes_it_bit_for_bit():
    # The cube kernel against to_counts' array path (taken for 2-D input), every line on its own: halves that
    # round to even, values beyond either end of the ADC, NaN and both infinities.
    rng = np.random.default_rng(7)
    radiance = rng.uniform(-200.0, 5000.0, (4, 50, 6)).astype(np.float32)
    radiance[0, :4, 0] = [np.nan, np.inf, -np.inf, 1e30]
    radiance[1, :3, 1] = [2.5, 3.5, -0.5]
    gain, bias = np.array([1.0, 1.0, 0.7, 1.3, 2.0, 0.9]), rng.uniform(90, 110, (4, 6))
    noise = rng.normal(0, 3, radiance.shape)
    for nz in (None, noise):
        counts, saturated = to_counts(radiance, gain, bias, 12, nz)
        for i in range(4):
            c, s = to_counts(radiance[i], gain, bias[i], 12, None if nz is None else nz[i])
            assert counts[i].tobytes() == c.tobytes() and saturated[i].tobytes() == s.tobytes()
    assert counts[0, 0, 0] == 4095 and counts[0, 1, 0] == 4095 and counts[0, 2, 0] == 0 and saturated[0, :4, 0].all()


# --- geometry ---

def _small(misi, pitch=0.0):
    inst = misi.scaled(pixels_per_line=48, lines_per_scan=40, sweep_deg=40 * misi.ifov_deg,
                       scan_angle_start_deg=-3.0, dark_lines=2)
    mount = Mount(position_m=(-21.55, -21.55, 16.46), turntable_zero_azimuth_deg=80.0, pitch_deg=pitch)
    poses = [mount_pose(line * inst.ifov_deg, mount) for line in range(inst.lines_per_scan)]
    return inst, mount, poses


def test_pixel_directions_shape_units_and_scan_order(misi):
    inst, _, poses = _small(misi)
    d = pixel_directions(inst, poses, oversampling=3)
    assert d.shape == (40, 48, 9, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, rtol=1e-12)
    elev = np.degrees(np.arcsin(d[..., 2])).mean(-1)
    assert np.all(np.diff(elev, axis=1) < 0)                            # sample 0 looks highest
    np.testing.assert_allclose(elev[:, 0], -3.0 - 0.5 * inst.ifov_deg, atol=1e-9)
    az = np.degrees(np.arctan2(d[..., 0], d[..., 1])).mean(-1) % 360
    np.testing.assert_allclose(az[:, 0], 80.0 + np.arange(40) * inst.ifov_deg, atol=1e-9)


def test_pixel_directions_turn_the_body_rays_as_rotation_matrix_times_vector(misi):
    """The compiled turn against numpy's einsum of ``sim.pose.rotation_matrix`` and the documented body rays
    (sin a cos e, cos a cos e, sin e), rolled and pitched poses, jittered sub-samples."""
    inst, _, poses = _small(misi, 12.0)
    poses = [Pose(p.x_m, p.y_m, p.z_m, roll_deg=7.0 * k, pitch_deg=p.pitch_deg, yaw_deg=p.yaw_deg)
             for k, p in enumerate(poses[:6])]
    rngs = [np.random.default_rng([3, k]) for k in range(len(poses))]
    d = pixel_directions(inst, poses, oversampling=3, rng=rngs)
    off = np.stack([subpixel_offsets(3, np.random.default_rng([3, k])) for k in range(len(poses))])
    ifov = np.radians(inst.ifov_deg)
    elev = np.radians(inst.scan_angle_start_deg) - (np.arange(48.0)[None, :, None] + off[:, None, :, 0]) * ifov
    azim = (off[:, None, :, 1] - 0.5) * ifov
    body = np.stack([np.sin(azim) * np.cos(elev), np.cos(azim) * np.cos(elev), np.sin(elev)], -1)
    rot = np.stack([rotation_matrix(p.roll_deg, p.pitch_deg, p.yaw_deg) for p in poses])
    np.testing.assert_allclose(d, np.einsum("lij,lskj->lski", rot, body), rtol=0, atol=1e-15)


def test_subsamples_are_stratified_inside_the_ifov():
    rng = np.random.default_rng(0)
    off = subpixel_offsets(4, rng)
    cell = np.floor(off * 4).astype(int)
    assert len({tuple(c) for c in cell}) == 16                          # one sub-sample per stratum
    np.testing.assert_allclose(subpixel_offsets(2), [[0.25, 0.25], [0.25, 0.75], [0.75, 0.25], [0.75, 0.75]])


@pytest.mark.parametrize("pitch", [0.0, 12.0])
def test_a_target_at_a_known_azimuth_and_elevation_falls_in_the_predicted_pixel(misi, pitch):
    inst, mount, poses = _small(misi, pitch)
    line, sample = 17, 23
    ifov = inst.ifov_deg
    # Predicted by hand: line l looks at azimuth zero + l*ifov (+- ifov/2); sample s spans elevations
    # pitch + start - [s, s+1]*ifov. Put a small sphere at the centre of pixel (17, 23), 30 m away.
    az = mount.turntable_zero_azimuth_deg + line * ifov
    el = pitch + inst.scan_angle_start_deg - (sample + 0.5) * ifov
    origin = np.asarray(mount.position_m)
    centre = origin + 30.0 * look_direction(az, el)
    radius = 30.0 * np.radians(0.3 * ifov)
    rngs = [np.random.default_rng([0, k]) for k in range(len(poses))]
    d = pixel_directions(inst, poses, oversampling=8, rng=rngs)
    # Ray-sphere test: the distance of the centre from each ray.
    oc = centre - origin
    t = d @ oc
    miss2 = oc @ oc - t * t
    hits = (miss2 <= radius ** 2) & (t > 0)
    per_pixel = hits.sum(-1)
    assert per_pixel[line, sample] > 0
    assert per_pixel.sum() == per_pixel[line, sample]                    # nowhere else
    # The sphere covers pi * 0.3^2 of the IFOV; stratified sampling of 64 sub-samples finds about that share.
    assert per_pixel[line, sample] / 64 == pytest.approx(np.pi * 0.09, abs=0.06)


def test_pixel_directions_accepts_one_pose(misi):
    inst, _, poses = _small(misi)
    one = pixel_directions(inst, poses[5], oversampling=2)
    assert one.shape == (1, 48, 4, 3)
    np.testing.assert_allclose(one[0], pixel_directions(inst, poses, oversampling=2)[5])
    rolled = pixel_directions(inst, Pose(0, 0, 0, roll_deg=90.0, yaw_deg=0.0), oversampling=1)
    # Rolled 90 deg about the boresight, the mirror scans horizontally: elevations stay ~0.
    assert np.abs(rolled[..., 2]).max() < 1e-12


def test_psf_over_its_own_input_gives_the_same_bits():
    """``overwrite_input`` (the loop's full-band material light) reuses the input for the second pass: the
    same sums, the same bits as the blur that leaves its input alone."""
    cube = np.random.default_rng(3).random((12, 9, 4))
    kept = apply_psf(cube, 1.1, 0.8)
    again = cube.copy()
    out = apply_psf(again, 1.1, 0.8, overwrite_input=True)
    np.testing.assert_array_equal(out, kept)
    assert out is again  # written over, not copied
