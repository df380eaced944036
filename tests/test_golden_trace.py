"""The physics and the controller reproduce the recorded drawer trace tick by tick (1e-9).

The trace (``tests/golden_trace.py``) was recorded at commit 6ea37f9's physics and controller:
a change meant to make the loop faster must leave every torque and state as it was.
"""

import numpy as np
from golden_trace import PATH, record_trace


def test_every_tick_matches_the_golden_trace():
    with np.load(PATH) as z:
        golden = {k: z[k] for k in z.files}
    # The trace covers what a faster tick could get wrong: contact and OSQP-solved ticks.
    assert golden["contacts"].max() > golden["contacts"].min()
    assert golden["osqp_ticks"].sum() > 100 and len(golden["tau"]) == 5000
    now = record_trace(golden["actions"])
    assert len(now["tau"]) == len(golden["tau"])
    for key in ("tau", "qpos", "qvel"):
        np.testing.assert_allclose(now[key], golden[key], rtol=0, atol=1e-9, err_msg=key)
    np.testing.assert_array_equal(now["osqp_ticks"], golden["osqp_ticks"])
