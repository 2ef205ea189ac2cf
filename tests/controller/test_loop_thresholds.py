"""The closed loop's practical-relevance rules: what counts as physically negligible."""

from types import SimpleNamespace

from controller.loop import NEGLIGIBLE

INST = SimpleNamespace(line_rate_hz=20.0)


def test_a_pose_lag_under_a_tenth_of_a_line_is_negligible():
    assert NEGLIGIBLE["pose_lag"]({"dt_s": 0.004}, INST)       # 0.08 line
    assert not NEGLIGIBLE["pose_lag"]({"dt_s": -0.006}, INST)  # 0.12 line, either sign


def test_a_gain_error_is_judged_by_its_largest_value_over_the_bands():
    assert NEGLIGIBLE["gain"]({"error": -0.004, "error_p1": 0.0004, "error_p2": 0.0}, INST)
    # level and tilts small one by one but 1.3 % at the red end (P1 = P2 = 1 there)
    assert not NEGLIGIBLE["gain"]({"error": 0.003, "error_p1": 0.005, "error_p2": 0.005}, INST)
    assert not NEGLIGIBLE["gain"]({"error": 0.05, "error_p1": 0.02, "error_p2": 0.0}, INST)


def test_a_material_within_one_percent_of_its_curve_is_negligible():
    assert NEGLIGIBLE["material_scale"]({"material": "grass_canopy", "factor": 0.9937}, INST)
    assert not NEGLIGIBLE["material_scale"]({"material": "pine_top", "factor": 1.15}, INST)
