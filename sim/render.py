"""The synthetic twin of a collection: chunks of lines rendered to radiance, then to raw counts.

Two stages, both pure (no files) and both bit-identical whatever the chunking:

* ``render_lines(context, line_indices)``: each line is traced and shaded on
  its own (its pose, its UTC time and so its sun, its random streams
  ``sim.sensor.line_rng(seed, stream, line)``), so a chunk is just a list of
  lines. The world (scene, tracer, material table) is built lazily once per
  worker process and cached, so a ``RenderContext`` is small to ship.
* ``counts_lines(context, radiance, lo, hi)``: the sensor's electronics over a
  block of the *assembled* radiance image: the PSF over each open-shutter run
  of lines (read with a halo of ``psf_halo_lines`` lines on either side, so
  blocks need not hold the panorama), band-correlated noise and the bias per
  line, quantisation with saturation flags; dark lines are bias plus noise.

Shading per sub-sample ray (Schott's big equation, ``sim.radiometry.radiance``):
the sun by SPA at the line's time, its visibility by a shadow ray, the sky-view
factor, the anisotropic sky weight and the background radiance from
``sky_rays`` cosine-weighted rays per hit, Ward specular lobes for sun and sky,
path transmission and radiance over the hit's range (``sim.atmosphere``).
Spectra live on ``sim.radiometry.MODEL_WAVELENGTH_NM`` and are band-integrated
with the instrument's Gaussian responses (``sim.radiometry.band_matrix``).
"""

from __future__ import annotations

import hashlib
import pickle
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from sim import atmosphere as atmos
from sim.instrument import Instrument
from sim.materials import MaterialTable, material_table
from sim.pose import Mount, Pose
from sim.radiometry import MODEL_WAVELENGTH_NM, band_matrix, mirror_direction, radiance
from sim.sensor import (STREAM_SKY, STREAM_SUBPIXEL, SensorEffects, apply_psf, dark_lines, line_noise, line_rng,
                        pixel_directions, to_counts)
from sim.site import Site
from sim.sun import solar_position_at_site, sun_direction_scene

#: The truth images ``render_lines`` returns besides ``radiance``, and their fill where nothing was hit.
TRUTH_IMAGES = {"material": (np.int16, -1), "object": (np.int16, -1), "shadow": (np.float32, 0.0),
                "sky_view": (np.float32, np.nan), "range_m": (np.float32, np.nan)}


class World(Protocol):
    """What the renderer needs of a scene: a tracer (``sim.tracer.Tracer``'s methods) and its materials."""

    tracer: Any
    materials: MaterialTable


class WorldSpec(Protocol):
    """A picklable recipe for a ``World``; ``build()`` runs once per worker process."""

    def build(self) -> World: ...


@dataclass(frozen=True)
class BuiltWorld:
    tracer: Any
    materials: MaterialTable


@dataclass(frozen=True)
class SceneWorld:
    """The modelled MicroScene: ``sim.scene.build.build_scene`` traced by ``sim.tracer.Tracer``."""

    scene: Any  #: sim.scene.config.SceneConfig
    seed: int = 0
    include_truth_only: bool = False

    def build(self) -> BuiltWorld:
        from sim.scene.build import build_scene
        from sim.tracer import Tracer

        scene = build_scene(self.scene, include_truth_only=self.include_truth_only, seed=self.seed)
        table = material_table(scene.material_names)
        # Shadow rays take one transmittance per material: its mean over the model grid.
        return BuiltWorld(Tracer(scene, table.transmittance.mean(axis=1)), table)


@dataclass(frozen=True, eq=False)
class RenderContext:
    """Everything a worker needs to render any line of one collection (picklable, small).

    Per-line arrays cover every line of the record, dark lines included:
    ``poses`` (from ``profile.prf``), ``times_utc`` (``datetime64``, from
    ``lines.csv``) and ``shutter_closed``. ``bias_counts`` is per band or per
    line and band (default: the instrument's); ``noise_covariance_counts2``
    the band covariance (default: the instrument's board model; required when
    ``effects.noise_source == "dark"``).
    """

    instrument: Instrument
    site: Site
    mount: Mount
    poses: tuple[Pose, ...]
    times_utc: np.ndarray
    shutter_closed: np.ndarray
    atmosphere: atmos.Atmosphere
    world: WorldSpec
    seed: int = 0
    effects: SensorEffects = SensorEffects()
    sky_rays: int = field(default=16, metadata={"min": 1, "max": 4096, "units": "background rays per hit"})
    bias_counts: np.ndarray | None = None
    noise_covariance_counts2: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.poses)
        times = np.asarray(self.times_utc)
        if times.dtype.kind != "M":
            raise ValueError("times_utc: need numpy datetime64 values (UTC)")
        closed = np.asarray(self.shutter_closed)
        if times.shape != (n,) or closed.shape != (n,):
            raise ValueError(f"times_utc/shutter_closed: {times.shape}/{closed.shape} for {n} poses")
        if self.effects.noise and self.effects.noise_source == "dark" and self.noise_covariance_counts2 is None:
            raise ValueError("noise_covariance_counts2: noise_source 'dark' needs a covariance from the dark lines")
        bands = self.instrument.bands
        if self.bias_counts is not None and np.shape(self.bias_counts) not in ((bands,), (n, bands)):
            raise ValueError(f"bias_counts: shape {np.shape(self.bias_counts)}, expected ({bands},) or ({n}, {bands})")

    @property
    def lines(self) -> int:
        return len(self.poses)

    @property
    def oversampling(self) -> int:
        return self.effects.oversampling or self.instrument.oversampling

    def bias(self, line_indices) -> np.ndarray:
        """Bias [counts] ``(n, bands)`` of these lines."""
        b = np.asarray(self.instrument.bias_counts if self.bias_counts is None else self.bias_counts, float)
        idx = np.asarray(line_indices, int)
        return b[idx] if b.ndim == 2 else np.broadcast_to(b, (len(idx), b.size))

    def covariance(self) -> np.ndarray:
        if self.noise_covariance_counts2 is not None:
            return np.asarray(self.noise_covariance_counts2, float)
        return self.instrument.noise_covariance_counts2()


# --- the world, once per process ---------------------------------------------------------------------------------

_CACHE: dict[str, Any] = {}


def _digest(obj) -> str:
    return hashlib.sha256(pickle.dumps(obj, protocol=5)).hexdigest()


def _cached(kind: str, key_obj, make):
    """One cached value per kind (the latest key), so a worker holds one world, not every world it saw."""
    key = _digest(key_obj)
    hit = _CACHE.get(kind)
    if hit is None or hit[0] != key:
        _CACHE[kind] = hit = (key, make())
    return hit[1]


@dataclass(frozen=True)
class _Scan:
    """What is shared by all lines of one context: the world, the band responses, the path model."""

    world: World
    bands: np.ndarray       # (B, W) band_matrix
    path: atmos.AtmosphericPath
    dayofyear: int
    zenith_deg: np.ndarray  # (lines,) apparent sun zenith at each line's time
    to_sun: np.ndarray      # (lines, 3) unit vector to the sun, scene frame


def _scan(ctx: RenderContext) -> _Scan:
    world = _cached("world", ctx.world, ctx.world.build)

    def make():
        inst = ctx.instrument
        m = band_matrix(MODEL_WAVELENGTH_NM, inst.band_center_nm, inst.band_fwhm_nm)
        # SPA for every line of the scan at once (the same call in every worker, so the same bits).
        times = np.asarray(ctx.times_utc).astype("datetime64[ns]")
        atm = ctx.atmosphere
        sp = solar_position_at_site(times, ctx.site, pressure_hpa=atm.pressure_hpa, temperature_c=atm.temperature_c)
        zen = np.asarray(sp.zenith_deg, float)
        to_sun = sun_direction_scene(zen, np.asarray(sp.azimuth_deg, float), ctx.site)
        # The path terms barely change over one scan: build them once, at the middle open-shutter line.
        open_ = np.flatnonzero(~np.asarray(ctx.shutter_closed, bool))
        mid = int(open_[len(open_) // 2]) if len(open_) else ctx.lines // 2
        day = times[mid].astype("datetime64[D]")
        doy = int((day - day.astype("datetime64[Y]")).astype(int)) + 1
        irr = atmos.solar_irradiance(atm, float(zen[mid]), doy)
        return _Scan(world, m, atmos.AtmosphericPath.build(atm, irr, to_sun[mid]), doy, zen, to_sun)

    return _cached("scan", (ctx.world, ctx.instrument, ctx.atmosphere, ctx.site, ctx.times_utc,
                            ctx.shutter_closed), make)


# --- one line ----------------------------------------------------------------------------------------------------


def _mode(ids: np.ndarray) -> np.ndarray:
    """Most frequent value along the last axis (ties: the first sub-sample's), vectorised."""
    votes = (ids[..., :, None] == ids[..., None, :]).sum(-1)
    return np.take_along_axis(ids, votes.argmax(-1)[..., None], -1)[..., 0]


def _shade(scan: _Scan, ctx: RenderContext, line: int, origin: np.ndarray, dirs: np.ndarray):
    """Spectral radiance ``(n, W)`` at the aperture along unit rays ``dirs`` ``(n, 3)``, and per-ray truth."""
    tracer, table = scan.world.tracer, scan.world.materials
    atm = ctx.atmosphere
    to_sun = scan.to_sun[line]
    irr = atmos.solar_irradiance(atm, float(scan.zenith_deg[line]), scan.dayofyear)
    n = len(dirs)
    hits = tracer.trace(np.broadcast_to(origin, (n, 3)), dirs)
    h = np.flatnonzero(hits.hit)
    L = np.zeros((n, MODEL_WAVELENGTH_NM.size))
    miss = np.flatnonzero(~hits.hit)
    L[miss] = atmos.sky_radiance(dirs[miss], to_sun, irr.E_diffuse, atm.sky_type)
    vis, F = np.zeros(n), np.full(n, np.nan)
    if len(h):
        P, Ng, Ns = hits.point[h], hits.normal[h].astype(float), hits.shading_normal[h].astype(float)
        mat = hits.material[h]
        to_viewer = -dirs[h]
        vis[h] = tracer.sun_visibility(P, Ng, to_sun)
        bg_dirs, bg = tracer.background(P, Ng, ctx.sky_rays, line_rng(ctx.seed, STREAM_SKY, line))
        k = ctx.sky_rays
        sky = ~bg.hit.reshape(len(h), k)
        F[h] = sky.mean(axis=1)
        weight = atmos.sky_view_weight(bg_dirs, sky, to_sun, atm.sky_type)
        # Background L_b: the mean reflectance of the surroundings the blocked rays hit, lit by the global
        # irradiance (one bounce, Lambertian, unshadowed).
        bg_mat = np.where(bg.hit, bg.material, -1).reshape(len(h), k)
        m = len(table.names)
        rows = np.repeat(np.arange(len(h)), k)[bg_mat.ravel() >= 0]
        counts = np.bincount(rows * m + bg_mat.ravel()[bg_mat.ravel() >= 0], minlength=len(h) * m).reshape(-1, m)
        blocked = np.maximum(counts.sum(1, keepdims=True), 1)
        L_b = (counts / blocked) @ table.reflectance * (irr.E_global_horizontal / np.pi)
        mirror = mirror_direction(Ns, to_viewer)
        L[h] = radiance(table.reflectance[mat], Ns @ to_sun, vis[h], F[h], irr.E_dir_normal, irr.E_diffuse,
                        sky_weight=weight, background=L_b,
                        path_transmission=scan.path.transmission(hits.t[h]),
                        path_radiance=scan.path.radiance(hits.t[h], dirs[h]),
                        specular_rho=table.specular_rho[mat], specular_alpha=table.specular_alpha[mat],
                        normal=Ns, to_viewer=to_viewer, to_sun=to_sun,
                        sky_mirror_radiance=atmos.sky_radiance(mirror, to_sun, irr.E_diffuse, atm.sky_type))
    return L, hits, vis, F


def _render_line(scan: _Scan, ctx: RenderContext, line: int) -> dict[str, np.ndarray]:
    inst = ctx.instrument
    samples = inst.pixels_per_line
    out = {name: np.full(samples, fill, dtype) for name, (dtype, fill) in TRUTH_IMAGES.items()}
    out["radiance"] = np.zeros((samples, inst.bands), np.float32)
    if ctx.shutter_closed[line]:
        return out
    pose = ctx.poses[line]
    k = ctx.oversampling ** 2
    dirs = pixel_directions(inst, [pose], ctx.oversampling,
                            rng=[line_rng(ctx.seed, STREAM_SUBPIXEL, line)]).reshape(-1, 3)
    origin = np.array([pose.x_m, pose.y_m, pose.z_m], float)
    L, hits, vis, F = _shade(scan, ctx, line, origin, dirs)
    out["radiance"] = (L @ scan.bands.T).reshape(samples, k, inst.bands).mean(axis=1).astype(np.float32)
    hit = hits.hit.reshape(samples, k)
    n_hit = hit.sum(1)
    some = n_hit > 0
    out["material"] = np.where(some, _mode(np.where(hits.hit, hits.material, -1).reshape(samples, k)), -1)
    out["object"] = np.where(some, _mode(np.where(hits.hit, hits.object, -1).reshape(samples, k)), -1)
    div = np.maximum(n_hit, 1)
    out["shadow"] = np.where(hit, 1.0 - vis.reshape(samples, k), 0.0).sum(1) / div
    out["sky_view"] = np.where(some, np.where(hit, F.reshape(samples, k), 0.0).sum(1) / div, np.nan)
    out["range_m"] = np.where(some, np.where(hit, hits.t.reshape(samples, k), 0.0).sum(1) / div, np.nan)
    return {name: a if name == "radiance" else a.astype(TRUTH_IMAGES[name][0]) for name, a in out.items()}


def render_lines(context: RenderContext, line_indices) -> dict[str, np.ndarray]:
    """Radiance ``(n, samples, bands)`` float32 [W m-2 sr-1 um-1] and truth images ``(n, samples)`` of these lines.

    Truth images (``TRUTH_IMAGES``): ``material`` and ``object`` (the index
    most sub-samples hit; -1 sky or dark), ``shadow`` (mean fraction of the
    sun blocked over the hit sub-samples), ``sky_view`` (mean F) and
    ``range_m`` (mean range; NaN where nothing was hit). Shutter-closed lines
    see no scene: zero radiance and the fill values. Each line depends only on
    the context and its own index, so any chunking gives the same bits.
    """
    idx = [int(i) for i in np.atleast_1d(line_indices)]
    bad = [i for i in idx if not 0 <= i < context.lines]
    if bad:
        raise ValueError(f"line_indices: line {bad[0]} outside the record's {context.lines} lines")
    scan = _scan(context) if not np.all(np.asarray(context.shutter_closed)[idx]) else None
    rows = [_render_line(scan, context, i) for i in idx]
    keys = ["radiance", *TRUTH_IMAGES]
    if not rows:
        inst = context.instrument
        return {"radiance": np.zeros((0, inst.pixels_per_line, inst.bands), np.float32),
                **{k: np.zeros((0, inst.pixels_per_line), TRUTH_IMAGES[k][0]) for k in TRUTH_IMAGES}}
    return {k: np.stack([r[k] for r in rows]) for k in keys}


# --- counts ------------------------------------------------------------------------------------------------------


def psf_halo_lines(context: RenderContext) -> int:
    """Lines of radiance a block needs on each side for the PSF to see what it sees in the whole image."""
    return context.effects.psf_size // 2 if context.effects.psf else 0


def _open_runs(closed: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of each run of open-shutter lines."""
    edges = np.diff(np.concatenate([[0], (~closed).astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def counts_lines(context: RenderContext, radiance, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    """Raw counts ``(hi - lo, samples, bands)`` uint16 of lines ``[lo, hi)`` and their saturation mask.

    ``radiance`` is the assembled scan radiance ``(lines, samples, bands)``,
    or anything sliced by lines like it (an ENVI memmap): only lines
    ``[lo - halo, hi + halo)`` are read. The PSF blurs each run of
    open-shutter lines on its own (the shutter edge is an image edge,
    mirrored as ``apply_psf`` does); dark lines get bias plus noise.
    """
    inst, fx = context.instrument, context.effects
    if not 0 <= lo <= hi <= context.lines:
        raise ValueError(f"lines [{lo}, {hi}) outside the record's {context.lines} lines")
    closed = np.asarray(context.shutter_closed, bool)
    block = np.zeros((hi - lo, inst.pixels_per_line, inst.bands), np.float64)
    halo = psf_halo_lines(context)
    for s0, s1 in _open_runs(closed):
        a0, a1 = max(lo, s0), min(hi, s1)
        if a0 >= a1:
            continue
        if halo:
            b0, b1 = max(a0 - halo, s0), min(a1 + halo, s1)
            blurred = apply_psf(np.asarray(radiance[b0:b1], np.float64), inst.psf_sigma_x_px, inst.psf_sigma_y_px,
                                fx.psf_size)
            block[a0 - lo : a1 - lo] = blurred[a0 - b0 : a1 - b0]
        else:
            block[a0 - lo : a1 - lo] = radiance[a0:a1]
    lines = np.arange(lo, hi)
    noise = line_noise(lines, inst.pixels_per_line, context.covariance(), context.seed) if fx.noise else None
    bias = context.bias(lines)
    counts, saturated = to_counts(block, inst.gain, bias, inst.bit_depth, noise)
    dark = closed[lo:hi]
    if dark.any():
        counts[dark], saturated[dark] = dark_lines(int(dark.sum()), inst.pixels_per_line, bias[dark], inst.bit_depth,
                                                   None if noise is None else noise[dark])
    return counts, saturated


def render_scan(context: RenderContext, chunk_lines: int = 64) -> dict[str, np.ndarray]:
    """The whole collection in one process, chunk by chunk: ``render_lines`` outputs plus ``counts`` and
    ``saturated``. The reference the distributed render must equal bit for bit."""
    parts = [render_lines(context, range(lo, min(lo + chunk_lines, context.lines)))
             for lo in range(0, context.lines, chunk_lines)]
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    blocks = [counts_lines(context, out["radiance"], lo, min(lo + chunk_lines, context.lines))
              for lo in range(0, context.lines, chunk_lines)]
    out["counts"] = np.concatenate([b[0] for b in blocks])
    out["saturated"] = np.concatenate([b[1] for b in blocks])
    return out
