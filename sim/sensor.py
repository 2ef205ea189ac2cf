"""The MISI line-scanner sensor model: pixel rays, optical blur, band-correlated noise, counts.

Geometry follows ``sim.pose`` (body boresight +y, scan mirror in the body y-z
plane because MISI lies on its side) and ``sim.instrument`` (sample 0 looks
highest). Effects follow the thesis: the PSF of sec. 3.2.6 (Fig. 3.21), the
noise of sec. 3.2.7 (PCA of a dark region's covariance, normals scaled by the
component standard deviations, inverse rotation), gain and bias of sec. 2.2.1.1
(radiance = gain * (counts - bias)).

Reproducibility: every random draw that belongs to a line comes from
``line_rng(seed, stream, line_index)``, so a line's rays and noise do not
depend on which chunk of lines it was rendered in.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy import ndimage

from sim.instrument import Instrument
from sim.pose import Pose, rotation_matrix

@dataclass(frozen=True)
class SensorEffects:
    """Which sensor effects a render applies (the parameters themselves live in ``Instrument``).

    ``noise_source`` ``"config"`` takes the band covariance of the board model
    (``Instrument.noise_covariance_counts2``); ``"dark"`` the one the caller
    estimated from a record's dark lines (``covariance_from_dark``).
    """

    psf: bool = True
    psf_size: int = field(default=7, metadata={"min": 1, "max": 99, "units": "px, odd kernel side"})
    noise: bool = True
    noise_source: str = field(default="config", metadata={"choices": ("config", "dark")})
    oversampling: int | None = field(default=None, metadata={
        "min": 1, "max": 16, "units": "sub-samples per pixel side (None: the instrument's)"})
    #: Stratified jitter of the sub-samples (False: each at its stratum's centre, a regular grid).
    jitter: bool = True

    def __post_init__(self):
        if self.psf_size % 2 == 0:
            raise ValueError(f"psf_size: {self.psf_size} must be odd")


#: Independent random streams of one line (the second word of the seed sequence). The emulated truth world
#: draws its sensor noise from a stream of its own: with the twin's (the demo gives both the same seed) the
#: twin would repeat the truth's noise, the residual would lose it and every fit would be weighted wrongly.
STREAM_SUBPIXEL, STREAM_NOISE, STREAM_SKY, STREAM_TRUTH_NOISE = 1, 2, 3, 4


def line_rng(seed: int, stream: int, line_index: int) -> np.random.Generator:
    """The generator of one line's draws in one stream; independent of chunking."""
    return np.random.default_rng([int(seed), int(stream), int(line_index)])


# --- geometry --------------------------------------------------------------------------------------------------


def _pose_angles(poses) -> np.ndarray:
    """``(lines, 3)`` roll, pitch, yaw [deg] of a Pose or a sequence of them."""
    poses = [poses] if isinstance(poses, Pose) else list(poses)
    return np.array([[p.roll_deg, p.pitch_deg, p.yaw_deg] for p in poses], float).reshape(-1, 3)


def pose_rotations(poses) -> np.ndarray:
    """Body-to-scene rotations ``(lines, 3, 3)`` of a Pose or a sequence of them (``sim.pose.rotation_matrix``)."""
    angles = _pose_angles(poses)
    return rotation_matrix(angles[:, 0], angles[:, 1], angles[:, 2])


def subpixel_offsets(oversampling: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """Stratified sub-sample positions ``(N*N, 2)`` in [0, 1)^2 of one pixel: (along scan, across scan).

    Sub-sample ``k = i * N + j`` lies in stratum ``i`` along the mirror scan and
    ``j`` across it (along the turntable motion): at the stratum centre without
    ``rng``, uniformly jittered inside the stratum with it.
    """
    n = int(oversampling)
    if n < 1:
        raise ValueError(f"oversampling: {n} must be at least 1")
    i, j = np.divmod(np.arange(n * n), n)
    jitter = np.full((n * n, 2), 0.5) if rng is None else rng.random((n * n, 2))
    return (np.stack([i, j], -1) + jitter) / n


def pixel_directions(instrument: Instrument, poses, oversampling: int | None = None,
                     rng: np.random.Generator | Sequence[np.random.Generator] | None = None,
                     rotations: np.ndarray | None = None) -> np.ndarray:
    """Scene-frame unit rays ``(lines, samples, N*N, 3)`` of every sub-sample of every pixel.

    Sample ``s`` of a line covers elevations (relative to the boresight)
    ``scan_angle_start_deg - [s, s + 1] * ifov_deg`` and azimuths (relative to
    the line's yaw) ``[-1/2, 1/2] * ifov_deg``; its ``N x N`` sub-samples are
    stratified in that IFOV (``subpixel_offsets``). The body-frame ray of
    azimuth offset ``a`` and elevation ``e`` is ``(sin a cos e, cos a cos e,
    sin e)``, turned into the scene by the line's pose (``sim.pose.rotation_matrix``).

    ``poses``: one ``Pose`` or a sequence (one per line). ``rng``: ``None``
    (sub-sample centres), a Generator (the same jitter for every line) or one
    Generator per line (what the renderer passes, from ``line_rng``). ``rotations``: the poses'
    ``rotation_matrix`` ``(lines, 3, 3)`` if the caller holds them (the same bits as computed here).
    """
    n = instrument.oversampling if oversampling is None else int(oversampling)
    rot = pose_rotations(poses) if rotations is None else rotations  # (lines, 3, 3)
    lines = len(rot)
    if rng is None or isinstance(rng, np.random.Generator):
        offsets = np.broadcast_to(subpixel_offsets(n, rng), (lines, n * n, 2))
    else:
        if len(rng) != lines:
            raise ValueError(f"rng: {len(rng)} generators for {lines} lines")
        offsets = np.stack([subpixel_offsets(n, g) for g in rng])
    ifov = np.radians(instrument.ifov_deg)
    s = np.arange(instrument.pixels_per_line, dtype=float)
    elev = np.radians(instrument.scan_angle_start_deg) - (s[None, :, None] + offsets[:, None, :, 0]) * ifov
    azim = (offsets[:, :, 1] - 0.5) * ifov  # (lines, N*N): the same for every sample of a line
    out = np.empty((*elev.shape, 3))
    _turned_rays(np.ascontiguousarray(rot, np.float64), np.cos(elev), np.sin(elev), np.cos(azim), np.sin(azim), out)
    return out


@njit(cache=True, nogil=True)
def _turned_rays(rot, cos_e, sin_e, cos_a, sin_a, out):
    """``out[l, s, k] = rot[l] @ (sin a cos e, cos a cos e, sin e)``, the body rays of elevation e (``cos_e``,
    ``sin_e`` ``(lines, samples, N*N)``) and azimuth a (``cos_a``, ``sin_a`` ``(lines, N*N)``) turned into the
    scene; each dot product summed as ``(x0 + x2) + x1``, the order numpy's einsum gave them here (the same
    bits, without the stacked body array: a MISI line's rays in 0.23 ms instead of 0.34, measured)."""
    for li in range(cos_e.shape[0]):
        r = rot[li]
        for s in range(cos_e.shape[1]):
            for k in range(cos_e.shape[2]):
                bx, by, bz = sin_a[li, k] * cos_e[li, s, k], cos_a[li, k] * cos_e[li, s, k], sin_e[li, s, k]
                for i in range(3):
                    out[li, s, k, i] = (r[i, 0] * bx + r[i, 2] * bz) + r[i, 1] * by


# --- optics ----------------------------------------------------------------------------------------------------


def _gauss_1d(sigma_px: float, size: int) -> np.ndarray:
    x = np.arange(size, dtype=float) - size // 2
    return np.exp(-x * x / (2.0 * sigma_px * sigma_px)) / (np.sqrt(2.0 * np.pi) * sigma_px)


def psf_kernel(sigma_x_px: float, sigma_y_px: float, size: int = 7) -> np.ndarray:
    """The thesis's PSF kernel (Eq. 3.1, Fig. 3.21): ``(size, size)``, rows y (lines), columns x (samples).

    ``exp(-(x^2 / 2 sx^2 + y^2 / 2 sy^2)) / (2 pi sx sy)`` sampled at integer
    offsets from the centre, *not* normalised (Fig. 3.21 sums to 0.99996);
    ``apply_psf`` normalises it.
    """
    if size < 1 or size % 2 == 0:
        raise ValueError(f"size: {size} must be a positive odd number")
    if sigma_x_px <= 0 or sigma_y_px <= 0:
        raise ValueError(f"sigma: ({sigma_x_px}, {sigma_y_px}) px must be positive")
    return np.outer(_gauss_1d(sigma_y_px, size), _gauss_1d(sigma_x_px, size))


def apply_psf(cube: np.ndarray, sigma_x_px: float, sigma_y_px: float, size: int = 7, dtype=None,
              overwrite_input: bool = False) -> np.ndarray:
    """Blur each band of ``cube`` ``(lines, samples, bands)`` by the normalised ``psf_kernel``.

    The kernel is separable, so it is applied as two 1-D passes (lines, then
    samples). Edges are mirrored (``scipy.ndimage`` mode ``"reflect"``,
    ``d c b a | a b c d``): no light is lost or invented at the image border,
    so a flat field stays flat and keeps its mean. A zero sigma leaves that
    axis unblurred. The passes sum in float64; the result has ``dtype`` (default: the input's floating
    dtype). A float32 cube is read as it is, each value widened as a float64 copy of it would hold it.
    ``overwrite_input``: a contiguous float64 ``cube`` may take the second pass's sums (the same bits; one cube
    of temporaries fewer, 0.7 GB of every band at the full panorama); otherwise the input is never changed.
    """
    cube = np.asarray(cube)
    if dtype is None:
        dtype = cube.dtype if np.issubdtype(cube.dtype, np.floating) else np.float64
    out = cube if cube.dtype == np.float32 else cube.astype(np.float64, copy=False)
    spare = cube if overwrite_input and cube.dtype == np.float64 and cube.flags.c_contiguous else None
    for axis, sigma in ((0, sigma_y_px), (1, sigma_x_px)):
        if sigma > 0:
            k = _gauss_1d(sigma, size)
            k = k / k.sum()
            if out.ndim == 3 and np.array_equal(k, k[::-1]):
                free = spare if spare is not None and out is not spare else np.empty(out.shape)
                out = _symmetric_pass(np.ascontiguousarray(out), k, axis, free)
            else:
                out = ndimage.correlate1d(out.astype(np.float64, copy=False), k, axis=axis, mode="reflect")
    return out.astype(dtype, copy=out is cube and spare is None)


@njit(cache=True, nogil=True, inline="always")
def _reflected(i, n):
    """Index ``i`` folded into ``[0, n)`` as scipy.ndimage's "reflect" mode extends a line (d c b a | a b c d)."""
    while i < 0 or i >= n:
        i = -i - 1 if i < 0 else 2 * n - i - 1
    return i


@njit(cache=True, nogil=True)
def _symmetric_pass(x, w, axis, out):
    """``scipy.ndimage.correlate1d(x, w, axis, mode="reflect")`` of a cube ``(lines, samples, bands)`` along axis
    0 or 1, for a symmetric odd ``w``: the same sums in the same order as scipy's symmetric-filter loop
    (centre tap, then the pairs from the outermost in), so the same bits, about 3 x faster (the bands stay
    contiguous instead of going through a line buffer). A float32 ``x`` is widened value by value, as a
    float64 copy of it would be."""
    lines, samples, bands = x.shape
    h = w.shape[0] // 2
    n = lines if axis == 0 else samples
    for i in range(lines):
        for j in range(samples):
            c = i if axis == 0 else j
            for b in range(bands):
                out[i, j, b] = np.float64(x[i, j, b]) * w[h]
            for jj in range(-h, 0):
                lo, hi, wj = _reflected(c + jj, n), _reflected(c - jj, n), w[h + jj]
                if axis == 0:
                    for b in range(bands):
                        out[i, j, b] += (np.float64(x[lo, j, b]) + np.float64(x[hi, j, b])) * wj
                else:
                    for b in range(bands):
                        out[i, j, b] += (np.float64(x[i, lo, b]) + np.float64(x[i, hi, b])) * wj
    return out


# --- noise -----------------------------------------------------------------------------------------------------


def principal_components(covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (descending, negative round-off set to 0) and eigenvectors (columns) of a band covariance."""
    c = np.asarray(covariance, float)
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise ValueError(f"covariance: shape {c.shape} is not square")
    if not np.allclose(c, c.T, rtol=1e-10, atol=1e-12 * max(np.abs(c).max(), 1e-300)):
        raise ValueError("covariance: not symmetric")
    w, v = np.linalg.eigh(c)
    return np.clip(w[::-1], 0.0, None), v[:, ::-1]


def correlated_noise(shape, covariance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean noise of ``shape`` (last axis = bands) with the band ``covariance``, as in thesis sec. 3.2.7.

    The covariance is rotated to its principal components (``principal_components``); uncorrelated normals
    are scaled by the component standard deviations and rotated back (inverse PC rotation). Units are the
    covariance's (counts^2 gives counts).

    The normals are drawn in band space and turned into the components by the same rotation (iid normals
    stay iid under it), so the whole is one product with the covariance's symmetric square root
    ``noise_root``. That root does not depend on which eigenvectors LAPACK picks where eigenvalues repeat (a
    board model's do) nor on their signs: the same seed gives the same noise on every machine (with the
    eigenvectors themselves, OpenBLAS's Haswell and SkylakeX kernels gave two different realisations).
    """
    return _rotated_noise(shape, noise_root(covariance), rng)


def noise_root(covariance: np.ndarray) -> np.ndarray:
    """The symmetric square root ``V diag(sqrt(w)) V^T`` of a band covariance (``principal_components``): unique,
    whatever eigenvectors span a repeated eigenvalue."""
    w, v = principal_components(covariance)
    return (v * np.sqrt(w)) @ v.T


def _rotated_noise(shape, root, rng: np.random.Generator, out: np.ndarray | None = None) -> np.ndarray:
    shape = tuple(shape)
    if shape[-1] != len(root):
        raise ValueError(f"shape: last axis {shape[-1]} is not the covariance's {len(root)} bands")
    return np.matmul(rng.standard_normal(shape), root, out=out)


def covariance_from_dark(dark) -> np.ndarray:
    """Band covariance ``(bands, bands)`` [counts^2] of dark (shutter-closed) counts.

    ``dark`` is a ``(lines, samples, bands)`` cube or a sequence of them (e.g.
    the dark regions at the start and the end of a scan). Each region's own
    mean is removed before pooling, so a bias that differs between the regions
    (thesis sec. 3.2.5: ~7 counts) does not inflate the noise.
    """
    regions = [np.asarray(dark)] if isinstance(dark, np.ndarray) else [np.asarray(d) for d in dark]
    bands = regions[0].shape[-1]
    scatter, dof = np.zeros((bands, bands)), 0
    for r in regions:
        x = r.reshape(-1, r.shape[-1]).astype(np.float64)
        if x.shape[1] != bands:
            raise ValueError(f"dark: regions with {bands} and {x.shape[1]} bands")
        if len(x) < 2:
            continue
        x = x - x.mean(0)
        scatter += x.T @ x
        dof += len(x) - 1
    if dof < bands:
        raise ValueError(f"dark: {dof + len(regions)} dark pixels cannot estimate a {bands}-band covariance")
    return scatter / dof


def line_noise(line_indices, samples: int, covariance: np.ndarray, seed: int) -> np.ndarray:
    """Correlated noise ``(len(line_indices), samples, bands)`` drawn line by line from ``line_rng``."""
    bands = np.shape(covariance)[0]
    root = noise_root(covariance)  # once for all lines: correlated_noise's
    lines = np.atleast_1d(line_indices)
    out = np.empty((len(lines), samples, bands))
    for k, i in enumerate(lines):  # each line's noise straight into its row (no list of them to stack)
        _rotated_noise((samples, bands), root, line_rng(seed, STREAM_NOISE, i), out=out[k])
    return out


# --- electronics -----------------------------------------------------------------------------------------------


def _per_band(values, cube_ndim: int, name: str, bands: int) -> np.ndarray:
    """A per-band ``(bands,)`` or per-line-per-band ``(lines, bands)`` table broadcastable to a cube."""
    v = np.asarray(values, float)
    if v.shape[-1:] != (bands,) or v.ndim > 2:
        raise ValueError(f"{name}: shape {v.shape} is neither ({bands},) nor (lines, {bands})")
    return v[:, None, :] if v.ndim == 2 and cube_ndim == 3 else v


def to_counts(radiance: np.ndarray, gain, bias, bit_depth: int,
              noise: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Digital counts of a radiance cube [W m-2 sr-1 um-1]: the inverse of radiance = gain * (counts - bias).

    ``counts = round(radiance / gain + bias + noise)`` (round half to even),
    then limited to the ADC range ``[0, 2**bit_depth - 1]``. ``gain`` is
    per band; ``bias`` [counts] per band or per line and band; ``noise``
    [counts] has the cube's shape. Returns ``(counts uint16, saturated bool)``:
    ``saturated`` marks every value that fell outside the ADC range and was
    held at its limit, so nothing is clipped silently.
    """
    radiance = np.asarray(radiance)
    bands = radiance.shape[-1]
    full_scale = 2 ** int(bit_depth) - 1
    if not 1 <= int(bit_depth) <= 16:
        raise ValueError(f"bit_depth: {bit_depth} does not fit uint16")
    gain = _per_band(gain, radiance.ndim, "gain", bands)
    if np.any(gain <= 0):
        raise ValueError("gain: every band's gain must be positive")
    bias = _per_band(bias, radiance.ndim, "bias", bands)
    if radiance.ndim == 3 and gain.ndim == 1 and (noise is None or np.shape(noise) == radiance.shape):
        # A cube in one pass (no seven cube-sized temporaries), the same operations in the same order.
        lines = radiance.shape[0]
        counts, saturated = np.empty(radiance.shape, np.uint16), np.empty(radiance.shape, bool)
        _counts_kernel(np.asarray(radiance, np.float64), np.ascontiguousarray(gain, np.float64),
                       np.ascontiguousarray(np.broadcast_to(bias.reshape(-1, bands), (lines, bands)), np.float64),
                       None if noise is None else np.asarray(noise, np.float64), float(full_scale), counts, saturated)
        return counts, saturated
    x = radiance / gain + bias
    if noise is not None:
        x = x + noise
    q = np.rint(x)
    saturated = ~((q >= 0) & (q <= full_scale))  # NaN radiance is out of range too
    return np.clip(np.nan_to_num(q, nan=full_scale), 0, full_scale).astype(np.uint16), saturated


@njit(cache=True, nogil=True)
def _counts_kernel(radiance, gain, bias, noise, full_scale, counts, saturated):
    """``to_counts`` of a cube ``(lines, samples, bands)``: bias ``(lines, bands)``, noise None or the cube's
    shape; round half to even, out-of-range (NaN included) flagged and held at the ADC's limits."""
    n_lines, n_samples, n_bands = radiance.shape
    for i in range(n_lines):
        for j in range(n_samples):
            for b in range(n_bands):
                x = radiance[i, j, b] / gain[b] + bias[i, b]
                if noise is not None:
                    x = x + noise[i, j, b]
                q = np.rint(x)
                inside = q >= 0.0 and q <= full_scale
                saturated[i, j, b] = not inside
                if inside:
                    counts[i, j, b] = np.uint16(q)
                elif q > full_scale or q != q:  # above the range, +inf or NaN: full scale
                    counts[i, j, b] = np.uint16(full_scale)
                else:
                    counts[i, j, b] = 0


def dark_lines(n_lines: int, samples: int, bias, bit_depth: int,
               noise: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Counts of lines taken with the shutter closed: bias plus noise, no scene (thesis sec. 2.2.1.1).

    ``bias`` [counts] per band or per line and band; ``noise`` ``(n_lines,
    samples, bands)`` [counts]. Returns ``(counts uint16, saturated bool)``.
    """
    bands = np.shape(bias)[-1]
    zero = np.zeros((n_lines, samples, bands))
    return to_counts(zero, np.ones(bands), bias, bit_depth, noise)
