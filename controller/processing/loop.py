"""``microscene loop RECORD [--json]``: close the loop on one collection.

1. Makes whatever derived products are missing (the twin, the calibration, the validation).
2. Attributes the residual between measured and synthetic raw counts (dark lines
   included: they tell shutter-dependent effects from gain) to effects of the
   library (``validation.attribution`` on ``sim.effects``), or reports it as
   unexplained.
3. Writes the fitted effects as ``loop/model.toml`` (loadable as a truth-style
   profile by later renders of this site), re-makes the twin with them
   (``loop/raw``, ``loop/calibrated``), re-runs every validation metric on it,
   and writes ``loop/loop.json`` (effects with params, ci, delta_bic; unexplained;
   error before and after in radiance, overall RMS and per band; the metrics
   before and after) and a section of the report.

``sun_azimuth`` needs three re-renders of the twin; it is a candidate only with
``--rerender`` (the demo-sized loop leaves it out to stay within its time).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.record import envi
from controller.config import config_path, load
from controller.record.records import RecordError, read_record
from sim.dark_lines import dark_regions
from validation.attribution import Relevance, SearchSettings
from validation.thresholds import LoopThresholds, is_negligible
from validation.findings import Finding, LoopResult
from validation.error_budget import (SamplingError, error_floor, radiance_error, sampling_error, scene_pixels,
                                     sky_residual, unsaturated)


def thresholds() -> LoopThresholds:
    """The loop's relevance thresholds (``configs/loop/thresholds.toml``, or the site's own)."""
    return load(config_path("loop", "thresholds.toml"), LoopThresholds)


def search_settings(model_ctx, relevance: Relevance | None = None, scheduler: str | None = None) -> SearchSettings:
    """The loop's search: the relevance gates (default: the configured ones), and the open lines at each end
    of the open block left out of the fit, as many as the model's PSF reaches (its treatment of the shutter
    edge is an approximation, not an effect); ``scheduler``: the Dask cluster that fits the candidates."""
    from sim.render import psf_halo_lines

    return SearchSettings(edge_lines=max(psf_halo_lines(model_ctx), 1),
                          relevance=thresholds().relevance if relevance is None else relevance, scheduler=scheduler)


#: What the effects' intervals stand for (in loop.json and the report).
CI_MEANING = ("95 % intervals from the noise (dark-line covariance, the model's sampling variance, the residual's "
              "spatial correlation), widened to hold the same fit made beside the model's stated approximation "
              "(a sub-percent gain error in every band, validation.attribution.NUISANCE) with its own interval; "
              "ci_statistical is the first alone")
def add_arguments(p) -> None:
    p.add_argument("record", help="the record folder")
    p.add_argument("--json", action="store_true", help="print loop.json on stdout")
    p.add_argument("--rerender", action="store_true", help="also consider sun_azimuth (three re-renders of the twin)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="a Dask scheduler whose workers fit the search's candidates (default: local threads)")


def model_toml(effects: tuple[Finding, ...], record: Path) -> str:
    """The fitted effects as a TOML profile (``sim.truth_profile.TruthProfile`` shape); a missing object is
    left out: it is added to the scene by a person, not by a parameter."""
    import tomli_w

    doc = {"name": "model-effects", "description": f"fitted by microscene loop on {record.name}",
           "effects": [{"name": e.name, **({"material": e.material} if e.material else {}),
                        "params": {k: float(f"{v:.6g}") for k, v in e.numeric_params().items()}}
                       for e in effects if e.name != "missing_object"]}
    return f"# Effects the closed loop found in {record} that the model lacked.\n" + tomli_w.dumps(doc)


def write_objects(out: Path, effects: tuple[Finding, ...], objects: list, **wl) -> tuple[Finding, ...]:
    """Each missing object's patch as ``out/objects/object_<i>.hdr``; the findings with each object's named
    in its ``params.patch``."""
    from controller.record import object_files

    shutil.rmtree(out / "objects", ignore_errors=True)
    named, i = [], 0
    for e in effects:
        if e.name == "missing_object" and i < len(objects):
            e = e.with_params(patch=f"objects/object_{i}.hdr")
            object_files.write(out / e.params["patch"], objects[i], **wl)
            i += 1
        named.append(e)
    return tuple(named)


#: Re-renders of the twin with other draws for its sampling error: with the twin's own, k + 1 draws give each
#: pixel's variance on k degrees of freedom. One (k = 1) left the weights so noisy that whitening by them
#: inflated chi2/dof on clean records (E[x^2 / v_hat] > 1 for a noisy v_hat).
RESAMPLES = 2


def sampling_variance(model_ctx, r1, bbl: np.ndarray, log, resamples: int = RESAMPLES, valid=None
                      ) -> SamplingError:
    """The error the twin's own sampling (sub-pixel positions, sky rays) adds to the residual.

    The dark lines say how noisy the sensor is, but not how far the twin's finite sampling is from the scene's
    own light at high-contrast edges. Renders with other draws measure it (``r1``: the twin's radiance):
    the spread of the k + 1 draws at a pixel is one render's sampling variance, which the residual against
    the world carries beyond the noise (the world itself is not sampled). Its band shape is the difference of
    neighbouring materials' spectra, nothing like the noise's. ``valid``: the pixels the error (and so its
    floor) is taken over."""
    inst = model_ctx.instrument
    o = ~np.asarray(model_ctx.shutter_closed, bool)
    draws = [_blurred(model_ctx, np.asarray(r1, np.float32)[o])]
    log(f"loop: re-rendering the twin {resamples} x with other sampling draws, to know the model's sampling noise")
    for j in range(1, resamples + 1):
        draws.append(_blurred(model_ctx, _rerender(model_ctx, model_ctx.seed + 100_003 * j)[o]))
    return sampling_error(draws, o, np.shape(r1)[:2], inst.gain, bbl, model_ctx.covariance(), valid)


def _rerender(model_ctx, seed: int) -> np.ndarray:
    """The twin's radiance [float32] rendered again with the draws of another seed, in memory."""
    import dataclasses
    import os

    from controller.processing import render

    return render.render_radiance(dataclasses.replace(model_ctx, seed=seed), workers=os.cpu_count() or 1)


def _blurred(model_ctx, radiance: np.ndarray) -> np.ndarray:
    """The open lines' radiance through the model's PSF, as its counts see it (in the radiance's own dtype)."""
    from sim.sensor import apply_psf

    inst, fx = model_ctx.instrument, model_ctx.effects
    return apply_psf(radiance, inst.psf_sigma_x_px, inst.psf_sigma_y_px, fx.psf_size) if fx.psf else radiance


def effects_context(rec, inst, model_ctx, sim_dir: Path, radiance):
    """The effect library's context for the record's twin: its truth images in ``sim_dir`` and its pre-PSF
    ``radiance``, what a material's change scales. A twin rendered before the mixed-pixel images existed has
    none: a material then covers its pixels all or nothing."""
    from sim.effects import Context

    def image(name, dtype):
        return np.asarray(envi.open_cube(sim_dir / f"{name}.hdr"))[:, :, 0].astype(dtype)

    mixed = {}
    if (sim_dir / "material2.hdr").exists():
        mixed = {"material_fraction": image("material_fraction", float), "material2": image("material2", int),
                 "material2_fraction": image("material2_fraction", float), "scene_radiance": radiance}
    truth = json.loads((sim_dir / "truth.json").read_text())
    names = tuple(truth["materials"][str(i)] for i in range(len(truth["materials"])))
    fx = model_ctx.effects
    psf = (inst.psf_sigma_x_px, inst.psf_sigma_y_px, fx.psf_size) if fx.psf else None
    return Context(shutter_closed=rec.shutter_closed, bias=np.asarray(model_ctx.bias_counts, float),
                   gain=np.asarray(inst.gain, float), wavelength_nm=np.asarray(inst.band_center_nm, float),
                   line_rate_hz=inst.line_rate_hz, material=image("material", int), material_names=names,
                   noise_covariance=model_ctx.covariance(), range_m=image("range_m", float), psf_px=psf,
                   **mixed)


@dataclass(frozen=True)
class TwinSetup:
    """What the loop and the site model's carrying both read of a record's twin: the record, its instrument,
    the model's render context, the twin's pre-PSF radiance, the effect library's context and the noise
    [counts] the twin was rendered with."""

    rec: object
    inst: object
    model_ctx: object
    radiance: np.ndarray
    ctx: object
    noise: np.ndarray


def twin_setup(record: Path) -> TwinSetup:
    from controller.processing import render
    from controller.record.products import instrument_of
    from sim.sensor import line_noise

    rec = read_record(record)
    inst = instrument_of(rec)
    model_ctx = render.build_context(rec)
    radiance = np.asarray(envi.open_cube(record / "sim" / "radiance.hdr"), np.float32)
    ctx = effects_context(rec, inst, model_ctx, record / "sim", radiance)
    # float32, as the counts cubes the loop holds (their integers are exact in it): the full panorama's cubes
    # are 0.4 GB each in float32, 0.8 GB in float64.
    noise = line_noise(np.arange(rec.lines), inst.pixels_per_line, model_ctx.covariance(),
                       model_ctx.seed).astype(np.float32)
    return TwinSetup(rec, inst, model_ctx, radiance, ctx, noise)


def run(record: Path, *, rerender: bool = False, seed: int = 0, log=print, scheduler: str | None = None) -> LoopResult:
    from controller.processing import render, validate
    from sim.calibrate import calibrate
    from validation.attribution import ALL, attribute
    from controller.processing.validate import as_image
    from validation.pipeline import validate_pair

    t0 = time.perf_counter()
    record = Path(record)
    validate.ensure_products(record, log)
    if not (record / "validation" / "metrics.json").exists():
        log("loop: validating the pair first")
        validate.run(record, quick=True, seed=seed, log=log)
    twin = twin_setup(record)
    rec, inst, model_ctx, twin_radiance, ctx, noise = (twin.rec, twin.inst, twin.model_ctx, twin.radiance,
                                                       twin.ctx, twin.noise)
    # In C order: the cubes are band-interleaved on disk, and every whitening (a matrix product) and blur of a
    # cube in another order first makes a C-ordered copy of it.
    measured = np.ascontiguousarray(rec.cube, np.float32)
    synthetic = np.ascontiguousarray(envi.open_cube(record / "sim" / "raw.hdr"), np.float32)
    candidates = [c for c in ALL if rerender or c != "sun_azimuth"]
    def rerendered(name, params):
        from dataclasses import replace
        site = replace(model_ctx.site, north_azimuth_deg=model_ctx.site.north_azimuth_deg + params["d_phi_deg"])
        out = record / ".loop-rerender"
        render.run(record, ctx=replace(model_ctx, site=site), out_name=out.name, log=None)
        return np.asarray(envi.open_cube(out / "raw.hdr"), np.float64)

    hook = rerendered if rerender else None
    # Fitted on the good bands (the bad ones carry no trustworthy signal, and cost 40 % of the work).
    unsat = unsaturated(measured, synthetic, inst.bit_depth)
    valid = unsat & scene_pixels(ctx.material, rec.shutter_closed)
    samp = sampling_variance(model_ctx, twin_radiance, np.asarray(rec.bbl, bool), log, valid=valid)
    v, v_shape = samp.pixel_variance, samp.band_shape
    sampling = {"median_sampling_variance": samp.median_over_noise, "p90_sampling_variance": samp.p90_over_noise}
    log(f"loop: attributing the residual ({len(candidates)} candidate effects; the model's sampling adds a median "
        f"{samp.median_over_noise:.2f} x the noise variance per pixel; {int((~unsat).sum())} pixels at or beside "
        f"the ADC's limit and {int((unsat & ~valid).sum())} more of sky left out)")
    limits = thresholds()
    result = attribute(measured, synthetic, ctx, candidates=candidates, rerender=hook, seed=seed, valid=valid,
                       synthetic_noise=noise, bands=np.asarray(rec.bbl, bool),
                       settings=search_settings(model_ctx, limits.relevance, scheduler),
                       pixel_variance=v, pixel_covariance=v_shape,
                       negligible=lambda name, p: is_negligible(limits.negligible, name, p, inst.line_rate_hz),
                       bias_pixels=len(dark_regions(rec.shutter_closed)[0]) * inst.pixels_per_line, log=log)
    out = record / "loop"
    out.mkdir(exist_ok=True)
    after_counts = np.clip(np.rint(result.model_counts_after), 0, 2 ** inst.bit_depth - 1).astype(np.uint16)
    result.model_counts_after = None  # a float64 cube at the full panorama: the validation below needs room
    wl = dict(wavelength_nm=inst.band_center_nm, fwhm_nm=inst.band_fwhm_nm, bbl=rec.bbl)
    envi.write_cube(out / "raw.hdr", after_counts, description="microscene twin with the fitted effects", **wl)
    closed = rec.shutter_closed
    meas_rad, _ = calibrate(measured, closed, inst.gain, rec.bbl, bit_depth=inst.bit_depth)
    before_rad, _ = calibrate(synthetic, closed, inst.gain, rec.bbl, bit_depth=inst.bit_depth)
    after_rad, _ = calibrate(after_counts, closed, inst.gain, rec.bbl, bit_depth=inst.bit_depth)
    del measured, synthetic
    envi.write_cube(out / "calibrated.hdr", after_rad, description="calibrated twin with the fitted effects", **wl)
    open_ = ~closed
    bbl = rec.bbl
    err_before = radiance_error(meas_rad, before_rad, open_, bbl, valid)
    err_after = radiance_error(meas_rad, after_rad, open_, bbl, valid)
    sky = sky_residual(meas_rad, before_rad, ctx.material, unsat, open_, bbl)
    del before_rad
    metrics_before = json.loads((record / "validation" / "metrics.json").read_text())
    log("loop: re-running the validation metrics on the twin with the fitted effects")
    quick = rec.cube.shape[1] * rec.lines < 400_000
    # What the validation reads, and nothing more held beside it (at the full panorama the twin's radiance,
    # its noise and the whole-scan cubes are 0.4 GB each).
    pair = as_image(meas_rad[open_]), as_image(after_rad[open_])
    material, material_names = as_image(ctx.material[open_]), dict(enumerate(ctx.material_names))
    del meas_rad, after_rad, twin, twin_radiance, noise, ctx
    metrics_after, _ = validate_pair(*pair, np.asarray(inst.band_center_nm), bbl, material, material_names,
                                     quick=quick, seed=seed)
    del pair
    effects = write_objects(out, tuple(result.effects), result.objects, **wl)
    diagnostics = dict(result.diagnostics)
    diagnostics["negligible_effects"] = [{k: c[k] for k in ("round", "candidate", "params", "delta_bic")}
                                         for c in diagnostics["candidates"] if c.get("negligible")]
    loop = LoopResult(effects=effects, ci_meaning=CI_MEANING, unexplained=result.unexplained,
                      error_before=err_before, error_after=err_after,
                      error_floor=error_floor(model_ctx.covariance(), inst.gain, samp, np.asarray(rec.bbl, bool)),
                      chi2_dof_before=result.chi2_dof_before, chi2_dof_after=result.chi2_dof_after,
                      saturated_px=int((~unsat).sum()), metrics_before=metrics_before, metrics_after=metrics_after,
                      diagnostics={**diagnostics, "sampling": sampling,
                                   "sky": sky},
                      wall_s=time.perf_counter() - t0)
    envi.write_text_atomic(out / "model.toml", model_toml(loop.effects, record))
    envi.write_text_atomic(out / "loop.json", json.dumps(loop.to_json(), indent=1, default=float, allow_nan=False)
                           + "\n")
    add_report_section(record, loop)
    return loop


def add_report_section(record: Path, loop: LoopResult) -> Path:
    from controller.processing.validate import write_report
    from validation.report import loop_section_html

    metrics = json.loads((record / "validation" / "metrics.json").read_text())
    figures = {p.stem: p.read_bytes() for p in sorted((record / "validation").glob("*.png"))}
    return write_report(record, metrics, figures,
                        sections=[("Closed loop: what the model lacked", loop_section_html(loop))])


def main(args) -> int:
    record = Path(args.record)
    try:
        loop = run(record, rerender=args.rerender, seed=args.seed, log=lambda m: print(m, file=sys.stderr, flush=True),
                   scheduler=args.scheduler)
    except (RecordError, envi.EnviError, FileNotFoundError) as e:
        print(f"microscene loop: {e}", file=sys.stderr)
        return 1
    if args.json:
        doc = loop.to_json()
        print(json.dumps({k: doc[k] for k in ("schema_version", "effects", "unexplained", "error_before",
                                              "error_after")}))
    else:
        names = ", ".join(e.name for e in loop.effects) or "none"
        print(f"effects: {names}; RMS {loop.error_before['rms']:.4g} -> {loop.error_after['rms']:.4g}",
              file=sys.stderr)
        print(record / "loop" / "loop.json")
    return 0
