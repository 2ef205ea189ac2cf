"""``microscene validate RECORD``: the thesis's metrics on the measured/synthetic pair.

Makes whatever is missing first (the twin, the calibration), then writes
``validation/metrics.json`` and the self-contained ``validation/report.html``
(figures as embedded PNGs, also saved beside it).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from controller.record import envi
from controller.record.records import RecordError


def add_arguments(p) -> None:
    p.add_argument("record", help="the record folder")
    p.add_argument("--quick", action="store_true", default=None,
                   help="smaller windows (the default for demo-sized records)")
    p.add_argument("--seed", type=int, default=0)


def ensure_products(record: Path, log=print) -> None:
    """Render and calibrate when their outputs are missing."""
    from controller.processing import calibrate, render

    if not (record / "sim" / "raw.hdr").exists():
        log("validate: the synthetic twin is missing: rendering it")
        render.run(record)
    if not (record / "calibrated.hdr").exists() or not (record / "sim" / "calibrated.hdr").exists():
        log("validate: calibrating measured and synthetic counts")
        calibrate.run(record)


def as_image(cube: np.ndarray) -> np.ndarray:
    """A record's ``(lines, samples, ...)`` array as the panorama a person looks at: rows are samples
    (sample 0, the highest, on top), columns are lines (azimuth), as MISI's images are shown."""
    return np.swapaxes(cube, 0, 1)


def load_pair(record: Path):
    """Calibrated measured and synthetic radiance of the open-shutter lines (the scene) as images
    (:func:`as_image`), their bands, good bands, and the twin's material image."""
    from controller.record.records import read_record

    open_ = ~read_record(record).shutter_closed
    measured = np.asarray(envi.open_cube(record / "calibrated.hdr"), np.float32)[open_]
    synthetic = np.asarray(envi.open_cube(record / "sim" / "calibrated.hdr"), np.float32)[open_]
    meta = envi.parse_header(record / "calibrated.hdr")
    material = np.asarray(envi.open_cube(record / "sim" / "material.hdr"))[:, :, 0].astype(np.int32)[open_]
    names = {int(k): v for k, v in json.loads((record / "sim" / "truth.json").read_text())["materials"].items()}
    return (as_image(measured), as_image(synthetic), np.asarray(meta["wavelength"]), np.asarray(meta["bbl"]) > 0,
            as_image(material), names)


def write_report(record: Path, metrics: dict, figures: dict, sections=()) -> Path:
    from validation.pipeline import render_report

    out = record / "validation"
    out.mkdir(exist_ok=True)
    for name, png in figures.items():
        (out / f"{name}.png").write_bytes(png)
    envi.write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=2, default=float) + "\n")
    html = render_report(metrics, figures, title=f"microscene validation: {record.parent.name}/{record.name}",
                         sections=list(sections))
    envi.write_text_atomic(out / "report.html", html)
    return out / "report.html"


def run(record: Path, *, quick: bool | None = None, seed: int = 0, log=print) -> Path:
    """Metrics and report; ``quick`` (smaller windows) defaults to on for demo-sized records."""
    from validation.pipeline import validate_pair

    ensure_products(record, log)
    measured, synthetic, wl, bbl, material, names = load_pair(record)
    if quick is None:
        quick = measured.shape[0] * measured.shape[1] < 400_000
    metrics, figures = validate_pair(measured, synthetic, wl, bbl, material, names, quick=quick, seed=seed)
    return write_report(record, metrics, figures)


def main(args) -> int:
    record = Path(args.record)
    try:
        report = run(record, quick=args.quick, seed=args.seed, log=lambda m: print(m, file=sys.stderr))
    except (RecordError, envi.EnviError, FileNotFoundError) as e:
        print(f"microscene validate: {e}", file=sys.stderr)
        return 1
    print(report)
    return 0
