"""The benchmark's speed/accuracy rows: real float64, and errors that converge at each method's order."""

import numpy as np
import pytest

from jaxmesh.bench import bench_accuracy

#: float64 where these tests compare numbers to the precision of an independent numpy formula
pytestmark = pytest.mark.x64


def test_accuracy_rows_converge_at_the_integrators_order():
    grid = {"rk4": [0.1, 0.2], "euler": [0.02, 0.04]}
    rows, cheapest = bench_accuracy(True, T=10.0, grid=grid, ref_dt=2e-3)
    err = {(r["integrator"], r["dtype"], r["dt"]): r["rms_px"] for r in rows}
    assert all(r["status"] == "ok" for r in rows)
    # eq. 4 is first order: halving dt halves the error
    assert 1.6 < err["euler", "float64", 0.04] / err["euler", "float64", 0.02] < 2.5
    # RK4 is fourth order (ratio 16 in exact arithmetic)
    assert err["rk4", "float64", 0.2] / err["rk4", "float64", 0.1] > 8.0
    # a float64 row is really float64: its error is far below float32 rounding over 100 steps
    assert err["rk4", "float64", 0.1] < 1e-4
    assert np.isfinite([r["seconds"] for r in rows]).all()
    assert cheapest[1e-3]["integrator"] == "rk4"
