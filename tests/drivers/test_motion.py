import numpy as np
from hypothesis import given, settings, strategies as st

from drivers.emulators.motion import evaluate, plan_move


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e5, 1e5), st.floats(-5e4, 5e4), st.floats(-1e5, 1e5), st.floats(1e2, 5e4), st.floats(1e2, 1e5))
def test_trapezoid_reaches_target_within_limits(x0, v0, target, vmax, accel):
    plan = plan_move(0.0, x0, v0, target, vmax, accel)
    t_end = plan[-1].t
    x, v = evaluate(plan, t_end + 1.0)
    assert x == target and v == 0.0
    ts = np.linspace(0.0, t_end, 200)
    xs, vs = zip(*(evaluate(plan, t) for t in ts))
    assert max(abs(np.array(vs))) <= max(vmax, abs(v0)) * (1 + 1e-9) + 1e-9
    assert np.all(np.abs(np.diff(vs)) <= accel * (ts[1] - ts[0]) * (1 + 1e-6) + 1e-6)
