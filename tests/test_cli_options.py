"""Every option of the jaxmesh commands runs once and changes what its help says it changes.

The commands run in this process (``jaxmesh.cli.main``), on 2 mm slices, so the fits are small and share
compiled programs. :func:`test_every_option_is_covered` fails when a command gains an option that no test
here exercises (the commands of other packages, e.g. ``cc``, ``measure``, ``studio``, test their own).
"""

import json

import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh import data
from jaxmesh.cli import build_parser, main
from jaxmesh.io import read_image, read_mask, write_mask, write_png
from jaxmesh.metrics import dice

#: (command, option) pairs exercised below.
COVERED = {
    "demo": {"--out", "--mni-slice"},  # the volume job itself: tests/test_volume.py
    "segment": {"--image", "--init-mask", "--out", "--reference", "--method", "--n-medial", "--model",
                "--training-masks", "--preset", "--k-ext", "--pixel-mm", "--anterior", "--slice", "--axis", "--rot90"},
    "train": {"--masks", "--out", "--n-medial", "--strict"},
    "batch": {"--images", "--init-masks", "--out", "--model", "--training-masks", "--preset", "--n-medial"},
    "mesh": {"--mask", "--n-medial", "--out", "--sampling", "--start"},
    "deform": {"--mesh", "--template", "--n-medial", "--length", "--width", "--op", "--compose", "--steps", "--dt",
               "--kv", "--ramp", "--out"},
    "bench": set(),  # its options are jaxmesh.bench.main's (--quick, --out, --skip-accuracy), run below
}


def _options(sub):
    return {s for a in sub._actions for s in a.option_strings if s.startswith("--") and s != "--help"}


def test_every_option_is_covered():
    parser = build_parser()
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
    for name, opts in COVERED.items():
        assert _options(subs[name]) == opts, (name, _options(subs[name]) ^ opts)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_options")
    img, ref, _ = data.load_mni_slice(0, resolution=2)
    other = data.load_mni_slice(3, resolution=2)[1]  # another slice's shape, never the reference
    init = jm.transform_mask(other, translation=(1.0, 1.0), angle=np.deg2rad(3.0), scale=0.95)
    write_png(d / "img.png", np.round(img * 65535).astype(np.uint16))
    write_mask(d / "init.png", init)
    write_mask(d / "ref.png", ref)
    (d / "train").mkdir()
    for x in (1, 2, 4, 5):
        write_mask(d / "train" / f"x{x}.png", data.load_mni_slice(x, resolution=2)[1])
    (d / "imgs").mkdir()
    (d / "inits").mkdir()
    for x in (0, 6):
        write_png(d / "imgs" / f"s{x}.png", np.round(data.load_mni_slice(x, resolution=2)[0] * 65535).astype(np.uint16))
        write_mask(d / "inits" / f"s{x}.png", init)
    return d, img, ref, init


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _meta(path):
    return json.loads((path / "mesh.json").read_text())["meta"]


def _x(path):
    return np.asarray(jm.load_mesh(path / "mesh.json").x)


def test_train_options(inputs, tmp_path, capsys):
    d, *_ = inputs
    code, out, _ = _run(capsys, "train", "--masks", d / "train", "--out", tmp_path / "m.npz", "--n-medial", 20)
    assert code == 0 and jm.load_model(tmp_path / "m.npz").n_medial == 20  # --masks, --out, --n-medial
    bad = tmp_path / "bad"
    bad.mkdir()
    for p in (d / "train").iterdir():
        (bad / p.name).write_bytes(p.read_bytes())
    write_mask(bad / "empty.png", np.zeros((94, 116), bool))
    code, _, err = _run(capsys, "train", "--masks", bad, "--out", tmp_path / "m2.npz")
    assert code == 0 and "skipped training mask empty.png" in err  # skipped without --strict
    code, _, err = _run(capsys, "train", "--masks", bad, "--out", tmp_path / "m3.npz", "--strict")
    assert code == 2 and not (tmp_path / "m3.npz").exists()  # --strict stops


def test_segment_options(inputs, tmp_path, capsys):
    d, img, ref, init = inputs
    base = ["segment", "--image", d / "img.png", "--init-mask", d / "init.png", "--pixel-mm", 2]
    # --image, --init-mask, --out, --pixel-mm: the fit ran in mm (its lengths converted), and wrote its files
    code, out, err = _run(capsys, *base, "--out", tmp_path / "a")
    assert "warning" not in err, err
    files = ["mask.png", "measures.json", "mesh.json", "overlay.png"]
    assert code == 0 and sorted(p.name for p in (tmp_path / "a").iterdir()) == files
    meta = _meta(tmp_path / "a")
    assert meta["pixel_mm"] == 2.0 and meta["method"] == "dynamic" and "Dice" not in out
    code, _, err = _run(capsys, "segment", "--image", d / "img.png", "--init-mask", d / "init.png",
                        "--out", tmp_path / "p1")
    # without --pixel-mm the slice's CC is half a CC's length at 1 mm: one warning line, naming the fix
    assert err.count("warning: init mask is") == 1 and "--pixel-mm" in err and len(err.strip().splitlines()) == 1, err
    assert _meta(tmp_path / "p1")["warnings"][0].startswith("init mask is")
    assert not np.allclose(_x(tmp_path / "a"), _x(tmp_path / "p1"))  # 1 mm lengths on a 2 mm slice: another fit
    # --reference: Dice and HD95, with HD95 in mm at the pixel size
    code, out, _ = _run(capsys, *base, "--out", tmp_path / "r", "--reference", d / "ref.png")
    px, mm = (float(v.split()[0]) for v in out.split("HD95 ")[1].split(" px (")[:2])
    assert "Dice" in out and mm == pytest.approx(2 * px, abs=0.011)
    assert dice(read_mask(tmp_path / "r" / "mask.png"), ref) >= 0.85
    # --anterior: the side is taken as given (and a wrong one changes the fit)
    code, out, _ = _run(capsys, *base, "--out", tmp_path / "l", "--anterior", "left")
    assert code == 0 and "anterior left (given)" in out and _meta(tmp_path / "l")["anterior_rule"] == "given"
    assert "anterior right (end thickness)" in _run(capsys, *base, "--out", tmp_path / "a2")[1]
    # --k-ext: the image force strength
    code, _, _ = _run(capsys, *base, "--out", tmp_path / "k", "--k-ext", 5)
    assert _meta(tmp_path / "k")["k_ext"] == 5.0 and not np.allclose(_x(tmp_path / "k"), _x(tmp_path / "a"))
    # --n-medial
    _run(capsys, *base, "--out", tmp_path / "n", "--n-medial", 20)
    assert jm.load_mesh(tmp_path / "n" / "mesh.json").n_nodes == 60
    # --method gradient, --preset fast
    code, _, _ = _run(capsys, *base, "--out", tmp_path / "g", "--method", "gradient")
    assert code == 0 and _meta(tmp_path / "g")["method"] == "gradient" and _meta(tmp_path / "g")["preset"] == "default"
    code, _, _ = _run(capsys, *base, "--out", tmp_path / "f", "--method", "gradient", "--preset", "fast")
    fast, default = _meta(tmp_path / "f"), _meta(tmp_path / "g")
    grid = {m["preset"]: next(st[1] for st in m["stages"] if st[0] == "pose grid") for m in (fast, default)}
    assert grid["fast"] < grid["default"]  # the fast preset's local pose grid
    # --training-masks (trained on the fly), --model (a file): the model-driven fit
    code, _, _ = _run(capsys, *base, "--out", tmp_path / "t", "--training-masks", d / "train")
    meta = _meta(tmp_path / "t")
    assert code == 0 and meta["method"] == "dynamic+model" and meta["model"].startswith("trained from")
    _run(capsys, "train", "--masks", d / "train", "--out", tmp_path / "model.npz")
    code, _, _ = _run(capsys, *base, "--out", tmp_path / "m", "--model", tmp_path / "model.npz")
    assert code == 0 and _meta(tmp_path / "m")["model"] == "model.npz"


def test_segment_volume_options(inputs, tmp_path, capsys):
    """--slice, --axis and --rot90 pick the slice of a NIfTI volume (and the mask files' slices)."""
    nib = pytest.importorskip("nibabel")
    d, img, ref, init = inputs
    rng = np.random.default_rng(0)
    vol = rng.uniform(0, 1, size=(4,) + np.rot90(img, -1).shape)
    vol[2] = np.rot90(img, -1)  # read back by --slice 2 --rot90 1
    nib.save(nib.Nifti1Image(vol, np.eye(4)), str(tmp_path / "v.nii.gz"))
    nib.save(nib.Nifti1Image(np.moveaxis(vol, 0, 2), np.eye(4)), str(tmp_path / "v2.nii.gz"))
    masks = {}
    for name, m in (("init", init), ("ref", ref)):
        mv = np.zeros(vol.shape, np.uint8)
        mv[2] = np.rot90(m, -1)
        nib.save(nib.Nifti1Image(mv, np.eye(4)), str(tmp_path / f"{name}.nii.gz"))
        masks[name] = tmp_path / f"{name}.nii.gz"
    common = ["segment", "--init-mask", masks["init"], "--reference", masks["ref"], "--pixel-mm", 2]
    code, out, _ = _run(capsys, *common, "--image", tmp_path / "v.nii.gz", "--slice", 2, "--out", tmp_path / "s2")
    assert code == 0 and dice(read_mask(tmp_path / "s2" / "mask.png"), ref) >= 0.85
    np.testing.assert_allclose(read_image(tmp_path / "v.nii.gz", slice_index=2), img, atol=1e-6)
    # --slice 1 reads another slice (noise): the reference of slice 1 is empty, an error
    code, _, err = _run(capsys, *common, "--image", tmp_path / "v.nii.gz", "--slice", 1, "--out", tmp_path / "s1")
    assert code == 2 and "empty" in err
    # --rot90 0: the slice is not turned, so it no longer has the masks' shape... which are turned alike
    np.testing.assert_allclose(read_image(tmp_path / "v.nii.gz", slice_index=2, rot90=0), np.rot90(img, -1))
    code, _, _ = _run(capsys, *common, "--image", tmp_path / "v.nii.gz", "--slice", 2, "--rot90", 0, "--out",
                      tmp_path / "r0")
    assert code == 0 and read_mask(tmp_path / "r0" / "mask.png").shape == np.rot90(img, -1).shape
    # --axis 2: the same slice stored along the last voxel axis
    code, _, err = _run(capsys, "segment", "--image", tmp_path / "v2.nii.gz", "--axis", 2, "--slice", 2,
                        "--init-mask", d / "init.png", "--pixel-mm", 2, "--out", tmp_path / "ax")
    assert code == 0, err
    np.testing.assert_array_equal(read_mask(tmp_path / "ax" / "mask.png"), read_mask(tmp_path / "s2" / "mask.png"))


def test_batch_options(inputs, tmp_path, capsys):
    d, *_ = inputs
    base = ["batch", "--images", d / "imgs", "--init-masks", d / "inits"]
    code, out, _ = _run(capsys, *base, "--out", tmp_path / "b", "--n-medial", 20)
    assert code == 0 and sorted(p.name for p in (tmp_path / "b").iterdir()) == ["s0", "s6"]
    assert jm.load_mesh(tmp_path / "b" / "s0" / "mesh.json").n_nodes == 60  # --n-medial is used
    code, _, _ = _run(capsys, *base, "--out", tmp_path / "f", "--preset", "fast")
    assert _meta(tmp_path / "f" / "s0")["preset"] == "fast"
    assert jm.load_mesh(tmp_path / "f" / "s0" / "mesh.json").n_nodes == 90
    code, _, _ = _run(capsys, *base, "--out", tmp_path / "t", "--training-masks", d / "train", "--preset", "fast")
    assert code == 0 and _meta(tmp_path / "t" / "s0")["model"].startswith("trained from")
    _run(capsys, "train", "--masks", d / "train", "--out", tmp_path / "model.npz", "--n-medial", 20)
    code, _, _ = _run(capsys, *base, "--out", tmp_path / "m", "--model", tmp_path / "model.npz", "--preset", "fast")
    assert code == 0 and jm.load_mesh(tmp_path / "m" / "s0" / "mesh.json").n_nodes == 60  # the model's n_medial
    code, _, err = _run(capsys, *base, "--out", tmp_path / "x", "--model", tmp_path / "model.npz", "--n-medial", 30)
    assert code == 2 and "does not match the model" in err


def test_mesh_options(inputs, tmp_path, capsys):
    d, img, ref, init = inputs
    code, _, _ = _run(capsys, "mesh", "--mask", d / "ref.png", "--out", tmp_path / "a", "--n-medial", 12)
    mesh = jm.load_mesh(tmp_path / "a" / "mesh.json")
    assert code == 0 and mesh.n_nodes == 36 and (tmp_path / "a" / "overlay.png").exists()
    _run(capsys, "mesh", "--mask", d / "ref.png", "--out", tmp_path / "c", "--n-medial", 12, "--sampling", "curvature")
    assert _meta(tmp_path / "c")["sampling"] == "curvature" and not np.allclose(_x(tmp_path / "c"), np.asarray(mesh.x))
    _run(capsys, "mesh", "--mask", d / "ref.png", "--out", tmp_path / "s", "--n-medial", 12, "--start", "min_col")
    xs = _x(tmp_path / "s")
    assert xs[0, 1] < xs[11, 1] and np.asarray(mesh.x)[0, 1] > np.asarray(mesh.x)[11, 1]  # medial[0] at min col


def test_deform_options(tmp_path, capsys):
    op = "bulge at=0.5 radius=30 amplitude=1.6"
    base = ["deform", "--op", op, "--steps", 300]
    code, _, _ = _run(capsys, *base, "--out", tmp_path / "r", "--n-medial", 9, "--length", 120, "--width", 30)
    r = jm.load_mesh(tmp_path / "r" / "mesh.json")
    assert code == 0 and r.n_nodes == 27 and (tmp_path / "r" / "deform.png").exists()
    _run(capsys, *base, "--out", tmp_path / "L", "--n-medial", 9, "--length", 160, "--width", 30)

    def medial_length(path):
        med = _x(path)[:9]
        return float(np.sum(np.linalg.norm(np.diff(med, axis=0), axis=1)))

    assert medial_length(tmp_path / "L") > medial_length(tmp_path / "r") + 30  # --length
    _run(capsys, *base, "--out", tmp_path / "w", "--n-medial", 9, "--length", 120, "--width", 20)
    assert not np.allclose(_x(tmp_path / "w"), np.asarray(r.x))  # --width
    _run(capsys, *base, "--out", tmp_path / "a", "--n-medial", 9, "--template", "arch")
    assert not np.allclose(_x(tmp_path / "a")[:, 0], _x(tmp_path / "a")[0, 0])  # an arch: rows vary along it
    _run(capsys, *base, "--out", tmp_path / "m", "--mesh", tmp_path / "r" / "mesh.json")
    assert jm.load_mesh(tmp_path / "m" / "mesh.json").n_nodes == 27  # --mesh: the given mesh deformed again
    runs = {}
    for name, extra in (("dt", ["--dt", 0.02]), ("kv", ["--kv", 2.0]), ("ramp", ["--ramp", 5.0]),
                        ("steps", ["--steps", 50]), ("two", ["--op", "bend at=0.4 radius=30 amplitude=1.3"]),
                        ("compose", ["--op", "bend at=0.4 radius=30 amplitude=1.3", "--compose"])):
        _run(capsys, "deform", "--op", op, "--steps", 300, "--n-medial", 9, *extra, "--out", tmp_path / name)
        runs[name] = _x(tmp_path / name)
    _run(capsys, *base, "--out", tmp_path / "r0", "--n-medial", 9)
    ref = _x(tmp_path / "r0")
    for name in ("dt", "kv", "ramp", "steps", "two"):
        assert not np.allclose(runs[name], ref, atol=1e-4), name
    assert not np.allclose(runs["compose"], runs["two"], atol=1e-4)  # composed vs one after the other
    assert _meta(tmp_path / "compose")["compose"] is True


def test_demo_and_bench_options(tmp_path, capsys, monkeypatch):
    code, out, _ = _run(capsys, "demo", "--mni-slice", "--out", tmp_path / "demo")
    assert code == 0 and (tmp_path / "demo" / "overlay.png").exists() and "Dice" in out
    import jaxmesh.bench as bench

    seen = {}
    monkeypatch.setattr(bench, "main", lambda argv: seen.setdefault("argv", argv) and 0)
    assert main(["bench", "--quick", "--out", str(tmp_path / "b"), "--skip-accuracy"]) == 0
    assert seen["argv"] == ["--quick", "--out", str(tmp_path / "b"), "--skip-accuracy"]  # passed on to bench.main
