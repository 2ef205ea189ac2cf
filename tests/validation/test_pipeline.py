"""validate_pair and render_report end to end on a small scene (quick settings)."""

import json

import pytest

from tests.validation.scene import scene_pair
from validation.pipeline import render_report, validate_pair


@pytest.fixture(scope="module")
def result():
    m, s, wl, bbl, mat, names = scene_pair(rows=96, cols=64, bands=12, seed=1)
    return validate_pair(m, s, wl, bbl, mat, names, quick=True, seed=0), (m, s, wl, bbl, mat, names)


def test_metrics_are_json_and_complete(result):
    (metrics, figures), _ = result
    text = json.dumps(metrics, allow_nan=False)
    assert json.loads(text)["input"]["good_bands"] == 10
    for key in ("spectra", "rank", "gml", "glcm", "rx", "summary"):
        assert key in metrics
    assert len(metrics["rank"]) == 3 and all(-1 <= t["rho"] <= 1 for t in metrics["rank"])
    rx = metrics["rx"]["anomaly"]
    inv = rx["measured"]["inversions"]
    assert sum(inv.values()) == 96 * 64
    assert 0 <= metrics["rx"]["histogram"]["js_distance"] <= 1
    assert metrics["gml"]["agreement"]["synthetic-trained: measured vs synthetic"]["pixels"] == 96 * 64
    assert metrics["glcm"]["gml_augmented"]["texture_bands"]


def test_same_image_agrees_with_itself(result):
    _, (m, s, wl, bbl, mat, names) = result
    metrics, _ = validate_pair(m, m, wl, bbl, mat, names, quick=True)
    assert metrics["spectra"]["rms"] == 0.0
    assert all(t["rho"] == 1.0 for t in metrics["rank"])
    assert metrics["gml"]["agreement"]["synthetic-trained: measured vs synthetic"]["agreement"] == 1.0
    assert metrics["rx"]["histogram"]["ks"]["statistic"] == 0.0


def test_figures_are_png_and_report_is_self_contained(result):
    (metrics, figures), _ = result
    for name in ("images", "spectra", "rank", "gml", "glcm", "glcm_means", "glcm_gml", "rx", "rx_hist"):
        assert figures[name].startswith(b"\x89PNG\r\n\x1a\n"), name
    page = render_report(metrics, figures, "pair <1>", sections=[("Closed loop", "<p id='loop'>x</p>")])
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    assert "pair &lt;1&gt;" in page
    assert page.count("data:image/png;base64,") == len(figures)
    assert "<h2>Closed loop</h2><p id='loop'>x</p>" in page
    assert "src=\"http" not in page


def test_the_measured_images_rx_is_made_once_for_one_image_and_again_for_another(result, monkeypatch):
    """The closed loop validates its twin after against the measured image the validation already took: that
    image's RX comes from the first run (same figures), and another measured image's is its own."""
    from validation import pipeline, rx

    (metrics, _), (m, s, wl, bbl, mat, names) = result
    calls = []
    real = rx.rx_local
    monkeypatch.setattr(rx, "rx_local", lambda cube, *a, **k: calls.append(cube.shape) or real(cube, *a, **k))
    pipeline._MEASURED_RX.clear()
    first, _ = validate_pair(m, s, wl, bbl, mat, names, quick=True, seed=0)
    again, _ = validate_pair(m, s * 1.01, wl, bbl, mat, names, quick=True, seed=0)
    assert len(calls) == 3  # measured once, each synthetic once
    assert again["rx"]["anomaly"]["threshold"] == first["rx"]["anomaly"]["threshold"] \
        == metrics["rx"]["anomaly"]["threshold"]
    other, _ = validate_pair(s, m, wl, bbl, mat, names, quick=True, seed=0)
    assert len(calls) == 5 and other["rx"]["anomaly"]["threshold"] != first["rx"]["anomaly"]["threshold"]
