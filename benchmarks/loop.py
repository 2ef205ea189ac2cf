"""Wall time of the closed loop (``microscene loop``) at the demo size and at the full panorama's.

Usage: ``python benchmarks/loop.py [RECORD] [--full] [--truth FILE]``

* demo: ``controller.processing.loop.run`` on RECORD (a rendered, calibrated, validated
  ``--quick`` record), or on one made here first with the emulated hardware
  and ``--truth`` (default the thesis profile). Goal <= 120 s.
* ``--full``: the attribution (``validation.attribution.attribute``) at the
  full panorama's size, 1600 lines x 800 samples x 70 bands, on arrays made
  with the effect library's own operators (a textured material scene, dark
  lines at both ends, board-correlated noise, the thesis's stray light,
  defocus and a brighter material injected). No full record is rendered here:
  a full render and truth world take far longer than the loop itself. At this size the global effects are
  searched and fitted on blocks of whole lines (``validation.attribution.fit_lines``, above ``FIT_PX``).
  Goal <= 600 s.

Prints ``name=value`` lines; the headline ``loop_demo_s`` last.
"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# This folder holds drivers.py and validation.py, which would shadow the packages: drop it from the path.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
from scipy import ndimage  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MS = str(Path(sys.executable).parent / "microscene")


def make_record(truth: str, out: Path) -> Path:
    res = subprocess.run([MS, "collect", "--emulated", "--quick", "--truth", truth, "--out", str(out), "--seed", "11"],
                         cwd=ROOT, capture_output=True, text=True, check=True)
    record = Path(res.stdout.strip().splitlines()[-1])
    for step in (["render", str(record), "--workers", "2"], ["calibrate", str(record)], ["validate", str(record)]):
        subprocess.run([MS, *step], cwd=ROOT, capture_output=True, text=True, check=True)
    return record


def full_arrays(lines=1600, samples=800, bands=70, dark=20, seed=0):
    """(measured, synthetic, synthetic noise, context, good bands) at the full panorama's size."""
    from sim.effects import Context, apply_all
    from sim.sensor import correlated_noise

    rng = np.random.default_rng(seed)
    wl = np.linspace(370.0, 1060.0, bands)
    closed = np.zeros(lines, bool)
    closed[:dark] = closed[-dark:] = True
    names = ("grass", "soil", "pine_top", "roof", "panel")
    blobs = ndimage.gaussian_filter(rng.standard_normal((lines // 8, samples // 8)), 2.0)
    mat = np.digitize(np.kron(blobs, np.ones((8, 8))), np.quantile(blobs, [0.4, 0.6, 0.8, 0.95]))
    mat[closed] = -1
    veg = 8 + 45 / (1 + np.exp(-(wl - 710) / 15))
    spectra = np.stack([veg, 15 + 0.03 * (wl - 370), 0.6 * veg + 3, 30 + 0 * wl, 60 + 0 * wl])
    tex = ndimage.gaussian_filter(rng.standard_normal((lines, samples)), 1.5)
    gain = np.linspace(0.1, 0.2, bands)
    bias = np.linspace(180, 200, bands)
    sigma = np.linspace(2.6, 2.0, bands)
    board = np.arange(bands) % 2
    corr = np.where(board[:, None] == board[None, :], 0.5, 0.15)
    np.fill_diagonal(corr, 1.0)
    cov = corr * np.outer(sigma, sigma)
    ctx = Context(shutter_closed=closed, bias=bias, gain=gain, wavelength_nm=wl, material=mat,
                  material_names=names, noise_covariance=cov)
    clean = (spectra[np.clip(mat, 0, None)] * (1 + 0.25 * tex / tex.std())[:, :, None]) / gain + bias
    clean[closed] = bias
    noise = correlated_noise(clean.shape, cov, rng)
    synthetic = np.rint(clean + noise)
    truth = apply_all([("stray_light", {"counts": 7.0}), ("defocus", {"sigma_px": 1.5, "onset": 0.6}),
                       ("material_scale", {"material": "pine_top", "factor": 1.15})], clean, ctx)
    measured = np.rint(truth + correlated_noise(clean.shape, cov, rng))
    good = np.ones(bands, bool)
    good[[0, 1, 2, 31, 32, 33, 34, 35, 39, 40, 44, 45, 46, *range(54, 61), *range(63, 70)]] = False
    return measured, synthetic, noise, ctx, good


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("record", nargs="?", help="a rendered, calibrated, validated --quick record")
    ap.add_argument("--truth", default="configs/truth/thesis.toml")
    ap.add_argument("--full", action="store_true", help="also time the attribution at the full panorama's size")
    args = ap.parse_args()
    from controller.processing import loop
    from validation.attribution import ALL, SearchSettings, attribute

    if args.full:
        m, s, noise, ctx, good = full_arrays()
        t0 = time.perf_counter()
        res = attribute(m, s, ctx, candidates=[c for c in ALL if c != "sun_azimuth"], synthetic_noise=noise,
                        bands=good, settings=SearchSettings(edge_lines=3))  # the model's 7-tap PSF's reach
        print(f"loop_full_s={time.perf_counter() - t0:.1f}")
        print(f"loop_full_effects={'+'.join(sorted(e.name for e in res.effects)) or 'none'}")
        del m, s, noise
    with tempfile.TemporaryDirectory() as tmp:
        record = Path(args.record) if args.record else make_record(args.truth, Path(tmp))
        t0 = time.perf_counter()
        out = loop.run(record, log=lambda msg: None)
        wall = time.perf_counter() - t0
    print(f"loop_demo_effects={'+'.join(sorted(e.name for e in out.effects)) or 'none'}")
    print(f"loop_demo_rms_ratio={out.error_after['rms'] / out.error_before['rms']:.3f}")
    print(f"loop_demo_s={wall:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
