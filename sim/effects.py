"""The effect library: what a truth can hold that the model was not told, as bounded forward operators.

Every effect has one name shared by the truth profiles (``configs/truth``), the
emulated truth world that injects it and the closed loop that looks for it
(``validation.attribution``), an :class:`EffectSpec` with its parameters'
neutral values (applying them changes nothing), physical bounds and units, and
a deterministic forward operator reached through :func:`apply`.

Where an operator acts (``EffectSpec.stage``):

* ``"counts"``: on raw counts, knowing the shutter and the bias: ``stray_light``
  (open lines only), ``dark_drift``, ``gain``, ``noise``. Only ``domain="counts"``.
* ``"radiance"``: on the scene signal, linearly: ``psf``, ``defocus``,
  ``band_shift``, ``pose_lag``, ``material_scale``, ``specular``. In the counts
  domain the signal is ``counts - bias`` (the bias is added back); in the
  radiance domain it is the cube itself. Only open-shutter lines carry a scene,
  so these act on the open block (first to last open line) and leave the dark
  lines alone; blur and shift reflect at that block's ends, not into the dark.
  Parameters with radiance units are converted with ``ctx.gain`` in counts.
* ``"scene"``: a change of the scene or its geometry that needs a re-render:
  ``sun_azimuth`` (applied through a linearisation, a derivative cube made from
  re-renders by :func:`linearise`) and ``missing_object`` (its operator is a
  stand-in, a grey disk occluding the scene, for a truth world that cannot add
  the object itself; the loop localises such objects rather than fitting them).

Spectral shapes of the counts-stage effects are smooth in wavelength: a level
and Legendre coefficients ``_p1``/``_p2`` over the band range (stray light and
electronics drift are broadband; a band-to-band pattern is not one of them and
is left for the loop to report as unexplained).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
from scipy import special
from scipy.interpolate import CubicSpline
from numba import njit
from scipy.ndimage import correlate1d

from sim.dark_lines import dark_regions
from sim.sensor import correlated_noise

STAGES = ("scene", "radiance", "counts")
DOMAINS = ("counts", "radiance")


@dataclass(frozen=True)
class EffectSpec:
    """An effect's parameters: neutral values, physical bounds ``(lo, hi)`` and units; where it acts."""

    name: str
    params: dict
    bounds: dict
    stage: str
    units: dict = field(default_factory=dict)
    description: str = ""
    #: Does the operator change the noise a cube already carries (anything but a pure addition)?
    reshapes_noise: bool = True
    #: Non-numeric parameters (e.g. which material) that select rather than tune.
    selectors: tuple = ()
    #: Does the operator's output depend affinely on the parameters (so a fit is one linear solve)?
    linear: bool = False


@dataclass
class Context:
    """What the operators need besides the cube. Arrays span every line, dark ones included."""

    shutter_closed: np.ndarray                 #: (lines,) bool
    bias: np.ndarray                           #: (bands,) or (lines, bands) [counts], declared
    gain: np.ndarray                           #: (bands,) [W m-2 sr-1 um-1 per count], declared
    wavelength_nm: np.ndarray                  #: (bands,) band centres [nm]
    line_rate_hz: float = 20.0                 #: [Hz]
    material: np.ndarray | None = None         #: (lines, samples) int material index, < 0 none
    material_names: tuple = ()                 #: name of each material index
    #: (lines, samples) share of each pixel's sub-samples on ``material``, and the next material and its share
    #: (``sim.render`` truth images): a material's effect reaches the pixels it covers in part. None: all or none.
    material_fraction: np.ndarray | None = None
    material2: np.ndarray | None = None
    material2_fraction: np.ndarray | None = None
    #: (sigma_x, sigma_y, kernel side) [px] of the optical PSF the model's counts already went through
    #: (``sim.sensor.apply_psf``'s arguments): a change made in the scene (a material's brightness) spreads as
    #: the model's own light did. None: no PSF.
    psf_px: tuple[float, float, int] | None = None
    #: (lines, samples, bands) [W m-2 sr-1 um-1] the model's radiance before its PSF (``sim/radiance``): a
    #: material's change is its own sub-samples' light, scaled, then blurred, not its neighbours'.
    scene_radiance: np.ndarray | None = None
    lobe: np.ndarray | None = None             #: (lines, samples) specular lobe geometry factor [0..1]
    lobe_spectrum: np.ndarray | None = None    #: (bands,) relative spectrum of the lobe, default flat
    noise_covariance: np.ndarray | None = None  #: (bands, bands) [counts^2], declared band covariance
    range_m: np.ndarray | None = None          #: (lines, samples) [m], for diagnostics
    #: effect name -> derivative cube d(cube)/d(parameter), for scene effects applied by linearisation
    linearisation: dict = field(default_factory=dict)
    #: (min, max) band centre [nm] the spectral shapes' Legendre variable spans; default this context's bands.
    #: A context narrowed to some bands (:meth:`select_bands`) keeps its parent's, so parameters mean the same.
    wavelength_span_nm: tuple | None = None
    #: (lines,) the scan's line numbers, for a context that holds some of its lines only (:meth:`take_lines`):
    #: the line variable of ``dark_drift``. None: 0, 1, 2, ...
    line_index: np.ndarray | None = None
    #: What an operator derives from this context alone (a material's blurred light), made once per context.
    _derived: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __getstate__(self):
        # Sent to another process (a Dask worker) without its derived cubes: the worker makes its own.
        return {**self.__dict__, "_derived": {}}

    def forget_derived(self) -> None:
        """Drop the derived cubes: a material's blurred light is 0.7 GB of every band at the full panorama."""
        with _DERIVED_LOCK:
            self._derived = {}

    def __post_init__(self):
        self.shutter_closed = np.asarray(self.shutter_closed, bool)
        self.gain = np.asarray(self.gain, float)
        self.bias = np.asarray(self.bias, float)
        self.wavelength_nm = np.asarray(self.wavelength_nm, float)
        bands = len(self.wavelength_nm)
        if self.gain.shape != (bands,):
            raise ValueError(f"gain: shape {self.gain.shape} is not ({bands},)")
        if self.bias.shape[-1:] != (bands,) or self.bias.ndim > 2:
            raise ValueError(f"bias: shape {self.bias.shape} is neither ({bands},) nor (lines, {bands})")

    @property
    def open_lines(self) -> slice:
        """The open block: first to last open-shutter line."""
        idx = np.flatnonzero(~self.shutter_closed)
        if len(idx) == 0:
            raise ValueError("shutter_closed: no open-shutter lines")
        return slice(int(idx[0]), int(idx[-1]) + 1)

    def bias_cube(self, lines: int) -> np.ndarray:
        """Bias broadcastable to a ``(lines, samples, bands)`` cube."""
        if self.bias.ndim == 2:
            if self.bias.shape[0] != lines:
                raise ValueError(f"bias: {self.bias.shape[0]} lines for a cube of {lines}")
            return self.bias[:, None, :]
        return self.bias[None, None, :]

    @property
    def span_nm(self) -> tuple[float, float]:
        if self.wavelength_span_nm is not None:
            return tuple(map(float, self.wavelength_span_nm))
        return float(self.wavelength_nm.min()), float(self.wavelength_nm.max())

    def select_bands(self, bands) -> "Context":
        """This context on a subset of the bands (indices or a boolean mask), spectral parameters unchanged."""
        idx = np.flatnonzero(bands) if np.asarray(bands).dtype == bool else np.asarray(bands, int)
        cov = None if self.noise_covariance is None else np.asarray(self.noise_covariance)[np.ix_(idx, idx)]
        return replace(self, bias=self.bias[..., idx], gain=self.gain[idx], wavelength_nm=self.wavelength_nm[idx],
                       lobe_spectrum=None if self.lobe_spectrum is None else np.asarray(self.lobe_spectrum)[idx],
                       noise_covariance=cov, wavelength_span_nm=self.span_nm,
                       scene_radiance=None if self.scene_radiance is None else self.scene_radiance[..., idx],
                       linearisation={k: v[..., idx] for k, v in self.linearisation.items()})

    @property
    def lines(self) -> np.ndarray:
        """The scan's line number of each line of this context."""
        return np.arange(len(self.shutter_closed)) if self.line_index is None else np.asarray(self.line_index)

    def take_lines(self, idx) -> "Context":
        """This context on some of the scan's lines (increasing indices), each keeping its line number."""
        idx = np.asarray(idx, int)

        def cut(a):
            return None if a is None else np.asarray(a)[idx]

        return replace(self, shutter_closed=self.shutter_closed[idx], material=cut(self.material),
                       material_fraction=cut(self.material_fraction), material2=cut(self.material2),
                       material2_fraction=cut(self.material2_fraction), scene_radiance=cut(self.scene_radiance),
                       bias=self.bias[idx] if self.bias.ndim == 2 else self.bias, lobe=cut(self.lobe),
                       range_m=cut(self.range_m), linearisation={k: v[idx] for k, v in self.linearisation.items()},
                       line_index=self.lines[idx])

    def material_name(self, index: int) -> str:
        """The name of material ``index``; its number where the context names fewer materials."""
        i = int(index)
        return self.material_names[i] if 0 <= i < len(self.material_names) else str(i)

    def material_index(self, material) -> int:
        if isinstance(material, str):
            if material not in self.material_names:
                raise ValueError(f"material: {material!r} is not one of {list(self.material_names)}")
            return self.material_names.index(material)
        return int(material)


def _spectral(keys: str, lo: float, hi: float, slope: float) -> tuple[dict, dict]:
    params, bounds = {}, {}
    for k in keys.split():
        params.update({k: 0.0, f"{k}_p1": 0.0, f"{k}_p2": 0.0})
        bounds.update({k: (lo, hi), f"{k}_p1": (-slope, slope), f"{k}_p2": (-slope, slope)})
    return params, bounds


_sl_p, _sl_b = _spectral("counts", 0.0, 500.0, 200.0)
_dd_p, _dd_b = _spectral("start end", -200.0, 200.0, 100.0)
_g_p, _g_b = _spectral("error", -0.5, 1.0, 0.5)

EFFECTS: dict[str, EffectSpec] = {s.name: s for s in (
    EffectSpec("stray_light", _sl_p, _sl_b, "counts", {"counts": "counts"},
               "additive counts while the shutter is open (level and Legendre shape over the bands)",
               reshapes_noise=False, linear=True),
    EffectSpec("dark_drift", _dd_p, _dd_b, "counts", {"start": "counts", "end": "counts"},
               "bias offset at the centre of the start and the end dark region, linear in line between",
               reshapes_noise=False, linear=True),
    EffectSpec("gain", _g_p, _g_b, "counts", {"error": "fraction"},
               "per-band gain error: signal above bias times (1 + error)", linear=True),
    EffectSpec("psf", {"sigma_px": 0.0}, {"sigma_px": (0.0, 3.0)}, "radiance", {"sigma_px": "px"},
               "optics wider than declared: extra isotropic Gaussian blur"),
    EffectSpec("defocus", {"sigma_px": 0.0, "onset": 0.5}, {"sigma_px": (0.0, 4.0), "onset": (0.0, 0.9)},
               "radiance", {"sigma_px": "px at the last sample", "onset": "fraction of the line"},
               "blur growing toward the near field: sigma(s) = sigma_px * max(0, s/(S-1) - onset) / (1 - onset)"),
    EffectSpec("band_shift", {"d_lambda_nm": 0.0}, {"d_lambda_nm": (-10.0, 10.0)}, "radiance",
               {"d_lambda_nm": "nm"}, "band centres off by d_lambda: the bands read L(lambda + d), by cubic spline"),
    EffectSpec("noise", {"scale": 1.0}, {"scale": (1.0, 4.0)}, "counts", {"scale": "x declared sigma"},
               "band covariance scale^2 times the declared one (adds the difference; needs rng)"),
    EffectSpec("pose_lag", {"dt_s": 0.0}, {"dt_s": (-1.0, 1.0)}, "radiance", {"dt_s": "s"},
               "logged angle lags the true one by dt: line i shows the model's line i + dt * line_rate"),
    EffectSpec("sun_azimuth", {"d_phi_deg": 0.0}, {"d_phi_deg": (-30.0, 30.0)}, "scene", {"d_phi_deg": "deg"},
               "scene north off by d_phi: needs re-renders (applied through ctx.linearisation)",
               reshapes_noise=False, linear=True),
    EffectSpec("missing_object", {"line_frac": 0.5, "sample_frac": 0.5, "radius_px": 0.0, "radiance": 0.0},
               {"line_frac": (0.0, 1.0), "sample_frac": (0.0, 1.0), "radius_px": (0.0, 200.0),
                "radiance": (0.0, 1000.0)}, "scene",
               {"line_frac": "fraction of the open lines", "sample_frac": "fraction of the samples",
                "radius_px": "px", "radiance": "W m-2 sr-1 um-1"},
               "an object absent from the model: stand-in grey disk occluding the scene"),
    EffectSpec("material_scale", {"material": "", "factor": 1.0}, {"factor": (0.25, 4.0)}, "radiance",
               {"factor": "x library curve"}, "one material brighter or darker than its library curve",
               selectors=("material",), linear=True),
    EffectSpec("specular", {"amplitude": 0.0}, {"amplitude": (0.0, 1000.0)}, "radiance",
               {"amplitude": "W m-2 sr-1 um-1 per unit lobe"},
               "a specular lobe the model lacks: amplitude * lobe image * lobe spectrum",
               reshapes_noise=False, linear=True),
)}

#: The order in which several effects are applied: the scene, then the optics, then the electronics.
ORDER = ("sun_azimuth", "missing_object", "material_scale", "specular", "band_shift", "psf", "defocus",
         "pose_lag", "gain", "stray_light", "dark_drift", "noise")


def check_params(name: str, params: Mapping) -> dict:
    """The effect's full parameter set: ``params`` over the neutral values, keys and bounds checked."""
    if name not in EFFECTS:
        raise ValueError(f"effect: {name!r} is not one of {', '.join(EFFECTS)}")
    spec = EFFECTS[name]
    unknown = sorted(set(params) - set(spec.params))
    if unknown:
        raise ValueError(f"params: {name} has no parameter {unknown[0]!r} (known: {', '.join(spec.params)})")
    full = {**spec.params, **params}
    for k, (lo, hi) in spec.bounds.items():
        v = full[k]
        if not np.isfinite(v) or not lo <= v <= hi:
            raise ValueError(f"params: {name}.{k} = {v!r} is outside [{lo}, {hi}] {spec.units.get(k, '')}".rstrip())
    return full


def spectral_values(params: Mapping, key: str, wavelength_nm, span_nm: tuple | None = None) -> np.ndarray:
    """Per-band values ``(bands,)`` of a smooth spectral parameter: level + p1 P1(x) + p2 P2(x), x in [-1, 1].

    ``x`` maps ``span_nm`` (default: the bands' own min and max) onto [-1, 1].
    """
    w = np.asarray(wavelength_nm, float)
    w0, w1 = (w.min(), w.max()) if span_nm is None else span_nm
    span = w1 - w0
    x = (2.0 * (w - w0) / span - 1.0) if span > 0 else np.zeros_like(w)
    return params[key] + params.get(f"{key}_p1", 0.0) * x + params.get(f"{key}_p2", 0.0) * 0.5 * (3 * x * x - 1)


# --- operators -------------------------------------------------------------------------------------------------


def heat_kernel(sigma_px: float) -> np.ndarray:
    """Lindeberg's discrete Gaussian ``exp(-t) I_n(t)``, ``t = sigma^2``: variance exactly ``sigma^2``.

    Unlike a sampled Gaussian it is smooth in ``t`` down to ``t = 0`` (a delta),
    so a fitted width near zero has a gradient.
    """
    t = float(sigma_px) ** 2
    half = int(np.ceil(4.0 * np.sqrt(t))) + 1
    k = special.ive(np.abs(np.arange(-half, half + 1)), t)
    return k / k.sum()


def blur(signal: np.ndarray, sigma_px: float) -> np.ndarray:
    """Isotropic discrete-Gaussian blur over lines and samples, edges reflected."""
    if sigma_px <= 0:
        return signal
    k = heat_kernel(sigma_px)
    return correlate1d(correlate1d(signal, k, axis=0, mode="reflect"), k, axis=1, mode="reflect")


def _psf(x, p, ctx, sl):
    return blur(x, p["sigma_px"])


def _defocus(x, p, ctx, sl):
    """Each sample blurred by its own discrete Gaussian (variance ``t(s)``): along the lines at its own width,
    then along the line with each output sample's width, as a lens's blur circle grows over the field.

    The width was once blended between 6 levels of variance (0, s0^2 / 5, ...): right in variance, not in
    shape (half a delta and half a 0.7 px Gaussian near the onset), and the fit took the onset 0.02-0.08
    early to match a world blurred by true Gaussians (0.58 on the quick view, 0.525 on the full one, 0.6
    injected)."""
    s0, onset = p["sigma_px"], p["onset"]
    samples = x.shape[1]
    if s0 <= 0:
        return x
    frac = np.arange(samples) / max(samples - 1, 1)
    t = (s0 * np.clip((frac - onset) / (1.0 - onset), 0.0, None)) ** 2  # variance per sample
    if not (t > 0).any():
        return x
    # Only the blurred columns and a margin as wide as the widest kernel are worked on.
    half = int(np.ceil(4.0 * s0)) + 1
    first = int(np.flatnonzero(t > 0)[0])
    c0 = max(0, first - half)
    n = np.arange(-half, half + 1)[:, None]
    taps = special.ive(np.abs(n), t[None, c0:])          # Lindeberg's kernel per column (t = 0: a delta)
    taps = np.ascontiguousarray(taps / taps.sum(axis=0, keepdims=True))
    sub = np.ascontiguousarray(x[:, c0:], np.float64)
    along = np.zeros_like(sub)
    _gather_lines(sub, taps, half, along)
    sub.fill(0.0)
    _gather_samples(along, taps, half, sub)
    x[:, c0:] = sub  # x is the caller's own signal (``_apply_to``)
    return x


@njit(cache=True, nogil=True)
def _reflect_index(i, n):
    """scipy.ndimage's ``mode="reflect"`` (d c b a | a b c d) for one index, a kernel narrower than ``n``."""
    if i < 0:
        return -i - 1
    if i >= n:
        return 2 * n - i - 1
    return i


@njit(cache=True, nogil=True)
def _gather_lines(x, taps, half, out):
    """``out[l, c] += sum_j taps[j, c] x[l + j - half, c]`` (lines reflected at the edges)."""
    lines, cols, bands = x.shape
    for li in range(lines):
        for j in range(2 * half + 1):
            src = _reflect_index(li + j - half, lines)
            for c in range(cols):
                w = taps[j, c]
                if w != 0.0:
                    for b in range(bands):
                        out[li, c, b] += w * x[src, c, b]


@njit(cache=True, nogil=True)
def _gather_samples(x, taps, half, out):
    """``out[l, c] += sum_j taps[j, c] x[l, c + j - half]``: each output sample with its own kernel."""
    lines, cols, bands = x.shape
    for li in range(lines):
        for c in range(cols):
            for j in range(2 * half + 1):
                w = taps[j, c]
                if w != 0.0:
                    src = _reflect_index(c + j - half, cols)
                    for b in range(bands):
                        out[li, c, b] += w * x[li, src, b]


@lru_cache(maxsize=32)
def _shift_matrix(wavelength_nm: tuple, d_nm: float) -> np.ndarray:
    """``(bands, bands)`` matrix of the not-a-knot cubic spline through band values read at ``centre + d``.

    A first-order step (``L + d dL/dlambda``) misses the curvature of the spectrum (the red edge, the 760 nm
    oxygen band): fitted to the truth world's bands re-integrated 2 nm off, it finds 2.3 nm, the spline 2.0.
    The spline is not affine in ``d`` (the fit iterates). Bands past either end are extrapolated.
    """
    w = np.asarray(wavelength_nm)
    return CubicSpline(w, np.eye(len(w)), axis=0)(w + d_nm)


def _band_shift(x, p, ctx, sl, to_rad, from_rad):
    d = float(p["d_lambda_nm"])
    if d == 0 or len(ctx.wavelength_nm) < 4:
        return x
    rad = to_rad(x)
    return from_rad(rad @ _shift_matrix(tuple(ctx.wavelength_nm.tolist()), d).T.astype(rad.dtype, copy=False))


@lru_cache(maxsize=32)
def _lag_matrix(n: int, d: float) -> np.ndarray:
    """``(n, n)`` matrix of the not-a-knot cubic spline through ``n`` line values read at ``i + d``.

    The spline is linear in the data, so its action on a cube is this matrix
    applied along the lines: one product instead of a spline per call.
    """
    return CubicSpline(np.arange(n), np.eye(n), axis=0)(np.clip(np.arange(n) + d, 0, n - 1))


def _pose_lag(x, p, ctx, sl):
    d = p["dt_s"] * ctx.line_rate_hz
    if d == 0 or x.shape[0] < 2:
        return x
    n = x.shape[0]
    return (_lag_matrix(n, float(d)) @ x.reshape(n, -1)).reshape(x.shape)


def material_weight(ctx: Context, material) -> np.ndarray:
    """``(lines, samples)`` share of each pixel's sub-samples on ``material`` (``material_fraction``,
    ``material2``); without fractions, 1 where it is the pixel's material."""
    if ctx.material is None:
        raise ValueError("material_scale: the context has no material image")
    i = ctx.material_index(material)
    if ctx.material_fraction is None:
        return (ctx.material == i).astype(float)
    w = np.where(ctx.material == i, ctx.material_fraction, 0.0)
    if ctx.material2 is not None and ctx.material2_fraction is not None:
        w = w + np.where(ctx.material2 == i, ctx.material2_fraction, 0.0)
    return w


#: Lines a whole-scan step takes at a time: its temporaries are that many lines (24 MB of float64 at the full
#: panorama's 800 samples x 70 bands), not a cube of the scan (0.7 GB).
BLOCK_LINES = 64


def line_blocks(lines: int, block_lines: int = BLOCK_LINES) -> list[slice]:
    """Slices that cover ``range(lines)``, ``block_lines`` lines each."""
    return [slice(lo, min(lo + block_lines, lines)) for lo in range(0, lines, block_lines)]


#: Materials' blurred light kept per context: one for each thread that fits a material's change beside another.
MATERIAL_LIGHTS_KEPT = 2
_DERIVED_LOCK = threading.Lock()


def _material_scale(x, p, ctx, sl, to_rad, from_rad):
    """With the model's pre-PSF radiance: ``x + (f - 1) PSF(w L)``, the material's own light scaled and blurred
    as the model's was (exact but for the path radiance in front of it, which does not scale). Without it:
    each pixel's signal scaled by its share ``w`` of the material (its neighbours' light too, once blurred)."""
    if ctx.scene_radiance is None:
        w = material_weight(ctx, p["material"])[sl]
        return x * (1.0 + (p["factor"] - 1.0) * w)[:, :, None]
    key = ("material_light", ctx.material_index(p["material"]), sl.start, sl.stop)
    with _DERIVED_LOCK:
        own = ctx._derived.get(key)
    if own is None:  # the fit asks for it at every trial factor: blurred once
        own = np.array(ctx.scene_radiance[sl], float, order="C")  # a record's cube is band-interleaved on disk
        own *= material_weight(ctx, p["material"])[sl][:, :, None]
        if ctx.psf_px is not None:
            from sim.sensor import apply_psf

            own = apply_psf(own, *ctx.psf_px, overwrite_input=True)
        with _DERIVED_LOCK:  # a cube each: the latest few only
            kept = list(ctx._derived.items())[-(MATERIAL_LIGHTS_KEPT - 1):] if MATERIAL_LIGHTS_KEPT > 1 else []
            ctx._derived = {**dict(kept), key: own}
    for b in line_blocks(len(x)):  # x is the caller's own signal (``_apply_to``); no cube of temporaries
        x[b] += from_rad((p["factor"] - 1.0) * own[b])
    return x


def _specular(x, p, ctx, sl, to_rad, from_rad):
    if ctx.lobe is None:
        raise ValueError("specular: the context has no lobe image")
    spec = np.ones(x.shape[2]) if ctx.lobe_spectrum is None else np.asarray(ctx.lobe_spectrum, float)
    return x + from_rad(p["amplitude"] * ctx.lobe[sl][:, :, None] * spec)


def _missing_object(x, p, ctx, sl, to_rad, from_rad):
    if p["radius_px"] <= 0:
        return x
    lines, samples = x.shape[:2]
    cl, cs = p["line_frac"] * (lines - 1), p["sample_frac"] * (samples - 1)
    dist = np.hypot(np.arange(lines)[:, None] - cl, np.arange(samples)[None, :] - cs)
    cover = np.clip(p["radius_px"] + 0.5 - dist, 0.0, 1.0)[:, :, None]  # pixel coverage of the disk's edge
    obj = from_rad(np.full(x.shape[2], p["radiance"]))
    return (1 - cover) * x + cover * obj


def _sun_azimuth(x, p, ctx, sl):
    d = ctx.linearisation.get("sun_azimuth")
    if d is None:
        raise ValueError("sun_azimuth: needs a re-render; put linearise('sun_azimuth', ...) in ctx.linearisation")
    return x + p["d_phi_deg"] * d[sl]


_SIGNAL_OPS = {"psf": _psf, "defocus": _defocus, "pose_lag": _pose_lag, "sun_azimuth": _sun_azimuth}
_RADIANCE_OPS = {"band_shift": _band_shift, "specular": _specular, "missing_object": _missing_object,
                 "material_scale": _material_scale}


def _open_lines(ctx: Context) -> np.ndarray:
    return ~ctx.shutter_closed


def _dark_centres(ctx: Context) -> tuple[float, float]:
    """Line numbers of the centres of the start and the end dark region."""
    closed, lines = ctx.shutter_closed, ctx.lines
    start, end = (lines[r] for r in dark_regions(closed))
    if not (~closed).any() or len(start) == 0 or len(end) == 0:
        raise ValueError("dark_drift: needs dark lines at both the start and the end of the scan")
    return float(start.mean()), float(end.mean())


def apply(name: str, params: Mapping, cube: np.ndarray, ctx: Context, *, domain: str = "counts",
          rng: np.random.Generator | None = None) -> np.ndarray:
    """The cube ``(lines, samples, bands)`` with effect ``name`` at ``params`` applied (a new float64 array).

    ``domain``: ``"counts"`` (raw counts with the bias) or ``"radiance"``.
    Deterministic in ``params``; only ``noise`` draws, from ``rng``.
    """
    return _apply_to(name, params, np.array(cube, np.float64), ctx, domain, rng)


def _apply_to(name: str, params: Mapping, out: np.ndarray, ctx: Context, domain: str, rng) -> np.ndarray:
    """:func:`apply` on ``out`` (float64, owned by the caller), changed in place and returned: a chain of
    effects (:func:`apply_all`) copies its cube once, not once an effect."""
    p = check_params(name, params)
    if domain not in DOMAINS:
        raise ValueError(f"domain: {domain!r} is not one of {DOMAINS}")
    spec = EFFECTS[name]
    if out.ndim != 3 or out.shape[0] != len(ctx.shutter_closed) or out.shape[2] != len(ctx.wavelength_nm):
        raise ValueError(f"cube: shape {out.shape} does not match {len(ctx.shutter_closed)} lines and "
                         f"{len(ctx.wavelength_nm)} bands of the context")
    if spec.stage == "counts" and domain != "counts":
        raise ValueError(f"{name}: acts on raw counts; apply it with domain='counts'")
    if name == "stray_light":
        light, open_ = spectral_values(p, "counts", ctx.wavelength_nm, ctx.span_nm), _open_lines(ctx)
        for b in line_blocks(len(out)):  # a block at a time: a masked += copies what it selects
            block = out[b]
            block[open_[b]] += light
        return out
    if name == "dark_drift":
        c0, c1 = _dark_centres(ctx)
        t = (ctx.lines - c0) / (c1 - c0)
        a, b = (spectral_values(p, k, ctx.wavelength_nm, ctx.span_nm) for k in ("start", "end"))
        out += (a + t[:, None] * (b - a))[:, None, :]
        return out
    bias = (np.broadcast_to(ctx.bias_cube(out.shape[0]), (out.shape[0], 1, out.shape[2]))
            if domain == "counts" else np.zeros((out.shape[0], 1, 1)))
    if name == "gain":
        out -= bias
        out *= 1.0 + spectral_values(p, "error", ctx.wavelength_nm, ctx.span_nm)
        out += bias
        return out
    if name == "noise":
        if p["scale"] == 1.0:
            return out
        if rng is None or ctx.noise_covariance is None:
            raise ValueError("noise: needs rng and ctx.noise_covariance")
        out += correlated_noise(out.shape, (p["scale"] ** 2 - 1.0) * ctx.noise_covariance, rng)
        return out
    sl = ctx.open_lines
    bias_open = bias[sl]
    # The open lines' signal, in place (a view of ``out``): an operator may write to it and return it. At the
    # full panorama each float64 cube of every band is 0.7 GB.
    signal = out[sl]
    signal -= bias_open
    if name in _SIGNAL_OPS:
        new = _SIGNAL_OPS[name](signal, p, ctx, sl)
    else:
        if domain == "counts":
            def to_rad(c):
                return c * ctx.gain

            def from_rad(r):
                return r / ctx.gain
        else:
            def to_rad(r):
                return r
            from_rad = to_rad
        new = _RADIANCE_OPS[name](signal, p, ctx, sl, to_rad, from_rad)
    np.add(new, bias_open, out=out[sl])
    return out


def apply_all(effects, cube: np.ndarray, ctx: Context, *, domain: str = "counts",
              rng: np.random.Generator | None = None) -> np.ndarray:
    """``effects``: ``(name, params)`` pairs, applied in :data:`ORDER` (scene, optics, electronics)."""
    effects = list(effects)
    for name, _ in effects:
        if name not in EFFECTS:
            raise ValueError(f"effect: {name!r} is not one of {', '.join(EFFECTS)}")
    out = np.array(cube, np.float64)  # a copy even with no effects: callers may write to it
    for name, params in sorted(effects, key=lambda e: ORDER.index(e[0])):
        out = _apply_to(name, params, out, ctx, domain, rng)
    return out


def linearise(name: str, rerender: Callable[[str, dict], np.ndarray], step: float) -> np.ndarray:
    """Central-difference derivative cube of a re-rendered effect: ``(R(+step) - R(-step)) / (2 step)``.

    ``rerender(name, params)`` renders the model's cube with the effect at
    ``params``, with the same noise realisation each time, so the difference is
    the effect alone. The result goes in ``Context.linearisation[name]``.
    """
    spec = EFFECTS[name]
    (key,) = [k for k in spec.bounds]
    plus = np.asarray(rerender(name, {key: step}), np.float64)
    minus = np.asarray(rerender(name, {key: -step}), np.float64)
    return (plus - minus) / (2.0 * step)
