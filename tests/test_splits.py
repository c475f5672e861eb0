"""The evaluation's declaration (experiments/splits.py): dev and test are disjoint, a start never reads the
case's reference, shape models train on dev references only, and a real subject joins test with one line."""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxmesh as jm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import splits  # noqa: E402


@pytest.fixture(scope="module")
def quick():
    return splits.cases("dev", quick=True), splits.cases("test", quick=True)


def test_dev_and_test_are_disjoint():
    assert not set(splits.DEV_MNI) & set(splits.TEST_MNI)
    assert not set(splits.DEV_MNI_2MM) & set(splits.TEST_MNI_2MM)
    assert not set(splits.DEV_PHANTOMS) & set(splits.TEST_PHANTOMS)
    train = {int(s) for s in np.random.SeedSequence(splits.TRAIN_PHANTOM_SEED).generate_state(splits.N_TRAIN_PHANTOMS)}
    assert not train & set(splits.TEST_PHANTOMS) and splits.TEMPLATE_SLICE in splits.DEV_MNI


def test_a_start_never_reads_the_reference(quick):
    for case in quick[0] + quick[1]:
        scrambled = dataclasses.replace(case, reference=np.random.default_rng(0).random(case.reference.shape) > 0.5)
        for start in splits.STARTS:
            np.testing.assert_array_equal(splits.start_mask(case, start), splits.start_mask(scrambled, start))
            assert not np.array_equal(splits.start_mask(case, start), case.reference)


def test_models_train_on_dev_references_only(quick):
    import jaxmesh as jm

    test_refs = [c.reference for c in quick[1]]
    for case in quick[0] + quick[1]:
        for m in splits.training_masks(case.model_key):
            assert not any(m.shape == r.shape and np.array_equal(m, r) for r in test_refs + [case.reference])
    assert isinstance(splits.model_for(quick[1][0]), jm.ShapeModel)


def test_a_mirrored_case_is_the_mirror_image(quick):
    dev = {c.name: c for c in quick[0]}
    a, b = dev["MNI x=0 1mm none"], dev["MNI x=0 1mm mirror"]
    np.testing.assert_array_equal(b.reference, a.reference[:, ::-1])
    np.testing.assert_array_equal(b.template, a.template[:, ::-1])  # the frame, and the start with it


def test_one_line_adds_a_test_case(monkeypatch):
    from jaxmesh import data

    img, ref, _ = data.load_mni_slice(4)
    monkeypatch.setattr(splits, "EXTRA_TEST", [("subject", img, ref, 1.0)])
    extra = [c for c in splits.test_split() if c.name == "subject"]
    assert len(extra) == 1 and extra[0].split == "test" and extra[0].model_key == ("all",)
    start = splits.start_mask(extra[0], "near")
    assert start.shape == img.shape and start.any() and not np.array_equal(start, ref)


def test_targets_table_passes_and_fails_on_the_numbers():
    import cc_segmentation as cs

    def rows(method, dice, seconds=0.2):
        return [dict(split="test", method=method, start=s, dice=d, seconds=seconds) for s in ("near", "far")
                for d in dice]

    good = rows("dynamic", [0.95, 0.94]) + rows("dynamic + model", [0.95, 0.95]) + rows("gradient", [0.93, 0.92]) \
        + rows("gradient + model", [0.96, 0.95])
    _, res = cs.targets(good)
    assert all(r["ok"] for r in res)
    bad = rows("dynamic", [0.95, 0.79]) + rows("dynamic + model", [0.90, 0.90]) + rows("gradient", [0.93, 0.92]) \
        + rows("gradient + model", [0.96, 0.95])
    _, res = cs.targets(bad)
    ok = {r["target"]: r["ok"] for r in res}
    assert not ok["dynamic default, near starts: mean Dice >= 0.93"]  # a case below 0.80
    assert not ok["dynamic default, far starts: mean Dice >= 0.90"]
    assert ok["dynamic + model no worse than without (near and far)"]  # 0.90 against 0.87
    assert ok["gradient without a model, near and far: mean Dice >= 0.90"]
    slow = good[:4] + [dict(r, seconds=0.3) for r in good[4:8]] + good[8:]  # dynamic + model at 0.3 s
    _, res = cs.targets(slow)
    ok = {r["target"]: r["ok"] for r in res}
    assert ok[f"dynamic: median s per slice <= {cs.TIME_TARGET_S} after compilation (near and far)"]
    assert not ok[f"dynamic + model: median s per slice <= {cs.TIME_TARGET_S} after compilation (near and far)"]
    # repeated fits: a fit's time is its fastest run; the first runs' median is reported beside it
    noisy = [dict(r, seconds=0.2, runs=[0.3, 0.2, 0.24]) for r in good]
    tab, res = cs.targets(noisy)
    timed = [r for r in res if "median_s" in r]
    assert len(timed) == 4 and all(r["ok"] and r["median_s"] == 0.2 for r in timed)
    assert all(r["median_first_s"] == 0.3 and r["repeats"] == 3 for r in timed)
    assert "fastest of 3 (first runs 0.300 s" in tab


def test_a_table_with_other_fit_defaults_is_marked_stale(tmp_path):
    import update_docs

    now = splits.fit_defaults()
    assert now["dynamic"]["sigmas"] == list(jm.DynamicConfig().energy.sigmas)
    rec = tmp_path / "speed_accuracy.json"
    rec.write_text(json.dumps(dict(rows=[], defaults=now)))
    assert update_docs._stale_defaults(rec, now) == ""
    then = json.loads(json.dumps(now))
    then["dynamic"]["relax_rounds"] = now["dynamic"]["relax_rounds"] + 1
    rec.write_text(json.dumps(dict(rows=[], defaults=then)))
    line = update_docs._stale_defaults(rec, now)
    assert line.startswith("**Stale:**") and "dynamic.relax_rounds" in line and "sigmas" not in line
    assert "speed_accuracy.py" in line
    rec.write_text(json.dumps(dict(rows=[])))  # a run that did not record them
    line = update_docs._stale_defaults(rec, now, "speed_dynamic.py")
    assert line.startswith("**Stale:**") and "experiments/speed_dynamic.py" in line


def test_the_dev_probes_are_dev_and_in_no_other_split():
    test_seeds = set(splits.TEST_PHANTOMS)
    for seeds in (splits.PROBE_PHANTOMS, splits.PROBE2_PHANTOMS):
        assert not test_seeds & set(seeds) and not set(splits.DEV_PHANTOMS) & set(seeds)
    assert not set(splits.PROBE_PHANTOMS) & set(splits.PROBE2_PHANTOMS)
    with pytest.raises(ValueError, match="which=3 is not a warp probe"):
        splits.warp_probe(3)
    thick = splits.thick_probe()
    assert len(thick) == 40 * len(splits.THICK_SPLENIA) and len({c.name for c in thick}) == len(thick)
    assert all(c.split == "dev" and c.perturbation == "warp" for c in thick)
    # the same seed's reference grows with the splenium thickness it was given
    by_t = [next(c for c in thick if c.name.startswith(f"phantom 132 splenium {t:g} px")) for t in splits.THICK_SPLENIA]
    assert by_t[0].reference.sum() < by_t[1].reference.sum()


def test_dev_probe_fits_dev_cases_under_overrides_and_refuses_test(tmp_path, capsys):
    """experiments/dev_probe.py: its overrides reach the fit, its record is whole, and a test case is refused."""
    import dev_probe

    out = tmp_path / "probe.json"
    args = ["--set", "thick", "--limit", "1", "--override", "relax_k_reg=0.8", "--override", "sigmas=[3.5, 2, 1]"]
    assert dev_probe.main(args + ["--out", str(out)]) == 0
    rec = json.loads(out.read_text())
    assert rec["overrides"] == {"relax_k_reg": 0.8, "sigmas": [3.5, 2, 1]} and rec["set"] == "thick"
    first = splits.thick_probe()[0].name
    assert [(r["case"], r["start"]) for r in rec["rows"]] == [(first, "near"), (first, "far")]
    s = rec["summary"]
    assert s["n"] == 2 and 0.5 < s["worst"] <= s["mean"] <= 1 and s["mni_mean"] is None
    assert capsys.readouterr().out.startswith("thick dynamic {'relax_k_reg': 0.8, 'sigmas': (3.5, 2, 1)} mean ")
    # the override reached the fit: the same case fits differently without it
    base = dev_probe.run(splits.thick_probe()[:1])[0]
    assert [r["area"] for r in rec["rows"]] != [r["area"] for r in base]
    # side by side: the overrides' fits and the defaults' alternate, and each matches its own separate run
    rows, both = dev_probe.run(splits.thick_probe()[:1], overrides=dict(relax_k_reg=0.8), against_defaults=True)
    assert [r["area"] for r in rows if "config" not in r] == [r["area"] for r in rec["rows"]]
    assert [r["area"] for r in rows if r.get("config") == "defaults"] == [r["area"] for r in base]
    assert both["defaults"]["n"] == 2 and both["time_ratio"] > 0 and both["mean"] == s["mean"]
    with pytest.raises(SystemExit):
        dev_probe.main(["--set", "thick", "--override", "relax_kreg=0.8"])
    assert "expected NAME=VALUE with NAME an option of DynamicConfig" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        dev_probe.main(["--set", "thick", "--override", "sigmas=(3, 2)"])
    assert "is not JSON" in capsys.readouterr().err
    test_case = splits.test_split(quick=True)[0]
    with pytest.raises(ValueError, match=r"is test: a probe tunes on dev cases only"):
        dev_probe.run([test_case])


def test_speed_accuracy_picks_only_configurations_that_fit_every_image(tmp_path):
    import speed_accuracy as sa

    def row(config, dice, seconds, skipped=()):
        return dict(config=config, method="gradient", n_medial=30, dtype="float32", model=True, mean_dice=dice,
                    near_dice=dice, far_dice=dice, min_dice=dice - 0.05, hd95_px=1.0, seconds=seconds,
                    residual=1e-3, residual_kind="force", unconverged=0, skipped=list(skipped))

    rows = [row("full", 0.950, 0.10), row("fine mesh", 0.960, 0.09, skipped=["a", "b"]), row("slow", 0.955, 0.30)]
    sa.report(rows, tmp_path, "test", False, 3)
    md = (tmp_path / "speed_accuracy.md").read_text()
    assert "Recommended (most accurate with every case >= 0.80 within 0.25 s, on test): **full**" in md
    assert "Fastest with every case >= 0.80: **full**" in md
    assert "Pareto front: full, slow." in md  # the skipping configuration is in the table, not on the front
    assert "| fine mesh |" in md
    assert json.loads((tmp_path / "speed_accuracy.json").read_text())["recommended"] == "full"
