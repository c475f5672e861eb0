"""The user paths in float32, as users run them (issue 36: "float32 where users are").

conftest.py turns float64 on for the suite (the tests against plain-numpy equations compare at 1e-10), so
these run in a fresh interpreter with JAX's defaults: ``jax_enable_x64`` off, as in a user's script or
notebook (the notebooks and the command-line tests run in their own processes too, and so in float32).
Each path is run again with float64 on and ``dtype="float64"``, and the two must agree: float32 is not
allowed to change an answer.
"""

import json
import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent('''
    import json, sys
    import jax
    x64 = sys.argv[1] == "64"
    jax.config.update("jax_enable_x64", x64)
    import numpy as np
    import jaxmesh as jm
    from jaxmesh.metrics import dice
    from jaxmesh.volume import itk_subject_path

    dtype = "float64" if x64 else None  # None: the library's default, float32
    out = {"x64": bool(jax.config.jax_enable_x64)}
    img, ref, _ = jm.data.load_mni_slice(2)  # a test slice; the start is another slice's shape
    init = jm.transform_mask(jm.data.load_mni_slice(3)[1], translation=(2.0, 2.0), angle=0.05, scale=0.95)
    for method in ("dynamic", "gradient"):
        mask, mesh, info = jm.segment(img, init, method=method, dtype=dtype)
        x = np.asarray(mesh.x)
        m = jm.measure(mesh, pixel_mm=1.0, anterior="right", shape=img.shape)
        out[method] = dict(dtype=str(x.dtype), finite=bool(np.isfinite(x).all()), dice=float(dice(mask, ref)),
                           mask=np.asarray(mask).astype(int).tolist(), area=m.area_mm2,
                           thickness=m.thickness_mean_mm, length=m.length_mm, warnings=list(info.warnings))
    res = jm.segment_volume(itk_subject_path())
    out["volume"] = dict(dtype=str(np.asarray(res.mesh.x).dtype), area=res.measures.area_mm2,
                         confidence=float(res.confidence), status=res.fit_status)
    print(json.dumps(out))
''')


def _run(bits, tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAXMESH_CACHE_DIR="off")
    env.pop("JAX_ENABLE_X64", None)
    script = tmp_path / "paths.py"
    script.write_text(SCRIPT)
    res = subprocess.run([sys.executable, str(script), bits], env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_segment_measure_and_the_volume_path_in_float32_agree_with_float64(tmp_path):
    import numpy as np

    from jaxmesh.metrics import dice

    f32, f64 = _run("32", tmp_path), _run("64", tmp_path)
    assert f32["x64"] is False and f64["x64"] is True
    for method in ("dynamic", "gradient"):
        a, b = f32[method], f64[method]
        assert a["dtype"] == "float32" and b["dtype"] == "float64" and a["finite"], method
        assert a["dice"] >= 0.90, (method, a["dice"])  # a good fit in float32 on its own
        same = dice(np.asarray(a["mask"], bool), np.asarray(b["mask"], bool))
        assert same >= 0.995, (method, same)  # and the float64 fit's (measured: the same mask, 1.0)
        for k in ("area", "thickness", "length"):  # measured: equal to 4 significant digits
            assert abs(a[k] - b[k]) <= 0.005 * b[k], (method, k, a[k], b[k])
        assert not any("NaN" in w or "nonfinite" in w.lower() for w in a["warnings"]), a["warnings"]
    v32, v64 = f32["volume"], f64["volume"]
    assert v32["dtype"] == "float32" and v64["dtype"] == "float64" and v32["status"] == "ok"
    assert abs(v32["area"] - v64["area"]) <= 0.005 * v64["area"] and abs(v32["confidence"] - v64["confidence"]) < 0.01
