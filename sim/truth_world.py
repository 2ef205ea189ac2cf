"""The emulated truth world: what the emulated spectrometer sees, richer than the model.

In an emulated collection the "measured" data must hold effects nobody
declared to the model, as MISI's real data held stray light, defocus and a
bias drift that the thesis found only by comparing (sec. 3.2.5, 4.1). A
:class:`TruthWorld` images the MicroScene with the truth profile's effects
(``sim.truth_profile``, names shared with ``sim.effects``) at a fidelity above
the model's:

- the scene is traced at ``subsamples`` x ``subsamples`` rays per pixel on a
  regular grid (the model: 3 x 3 stratified), with 16 background rays per hit;
- the panorama is pre-rendered at 1/``subsamples`` of the line spacing in
  turntable angle, and each line is made when it is exposed by integrating
  that fine panorama over the pixel's IFOV centred on the turntable's TRUE
  angle at that instant (piecewise-constant cells: exact for the fine grid),
  so a line is imaged where the table really was, not where the log says;
- the sun follows each exposure's time: each part of the panorama is
  rendered for the time the table reaches it on the scan's schedule (from
  ``time_utc`` at the sweep's first angle), and again ``sun_step_s`` later
  with the same rays (so their difference is the sun's motion, not sampling
  noise); a line exposed some seconds off its schedule adds that share of
  the change over ``sun_step_s``. A frozen sun made every clean record
  darker than its twin, whose lines are lit at their own times: the scan
  starts 5-20 s after the world's time, the sun then ~0.03-0.06 deg higher,
  0.02 counts a second on the quick view's open lines (0.36 counts at 16 s,
  what the closed loop took from the 7 counts of stray light);
- the optics are applied per line to a stack of neighbouring lines made the
  same way: the instrument's Gaussian PSF (sampled at integer offsets and
  normalised, thesis Fig. 3.21) combined with any ``psf``/``defocus`` effect
  (variances add; the defocus width grows toward the last samples);
- the electronics: gain error, bias with ``dark_drift``, band-correlated noise
  (the board model scaled by ``noise``), ``stray_light`` only while the shutter
  is open, quantisation to the bit depth.

Scene effects are made physically: ``missing_object`` puts the scene's
``truth_only`` objects (the flags and the rock) into the truth scene (its
disk parameters are the loop's business, not the world's); ``material_scale``
scales that material's reflectance; ``sun_azimuth`` turns the truth's scene
north by ``d_phi_deg``; ``band_shift`` moves the truth's band centres;
``pose_lag`` images each line at the angle the table reaches ``dt_s`` later.
``specular`` is not injected by this world (it needs a lobe image, which the
closed loop's tests provide); a profile holding it is refused with that reason.

Pure computation: no files, sockets or clocks. The emulator's adapter calls
:meth:`TruthWorld.line` once per exposure.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
from threadpoolctl import threadpool_limits

from sim import atmosphere as atmos
from sim.effects import check_params, spectral_values
from sim.instrument import Instrument
from sim.pose import Mount, mount_pose
from sim.render import RenderContext, SceneWorld, render_lines
from sim.sensor import STREAM_TRUTH_NOISE, SensorEffects, correlated_noise, line_rng
from sim.site import Site
from sim.truth_profile import TruthProfile

#: Effects this world injects.
SUPPORTED = ("stray_light", "dark_drift", "gain", "psf", "defocus", "band_shift", "noise", "pose_lag",
             "sun_azimuth", "missing_object", "material_scale")


@dataclass(frozen=True)
class TruthWorldScene:
    """The truth scene: the model's scene config with the truth-only objects and scaled materials."""

    scene: object                       #: sim.scene.config.SceneConfig
    include_truth_only: bool = False
    material_scale: tuple[tuple[str, float], ...] = ()
    seed: int = 0

    def build(self):
        built = SceneWorld(self.scene, seed=self.seed, include_truth_only=self.include_truth_only).build()
        if not self.material_scale:
            return built
        table = built.materials
        refl = table.reflectance.copy()
        library = list(built.library) if built.library else None
        for name, factor in self.material_scale:
            if name not in table.names:
                raise ValueError(f"material_scale: material {name!r} is not in the scene ({', '.join(table.names)})")
            i = table.names.index(name)
            refl[i] = np.clip(refl[i] * factor, 0.0, 1.0)
            if library is not None:
                m = library[i]
                library[i] = replace(m, reflectance=np.clip(m.reflectance * factor, 0, 1),
                                     family=None if m.family is None else np.clip(m.family * factor, 0, 1))
        return replace(built, materials=replace(table, reflectance=refl),
                       library=None if library is None else tuple(library))


@dataclass(frozen=True)
class TruthSpec:
    """Everything a truth world needs (picklable: it travels to the emulator process)."""

    instrument: Instrument              #: as configured for this collection (quick sizes included)
    site: Site
    mount: Mount
    scene: object                       #: sim.scene.config.SceneConfig
    profile: TruthProfile
    atmosphere: atmos.Atmosphere
    #: When the table passes the first angle of ``angle_range_deg``; it reaches each later angle at the
    #: instrument's rate (``exposure_offset_s``), and each part of the panorama is lit by the sun of that time.
    time_utc: np.datetime64
    angle_range_deg: tuple[float, float]  #: turntable angles the panorama must cover, in the order they are swept
    seed: int = 0
    #: The world's own sampling, as near the scene's exact light as a pixel budget allows: 8 x 8 cell centres a
    #: pixel, 16 background rays each (1024 a pixel). At 4 x 4 clean records held chi2/dof 1.15 against their
    #: twin even with the twin's own sampling variance in the weights, most of it spread evenly over grass,
    #: soil and needles (0.14 above 1): the world's own sampling error, which no real scene has. At 8 x 8 with
    #: 4 rays (256 a pixel, 9/16 of the twin's 3 x 3 x 16 background-ray variance) the bright, open materials
    #: still held it: a clean record's open lines at 1.024 against 0.996 with the twin's variance taken
    #: 1 + 9/16 times; 16 rays brought them to 1.018 (seed 5; lines 83-87 left out), and the quick collection
    #: took 73 s against 77 s with 4 (one run each: the pre-render is a small part of it).
    subsamples: int = 8
    sky_rays: int = 16
    #: The sun's motion (``TruthWorld.sun_rate``): the panorama rendered again ``sun_step_s`` later, the same
    #: draws at the same sampling (one ray a pixel at both times, 1 and 2 x 2 a pixel, left 2.4 and 1.3 counts
    #: RMS of sampling error in a line 15 s on: its shadow edges flip whole pixels). It carries an exposure
    #: from its part of the panorama's time to its own: the seconds by which the collection's start missed
    #: ``time_utc``. Half a minute: a collection's preparation. (Over a whole scan's 115 s, the full view's
    #: tree shadows on the grass moved 5 pixels: a change linear in radiance drew each edge twice, half
    #: strength, and left 3 x the noise at every shadow edge.)
    sun_step_s: float = 30.0

    def __post_init__(self):
        unsupported = [e.name for e in self.profile.effects if e.name not in SUPPORTED]
        if unsupported:
            raise ValueError(f"effects: the truth world does not inject {unsupported[0]!r} "
                             f"(it needs a lobe image); it injects {', '.join(SUPPORTED)}")

    def exposure_offset_s(self, angle_deg) -> np.ndarray:
        """Seconds after ``time_utc`` that the table, passing the first angle of ``angle_range_deg`` then and
        turning at the instrument's rate (one IFOV a line), reaches ``angle_deg``: when it is exposed."""
        start, end = self.angle_range_deg
        rate = self.instrument.angular_velocity_deg_s * (1.0 if end >= start else -1.0)
        return (np.asarray(angle_deg, float) - start) / rate

    def params(self, name: str) -> dict | None:
        """The merged parameters of effect ``name`` (several entries of one effect add up), or None."""
        found = [e for e in self.profile.effects if e.name == name]
        if not found:
            return None
        p = check_params(name, {k: v for k, v in found[0].params.items()})
        for e in found[1:]:
            for k, v in check_params(name, e.params).items():
                if isinstance(v, float) and k in e.params:
                    p[k] = p[k] + v
        return p


def _gauss_taps(sigma: np.ndarray, half: int) -> np.ndarray:
    """Sampled Gaussian taps ``(len(sigma), 2 half + 1)``, normalised; sigma 0 gives a delta."""
    k = np.arange(-half, half + 1)
    s = np.maximum(np.asarray(sigma, float), 1e-9)[:, None]
    w = np.exp(-0.5 * (k[None, :] / s) ** 2)
    return w / w.sum(axis=1, keepdims=True)


def _reflect(i: np.ndarray, n: int) -> np.ndarray:
    """Indices reflected at the edges as scipy's ``mode='reflect'`` (d c b a | a b c d | d c b a)."""
    period = 2 * n
    i = np.mod(i, period)
    return np.where(i < n, i, period - 1 - i)


class TruthWorld:
    """A pre-rendered truth panorama and the per-exposure imaging of one line."""

    def __init__(self, spec: TruthSpec, *, panorama: tuple | None = None, log=None):
        """``panorama``: :attr:`fine_panorama` of another world with the same scene effects and geometry, e.g.
        another profile's electronics and optics, instead of rendering it again."""
        self.spec = spec
        inst = spec.instrument
        self.samples, self.bands = inst.pixels_per_line, inst.bands
        self.ifov = inst.ifov_deg
        f = spec.subsamples
        self.fine = self.ifov / f
        psf = spec.params("psf") or {"sigma_px": 0.0}
        dfc = spec.params("defocus") or {"sigma_px": 0.0, "onset": 0.5}
        frac = np.arange(self.samples) / max(self.samples - 1, 1)
        s_def = dfc["sigma_px"] * np.clip((frac - dfc["onset"]) / (1.0 - dfc["onset"]), 0.0, None)
        extra = psf["sigma_px"] ** 2 + s_def ** 2
        sig_x = np.sqrt(inst.psf_sigma_x_px ** 2 + extra)    # along samples
        sig_y = np.sqrt(inst.psf_sigma_y_px ** 2 + extra)    # along lines
        # Seven taps, as the model's 7x7 kernel, unless an added blur needs more.
        self.half = max(3, int(np.ceil(3.5 * max(sig_x.max(), sig_y.max()))))
        self.taps_y = _gauss_taps(sig_y, self.half)           # (samples, 2h+1) over neighbouring lines
        # Along samples: one row of taps per output sample, edges reflected as the model's PSF does.
        taps_x = _gauss_taps(sig_x, self.half)
        cols = _reflect(np.arange(self.samples)[:, None] + np.arange(-self.half, self.half + 1)[None, :], self.samples)
        self.blur_x = np.zeros((self.samples, self.samples))
        np.add.at(self.blur_x, (np.repeat(np.arange(self.samples), 2 * self.half + 1), cols.ravel()), taps_x.ravel())
        lag = spec.params("pose_lag")
        self.lag_deg = 0.0 if lag is None else lag["dt_s"] * inst.angular_velocity_deg_s
        margin = (self.half + 2) * self.ifov + abs(self.lag_deg)
        a0, a1 = sorted(spec.angle_range_deg)
        self.a0 = a0 - margin
        self.span_deg = a1 + margin - self.a0
        if panorama is None:
            self.panorama = self._prerender(0.0, log)                  # (n_fine, samples, bands) radiance
            step = spec.sun_step_s
            self.sun_rate = (self._prerender(step, log) - self.panorama) / np.float32(step)
        else:
            self.a0, self.panorama, self.sun_rate = panorama
            if self.panorama.shape[1:] != (self.samples, self.bands):
                raise ValueError(f"panorama: {self.panorama.shape[1:]} samples x bands, this spec images "
                                 f"{(self.samples, self.bands)}")
        g = spec.params("gain")
        self.gain_factor = 1.0 + (0.0 if g is None else spectral_values(g, "error", inst.band_center_nm))
        sl = spec.params("stray_light")
        self.stray = np.zeros(self.bands) if sl is None else spectral_values(sl, "counts", inst.band_center_nm)
        self.drift = spec.params("dark_drift")
        nz = spec.params("noise")
        self.covariance = inst.noise_covariance_counts2() * (1.0 if nz is None else nz["scale"] ** 2)
        self.bias = np.asarray(inst.bias_counts, float)
        self.gain = np.asarray(inst.gain, float)
        self.full = 2 ** inst.bit_depth - 1
        # Centres of the two dark regions (line indices of the acquisition), for the drift.
        self.dark_centres = ((inst.dark_lines_start - 1) / 2.0,
                             inst.dark_lines_start + inst.lines_per_scan + (inst.dark_lines_end - 1) / 2.0)

    @property
    def fine_panorama(self) -> tuple[float, np.ndarray, np.ndarray]:
        """``(angle of the first fine cell's start [deg], panorama (n_fine, samples, bands), sun_rate)``;
        ``sun_rate``: the panorama's change [radiance per s] with the sun's motion, on the same grid."""
        return self.a0, self.panorama, self.sun_rate

    # -- the panorama -----------------------------------------------------------------------------------------
    def _prerender(self, after_s: float, log) -> np.ndarray:
        """The fine panorama, each fine line lit by the sun ``after_s`` seconds after its exposure time on the
        spec's schedule (``exposure_offset_s``); the same draws at any ``after_s``."""
        spec, inst, f, fine = self.spec, self.spec.instrument, self.spec.subsamples, self.fine
        n_fine = int(np.ceil(self.span_deg / fine))
        shift = spec.params("band_shift")
        d = 0.0 if shift is None else shift["d_lambda_nm"]
        centres = [c + d for c in inst.band_center_nm]
        # Point samples on the fine grid: f x f per nominal pixel, one ray at each cell's centre. A jittered
        # ray would be one draw per fine line, shared by all its samples: with the cell-average integration
        # below that imaged the scene ~0.04 IFOV off the true angle (a pose lag in every clean record).
        fine_inst = replace(inst, pixels_per_line=self.samples * f, lines_per_scan=n_fine,
                            sweep_deg=n_fine * fine, band_center_nm=centres, oversampling=1,
                            vis_good_nm=[w + d for w in inst.vis_good_nm],
                            nir_good_nm=[w + d for w in inst.nir_good_nm],
                            dark_lines_start=0, dark_lines_end=0)
        angles = self.a0 + (np.arange(n_fine) + 0.5) * fine
        poses = tuple(mount_pose(float(a), spec.mount) for a in angles)
        az = spec.params("sun_azimuth")
        site = spec.site if az is None else replace(spec.site, north_azimuth_deg=spec.site.north_azimuth_deg
                                                    + az["d_phi_deg"])
        scales = tuple((e.material, float(e.params.get("factor", 1.0)))
                       for e in spec.profile.effects if e.name == "material_scale")
        world = TruthWorldScene(spec.scene, include_truth_only=spec.params("missing_object") is not None,
                                material_scale=scales)
        ctx = RenderContext(instrument=fine_inst, site=site, mount=spec.mount, poses=poses,
                            times_utc=np.datetime64(spec.time_utc, "us")
                            + np.rint((spec.exposure_offset_s(angles) + after_s) * 1e6).astype("timedelta64[us]"),
                            shutter_closed=np.zeros(n_fine, bool), atmosphere=spec.atmosphere, world=world,
                            seed=spec.seed + 7919,
                            effects=SensorEffects(psf=False, noise=False, oversampling=1, jitter=False),
                            sky_rays=spec.sky_rays)
        out = np.empty((n_fine, self.samples, self.bands), np.float32)
        step = 32
        done = [0]

        def chunk(lo: int) -> None:
            idx = list(range(lo, min(n_fine, lo + step)))
            rad = render_lines(ctx, idx)["radiance"]           # (n, samples * f, bands)
            out[lo:lo + len(idx)] = rad.reshape(len(idx), self.samples, f, self.bands).mean(axis=2)
            done[0] += len(idx)
            if log:
                log(f"truth world: {done[0]}/{n_fine} fine lines (sun at +{after_s:.0f} s)")

        # Threads: the tracer's and the shading's kernels release the GIL, and each line depends on its index
        # alone, so the panorama is the same whatever the order. One BLAS thread each, as the twin's render.
        with threadpool_limits(limits=1, user_api="blas"), ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
            list(pool.map(chunk, range(0, n_fine, step)))
        return out

    def _integrate(self, centre_deg: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """Radiance ``(k, samples, bands)`` of pixels centred on these angles, ``t_s`` seconds after the spec's
        time: the fine cells their IFOV covers, carried by the sun's rate from their schedule's time to ``t_s``."""
        f = self.spec.subsamples
        x0 = (np.asarray(centre_deg, float) - self.a0) / self.fine - f / 2.0  # pixel's start, fine-cell units
        j = np.floor(x0).astype(int)[:, None] + np.arange(f + 2)[None, :]
        overlap = np.clip(np.minimum(j + 1, (x0 + f)[:, None]) - np.maximum(j, x0[:, None]), 0.0, None) / f
        # Beyond the pre-rendered range (a table overshooting its sweep) the edge cells stand in.
        j = np.clip(j, 0, self.panorama.shape[0] - 1)
        out = np.einsum("kj,kjsb->ksb", overlap, self.panorama[j], optimize=True)
        late_s = float(t_s) - self.spec.exposure_offset_s(centre_deg)
        out += np.einsum("k,kj,kjsb->ksb", late_s, overlap, self.sun_rate[j], optimize=True)
        return out

    # -- one exposure ------------------------------------------------------------------------------------------
    def radiance_line(self, true_angle_deg: float, t_s: float = 0.0) -> np.ndarray:
        """At-aperture radiance ``(samples, bands)`` of the line exposed at this true angle ``t_s`` seconds after
        the spec's time (its sun), optics applied."""
        theta = float(true_angle_deg) + self.lag_deg
        k = np.arange(-self.half, self.half + 1)
        stack = self._integrate(theta + k * self.ifov, t_s)            # (2h+1, samples, bands)
        along = np.einsum("sk,ksb->sb", self.taps_y, stack)             # blur across lines, per sample
        return self.blur_x @ along                                      # blur along the line

    def line(self, index: int, true_angle_deg: float, shutter_open: bool, t_s: float = 0.0) -> np.ndarray:
        """Raw counts ``(samples, bands)`` uint16 of acquisition line ``index``, exposed ``t_s`` seconds after the
        spec's time."""
        bias = self.bias.copy()
        if self.drift is not None:
            c0, c1 = self.dark_centres
            t = (index - c0) / (c1 - c0)
            wl = self.spec.instrument.band_center_nm
            a, b = spectral_values(self.drift, "start", wl), spectral_values(self.drift, "end", wl)
            bias = bias + a + t * (b - a)
        rng = line_rng(self.spec.seed, STREAM_TRUTH_NOISE, index)
        counts = bias + correlated_noise((self.samples, self.bands), self.covariance, rng)
        if shutter_open:
            counts = counts + self.radiance_line(true_angle_deg, t_s) * self.gain_factor / self.gain + self.stray
        return np.clip(np.rint(counts), 0, self.full).astype(np.uint16)
