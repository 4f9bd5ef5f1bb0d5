"""KAIST MS2: the safe calib.npy reader, the dtd-eval layout (split, crop, units, bad files, SGM by hand),
``--paper``, and dtd-infer / dtd-batch on a sequence folder.

The fixture (:func:`dtd_testing.ms2.write_ms2`) is a ray-cast rectified pair: fx 600 px, baseline
0.3 m (stored as T_rgbR = -300 mm), planes at 3, 8 and 20 m, sparse GT (30 % of the pixels).
"""

from __future__ import annotations

import dataclasses
import io
import json
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.calibration.formats import load_calib_npy, read_ms2
from dtd_runtime.cli.eval import main as eval_main
from dtd_runtime.cli.infer import main as infer_main
from dtd_runtime.errors import EXIT_CODES, CalibrationError, UsageError
from dtd_runtime.evaluation import Method, discover, evaluate
from dtd_runtime.evaluation.metrics import METRIC_NAMES
from dtd_runtime.evaluation.paper import PAPER_TABLES_FILE, TABLES, published_table
from dtd_testing import ms2 as fixture
from tests.fixtures import SHARED

REPO = Path(__file__).resolve().parents[2]
FX, B = fixture.FX_PX, fixture.BASELINE_M
CROP = slice(48, 432)  # the centre 384 of 480 rows


@pytest.fixture(scope="module")
def ms2_root(tmp_path_factory) -> Path:
    """night_a (in test_night_list.txt) and day_b (only in all_list.txt), two frames each."""
    root = tmp_path_factory.mktemp("ms2")
    return fixture.write_ms2(root, splits={"test_night_list.txt": ["night_a"], "all_list.txt": ["night_a", "day_b"]})


@pytest.fixture()
def root_copy(ms2_root, tmp_path) -> Path:
    """A copy of the fixture a test may damage."""
    return Path(shutil.copytree(ms2_root, tmp_path / "ms2"))


def _gt(root: Path, seq: str, frame: str = "000000") -> np.ndarray:
    return cv2.imread(str(root / "proj_depth" / seq / "rgb" / "depth_filtered" / f"{frame}.png"), cv2.IMREAD_UNCHANGED) / 256.0


def _true_depth_predictions(folder: Path, sequences=("night_a", "day_b"), kind="depth", rows=slice(None)) -> Path:
    """<seq>/<id>_<kind>.npy of the rendered scene's true depth (or its disparity fx * B / Z), rows ``rows``."""
    _, _, depth = fixture.render_frame()
    values = depth if kind == "depth" else FX * B / depth
    for seq in sequences:
        (folder / seq).mkdir(parents=True, exist_ok=True)
        for frame in ("000000", "000001"):
            np.save(folder / seq / f"{frame}_{kind}.npy", values[rows].astype(np.float32))
    return folder


# --------------------------------------------------------------------------- the calib.npy reader


def test_a_calib_npy_round_trips_and_gives_metres(tmp_path):
    values = fixture.calib_dict()
    np.save(tmp_path / "calib.npy", values, allow_pickle=True)
    loaded = load_calib_npy(tmp_path / "calib.npy")
    assert sorted(loaded) == sorted(values)
    for key, arr in values.items():
        np.testing.assert_array_equal(loaded[key], arr)
    fields = read_ms2(tmp_path / "calib.npy")
    assert values["T_rgbR"][0] == -300.0  # millimetres in the file ...
    assert fields["baseline"] == pytest.approx(0.3, rel=1e-12)  # ... metres out: |T[0]| / 1000
    assert fields["fx"] == FX and fields["cx"] == values["K_rgbL"][0, 2] and fields["doffs"] == 0.0
    calib = StereoCalibration.from_file(tmp_path / "calib.npy")  # detected by content
    assert (calib.fx, calib.baseline) == (FX, pytest.approx(0.3, rel=1e-12))
    assert read_ms2(tmp_path / "calib.npy", "thr")["fx"] == pytest.approx(0.4 * FX)


def test_numpy_1_and_numpy_2_pickles_are_both_read(tmp_path):
    np.save(tmp_path / "native.npy", {"K_rgbL": np.eye(3)}, allow_pickle=True)
    native = (tmp_path / "native.npy").read_bytes()
    written = b"numpy._core.multiarray" if int(np.__version__.split(".")[0]) >= 2 else b"numpy.core.multiarray"
    assert written in native  # what this numpy writes
    arr = np.empty((), dtype=object)
    arr[()] = {"K_rgbL": np.arange(1.0, 10.0).reshape(3, 3), "T_rgbR": np.array([-250.0, 1.0, 0.5], np.float32),
               "scale": np.float64(2.5)}
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "|O", "fortran_order": False, "shape": ()})
    payload = pickle.dumps(arr, protocol=3)  # GLOBAL opcodes: the module is plain text
    for module in (b"numpy.core.multiarray", b"numpy._core.multiarray"):
        spelled = payload.replace(b"numpy._core.multiarray", module).replace(b"numpy.core.multiarray", module)
        assert spelled.count(module) >= 1
        (tmp_path / "c.npy").write_bytes(header.getvalue() + spelled)
        loaded = load_calib_npy(tmp_path / "c.npy")
        np.testing.assert_array_equal(loaded["K_rgbL"], np.arange(1.0, 10.0).reshape(3, 3))
        assert loaded["T_rgbR"].dtype == np.float32 and float(loaded["scale"]) == 2.5
        assert read_ms2(tmp_path / "c.npy")["baseline"] == pytest.approx(0.25)


class _Payload:
    """Unpickles to ``call(*args)``: what a crafted calib.npy would run."""

    def __init__(self, call, args):
        self.call, self.args = call, args

    def __reduce__(self):
        return self.call, self.args


@pytest.mark.parametrize("payload", ["open", "numpy.save", "nested"])
def test_a_calib_npy_with_code_is_refused_and_never_run(tmp_path, payload):
    marker = tmp_path / "marker.npy"
    evil = {"open": _Payload(open, (str(marker), "w")),
            "numpy.save": _Payload(np.save, (str(marker), np.zeros(1))),  # a numpy callable is no better
            "nested": np.array([_Payload(open, (str(marker), "w"))], dtype=object)}[payload]
    path = tmp_path / "calib.npy"
    np.save(path, {"K_rgbL": np.eye(3), "T_rgbR": evil}, allow_pickle=True)
    np.load(path, allow_pickle=True).item()  # what the official dataloader does: it runs the payload
    assert marker.exists()
    marker.unlink()
    with pytest.raises(CalibrationError) as err:
        load_calib_npy(path)
    message = str(err.value)
    assert str(path) in message and "is not allowed" in message and "\n" not in message
    with pytest.raises(CalibrationError):
        StereoCalibration.from_file(path)
    assert not marker.exists()


@pytest.mark.parametrize("content, message", [
    ({"K_rgbL": "not an array"}, "holds str, expected a numeric array"),
    ({"K_rgbL": np.array(["a", "b"], dtype=object)}, "array of object"),
    ({3: np.eye(3)}, "expected str keys"),
    ([np.eye(3)], "holds list, expected the dict"),
    ({"K_rgbL": np.zeros(5000)}, "more than any calibration matrix"),
])
def test_a_calib_npy_of_other_content_is_refused(tmp_path, content, message):
    wrapped = np.empty((), dtype=object)  # as np.save wraps a dict
    wrapped[()] = content
    np.save(tmp_path / "calib.npy", wrapped, allow_pickle=True)
    with pytest.raises(CalibrationError, match=message):
        load_calib_npy(tmp_path / "calib.npy")


def test_bad_calib_files_name_the_file(tmp_path):
    np.save(tmp_path / "plain.npy", np.eye(3))  # a numeric array, not the dict
    np.save(tmp_path / "calib.npy", fixture.calib_dict(), allow_pickle=True)
    full = (tmp_path / "calib.npy").read_bytes()
    (tmp_path / "trunc.npy").write_bytes(full[: len(full) // 2])
    np.save(tmp_path / "metres.npy", {**fixture.calib_dict(), "T_rgbR": np.array([-0.3, 0, 0])}, allow_pickle=True)
    np.save(tmp_path / "nokey.npy", {"K_nirL": np.eye(3)}, allow_pickle=True)
    for name, message in (("plain.npy", "expected the pickled dict"), ("trunc.npy", "truncated"),
                          ("metres.npy", "in millimetres"), ("nokey.npy", "no K_rgbL"),
                          ("missing.npy", "No such file")):
        with pytest.raises(CalibrationError, match=message) as err:
            read_ms2(tmp_path / name)
        assert name in str(err.value)


# --------------------------------------------------------------------------- dtd-eval: layout, split, units, crop


def test_the_layout_names_match_the_fixture(ms2_root):
    from dtd_runtime.io import ms2 as layout

    assert layout.is_root(ms2_root) and not layout.is_root(ms2_root / "sync_data")
    assert layout.is_sequence(ms2_root / "sync_data" / "night_a") and not layout.is_sequence(ms2_root)
    assert layout.gt_dir(ms2_root, "night_a").is_dir()
    assert (ms2_root / "sync_data" / "night_a" / layout.CALIB_FILE).is_file()


def test_the_default_split_is_test_night_list(ms2_root):
    dataset = discover(ms2_root)
    assert dataset.layout == "ms2"
    assert [c.name for c in dataset.cases] == ["night_a/000000", "night_a/000001"]
    case = dataset.cases[0]
    assert (case.focal_px, case.baseline_m, case.crop) == (FX, pytest.approx(0.3, rel=1e-12), (384, 640))
    both = discover(ms2_root, split_file="all_list.txt")  # a name in the root
    assert [c.name for c in both.cases] == ["night_a/000000", "night_a/000001", "day_b/000000", "day_b/000001"]
    assert len(discover(ms2_root, split_file=ms2_root / "all_list.txt").cases) == 4


def test_without_a_split_file_every_sequence_is_evaluated_and_said(root_copy, caplog):
    (root_copy / "test_night_list.txt").unlink()
    with caplog.at_level("WARNING"):
        dataset = discover(root_copy)
    assert sorted({c.name.split("/")[0] for c in dataset.cases}) == ["day_b", "night_a"]
    assert "no test_night_list.txt: evaluating every sequence in sync_data/ (2)" in caplog.text


def test_a_split_sequence_that_is_missing_or_a_path_is_skipped(root_copy):
    (root_copy / "s.txt").write_text("night_a\n# a comment\nnope\n\n../sync_data/day_b\n")
    dataset = discover(root_copy, split_file="s.txt")
    assert len(dataset.cases) == 2 and [n for n, _ in dataset.skipped] == ["nope", "../sync_data/day_b"]
    assert "not a sequence name" in dataset.skipped[1][1]
    with pytest.raises(Exception, match="no such file"):
        discover(root_copy, split_file="absent.txt")


def test_disparity_predictions_give_the_true_depth_with_the_baseline_in_metres(ms2_root, tmp_path):
    preds = _true_depth_predictions(tmp_path / "disp", kind="disparity")  # fx * B / Z with B = 0.3 m
    result = evaluate([Method.from_predictions(preds)], ms2_root)
    u = result.report.methods[0].unweighted
    assert u["abs_rel"] < 5e-4 and u["a1"] == 1.0  # only the GT's 1/256 m steps remain
    # by hand: the depth dtd-eval scored is 600 * 0.3 / d; with B read as 300 (mm) it would be 1000x, clipped to 50 m
    gt = _gt(ms2_root, "night_a")[CROP]
    mask = (gt > 1e-3) & (gt < 50)
    d = np.load(preds / "night_a" / "000000_disparity.npy")[CROP][mask].astype(np.float64)
    assert np.abs(FX * 0.3 / d - gt[mask]).max() < 1 / 256
    assert np.mean(np.abs(np.minimum(FX * 300 / d, 50) - gt[mask]) / gt[mask]) > 1


def test_the_crop_keeps_wrong_gt_rows_out_of_the_scores(root_copy, tmp_path):
    for seq in ("night_a", "day_b"):
        for frame in ("000000", "000001"):
            path = root_copy / "proj_depth" / seq / "rgb" / "depth_filtered" / f"{frame}.png"
            gt = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            gt[:48] = gt[432:] = 40 * 256  # 40 m everywhere in the 48 rows off the top and off the bottom: wrong
            cv2.imwrite(str(path), gt)
    full = _true_depth_predictions(tmp_path / "full")  # whole 480 x 640 frames, as dtd-infer writes them
    cropped = _true_depth_predictions(tmp_path / "cropped", rows=CROP)  # already 384 x 640
    dataset = discover(root_copy)
    scored = [evaluate([Method.from_predictions(p)], dataset).report.methods[0] for p in (full, cropped)]
    for m in scored:
        assert m.unweighted["abs_rel"] < 5e-4 and m.unweighted["a1"] == 1.0  # the wrong rows are not scored
    assert scored[0].unweighted == scored[1].unweighted
    uncropped = dataclasses.replace(dataset, cases=tuple(dataclasses.replace(c, crop=None) for c in dataset.cases))
    without = evaluate([Method.from_predictions(full)], uncropped).report.methods[0].unweighted
    # by hand: 96 of 480 rows at 40 m against true depths of 3-20 m, per image, then the mean
    _, _, depth = fixture.render_frame()
    expected = []
    for frame in ("000000", "000001"):
        gt = _gt(root_copy, "night_a", frame)
        mask = (gt > 1e-3) & (gt < 50)
        pred = depth[mask].astype(np.float32).astype(np.float64)
        expected.append(np.mean(np.abs(gt[mask] - pred) / gt[mask]))
    assert without["abs_rel"] == pytest.approx(np.mean(expected), rel=1e-9) and without["abs_rel"] > 0.05


def test_bad_frames_and_sequences_are_skipped_naming_the_file(root_copy, tmp_path, capsys):
    gt_dir = root_copy / "proj_depth" / "night_a" / "rgb" / "depth_filtered"
    data = (gt_dir / "000000.png").read_bytes()
    (gt_dir / "000000.png").write_bytes(data[: len(data) // 2])  # truncated: skipped when read
    (root_copy / "proj_depth" / "day_b" / "rgb" / "depth_filtered" / "000001.png").unlink()  # no GT: at discovery
    preds = _true_depth_predictions(tmp_path / "p")
    out = tmp_path / "r.json"
    assert eval_main(["--data", str(root_copy), "--split", "all_list.txt", "--pred", str(preds), "--json", str(out)]) == 0
    err = capsys.readouterr().err
    report = json.loads(out.read_text())
    assert report["images"] == 2 and [p["image"] for p in report["methods"][0]["per_image"]] == ["night_a/000001", "day_b/000000"]
    reasons = {s["image"]: s["reason"] for s in report["skipped"]}
    assert "truncated" in reasons["night_a/000000"] and str(gt_dir / "000000.png") in reasons["night_a/000000"]
    assert "no GT depth" in reasons["day_b/000001"] and "000001.png" in reasons["day_b/000001"]
    assert "skipping case night_a/000000" in err and "skipping case day_b/000001" in err


@pytest.mark.parametrize("damage", ["missing", "truncated", "malicious"])
def test_a_bad_calib_npy_skips_its_sequence_and_alone_is_an_input_error(root_copy, tmp_path, capsys, damage):
    calib = root_copy / "sync_data" / "day_b" / "calib.npy"
    marker = tmp_path / "marker"
    if damage == "missing":
        calib.unlink()
    elif damage == "truncated":
        calib.write_bytes(calib.read_bytes()[:100])
    else:
        np.save(calib, {"K_rgbL": _Payload(open, (str(marker), "w"))}, allow_pickle=True)
    preds = _true_depth_predictions(tmp_path / "p")
    out = tmp_path / "r.json"
    assert eval_main(["--data", str(root_copy), "--split", "all_list.txt", "--pred", str(preds), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["images"] == 2 and [s["image"] for s in report["skipped"]] == ["day_b"]
    assert str(calib) in report["skipped"][0]["reason"] and "its 2 frames skipped" in report["skipped"][0]["reason"]
    capsys.readouterr()
    (root_copy / "day.txt").write_text("day_b\n")
    assert eval_main(["--data", str(root_copy), "--split", "day.txt", "--pred", str(preds)]) == EXIT_CODES["input"]
    lines = capsys.readouterr().err.strip().splitlines()
    assert "no usable evaluation case found (ms2 layout)" in lines[-1] and str(calib) in lines[-1]
    assert not marker.exists()


def test_dtd_eval_sgm_matches_the_figures_computed_by_hand(ms2_root, tmp_path, capsys):
    from dtd_runtime.io import read_image
    from dtd_runtime.stereo import StereoDepth

    out = tmp_path / "r.json"
    assert eval_main(["--data", str(ms2_root), "--backend", "sgm", "--json", str(out), "--no-progress"]) == 0, capsys.readouterr().err
    got = json.loads(out.read_text())["methods"][0]
    engine = StereoDepth(backend="sgm", calibration=StereoCalibration.from_focal_baseline(FX, 0.3))
    per_image = []
    for frame in ("000000", "000001"):
        seq = ms2_root / "sync_data" / "night_a" / "rgb"
        left = read_image(seq / "img_left" / f"{frame}.png")[CROP]  # the centre 384 x 640
        right = read_image(seq / "img_right" / f"{frame}.png")[CROP]
        pred = engine.predict(left, right).depth.astype(np.float64)
        gt = _gt(ms2_root, "night_a", frame)[CROP]
        mask = (gt > 1e-3) & (gt < 50.0)
        g, p = gt[mask], pred[mask]
        p[~np.isfinite(p) | (p <= 0)] = 50.0  # invalid: infinitely far, clipped to 50 m
        p = np.clip(p, 1e-3, 50.0)
        ratio = np.maximum(g / p, p / g)
        per_image.append([np.mean(np.abs(g - p) / g), np.sqrt(np.mean((g - p) ** 2)), np.mean(ratio < 1.25),
                          np.mean(ratio < 1.25 ** 3)])
    expected = np.mean(per_image, axis=0)
    np.testing.assert_allclose([got["unweighted"][k] for k in ("abs_rel", "rmse", "a1", "a3")], expected, rtol=1e-9)
    assert got["images"] == 2 and 0.5 < got["coverage"] < 1.0


def test_the_authors_cx_override_changes_no_depth_only_points(ms2_root):
    from dtd_runtime.evaluation.ms2 import AUTHORS_CX_PX
    from dtd_runtime.io import point_cloud, read_image
    from dtd_runtime.stereo import StereoDepth

    fields = read_ms2(ms2_root / "sync_data" / "night_a" / "calib.npy")
    seq = ms2_root / "sync_data" / "night_a" / "rgb"
    pair = [read_image(seq / d / "000000.png")[CROP] for d in ("img_left", "img_right")]
    depths = [StereoDepth(backend="sgm", calibration=StereoCalibration(**{**fields, "cx": cx})).predict(*pair).depth
              for cx in (fields["cx"], AUTHORS_CX_PX)]
    np.testing.assert_array_equal(depths[0], depths[1])  # Z = fx * B / d: no cx in it
    points = [point_cloud(depths[0], fields["fx"], cx, fields["cy"])[0] for cx in (fields["cx"], AUTHORS_CX_PX)]
    shift = (fields["cx"] - AUTHORS_CX_PX) * points[0][:, 2] / fields["fx"]  # x = (u - cx) * Z / fx
    np.testing.assert_allclose(points[1][:, 0] - points[0][:, 0], shift, rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------- --paper


def test_the_published_columns_are_our_metric_names():
    assert TABLES == ("robotcar", "ms2")
    robotcar, ms2 = (published_table(t) for t in TABLES)
    assert robotcar.columns == METRIC_NAMES
    assert ms2.columns == ("abs_rel", "rmse", "a1", "a3")
    sgm_u = next(r for r in ms2.rows if r.metric == "U" and r.method == "SGM")
    assert sgm_u.values["abs_rel"] == 0.185 and sgm_u.values["a3"] == 0.968 and sgm_u.values["sq_rel"] is None
    assert [r.metric for r in robotcar.rows] == ["U"] * 5 + ["W"] * 5
    with pytest.raises(UsageError, match="expected one of robotcar, ms2"):
        published_table("kitti")


def test_the_package_carries_the_shared_tables():
    assert '"dtd_runtime.evaluation" = ["paper_tables.json"]' in (REPO / "pyproject.toml").read_text()
    shared = SHARED / "paper" / "dtd_icra2024_tables.json"
    if not shared.is_file():
        pytest.skip(f"no {shared} to compare with")
    assert json.loads(PAPER_TABLES_FILE.read_text()) == json.loads(shared.read_text())


def test_paper_ms2_prints_the_published_rows_apart_from_ours(ms2_root, tmp_path, capsys):
    preds = _true_depth_predictions(tmp_path / "dtd")
    out = tmp_path / "r.json"
    assert eval_main(["--data", str(ms2_root), "--pred", str(preds), "--paper", "ms2", "--json", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    ours = [i for i, line in enumerate(lines) if line.startswith(("U  dtd ", "W  dtd "))]
    head = next(i for i, line in enumerate(lines) if line.startswith("published: Table II"))
    published = [line for line in lines[head:] if line.startswith(("U ", "W "))]
    assert len(ours) == 2 and max(ours) < head
    assert len(published) == 10 and all("(published)" in line for line in published)
    sgm = next(line for line in published if line.startswith("U  SGM (published)")).split("|")
    assert sgm[1].split() == ["0.185", "-", "6.106", "-"] and sgm[2].split() == ["0.773", "-", "0.968"]
    assert "As printed in Vankadari et al., ICRA 2024, not computed here." in lines[head]
    assert not any(line.startswith("note:") for line in lines)  # the paper's settings
    report = json.loads(out.read_text())
    assert [m["method"] for m in report["methods"]] == ["dtd"]  # never mixed into ours
    table = report["published"]
    assert table["table"] == "ms2" and table["label"] == "published" and "@inproceedings" in table["bibtex"]
    row = table["rows"][0]
    assert row == {"metric": "U", "method": "SGM", "values": {"abs_rel": 0.185, "sq_rel": None, "rmse": 6.106,
                                                               "rmse_log": None, "a1": 0.773, "a2": None, "a3": 0.968}}


def test_paper_alone_and_with_other_settings(ms2_root, tmp_path, capsys):
    assert eval_main(["--paper", "robotcar"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("published: Table I") and out.count("(published)") == 10 and "dtd-eval:" not in out
    assert eval_main(["--paper", "ms2", "--json", str(tmp_path / "r.json")]) == EXIT_CODES["usage"]
    assert not (tmp_path / "r.json").exists()
    capsys.readouterr()
    preds = _true_depth_predictions(tmp_path / "dtd")
    assert eval_main(["--data", str(ms2_root), "--pred", str(preds), "--paper", "ms2", "--max-depth", "40"]) == 0
    assert "note: this run's max_depth 40 differ from the paper's" in capsys.readouterr().out


# --------------------------------------------------------------------------- dtd-infer / dtd-batch on a sequence


@pytest.fixture()
def no_model(monkeypatch, tmp_path):
    monkeypatch.delenv("DTD_MODEL", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "empty-cache"))


def test_dtd_infer_runs_a_sequence_folder_with_its_calib_npy(ms2_root, tmp_path, capsys, no_model):
    seq = ms2_root / "sync_data" / "night_a"
    out = tmp_path / "out"
    assert infer_main([str(seq), "--backend", "sgm", "--out-dir", str(out), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert f"calibration from {seq / 'calib.npy'}: fx 600 px, baseline 0.3 m" in captured.err
    assert captured.out.count("640x480") == 2  # the whole frame: dtd-infer does not crop
    for frame in ("000000", "000001"):
        disp, depth = np.load(out / f"{frame}_disparity.npy"), np.load(out / f"{frame}_depth.npy")
        valid = disp > 0
        assert disp.shape == (480, 640) and valid.mean() > 0.5
        np.testing.assert_allclose(depth[valid], FX * 0.3 / disp[valid], rtol=1e-5)
    assert infer_main([str(seq), "--backend", "sgm", "--focal", "100", "--baseline", "1", "--out-dir", str(tmp_path / "o2"),
                       "--no-progress", "--save", "npy,depth"]) == 0  # the options win over calib.npy
    disp, depth = np.load(tmp_path / "o2" / "000000_disparity.npy"), np.load(tmp_path / "o2" / "000000_depth.npy")
    np.testing.assert_allclose(depth[disp > 0], 100.0 / disp[disp > 0], rtol=1e-5)
    assert "calibration from" not in capsys.readouterr().err


@pytest.mark.parametrize("damage, code, message", [
    ("missing", "calibration", "calib.npy: no such file"),
    ("malicious", "calibration", "is not allowed"),
    ("not_a_sequence", "usage", "is not an MS2 sequence folder"),
])
def test_dtd_infer_on_a_bad_sequence_is_one_line(root_copy, tmp_path, capsys, no_model, damage, code, message):
    seq = root_copy / "sync_data" / "night_a"
    marker = tmp_path / "marker"
    if damage == "missing":
        (seq / "calib.npy").unlink()
    elif damage == "malicious":
        np.save(seq / "calib.npy", {"K_rgbL": _Payload(open, (str(marker), "w"))}, allow_pickle=True)
    else:
        seq = seq / "rgb"
    out = tmp_path / "out"
    assert infer_main([str(seq), "--backend", "sgm", "--out-dir", str(out)]) == EXIT_CODES[code]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0]
    assert damage == "not_a_sequence" or str(seq / "calib.npy") in err[0]
    assert not out.exists() and not marker.exists()


def test_dtd_batch_plans_a_sequence_and_its_calibration(ms2_root, tmp_path, capsys):
    from dtd_runtime.batch import BatchInput, expand, parse_inputs_file
    from dtd_runtime.cli import batch, infer

    seq_a, seq_b = ms2_root / "sync_data" / "night_a", ms2_root / "sync_data" / "day_b"
    lst = tmp_path / "inputs.txt"
    lst.write_text(f"{seq_a}\n{seq_b}\n")
    inputs = parse_inputs_file(lst)
    assert inputs == [BatchInput(left=str(seq_a)), BatchInput(left=str(seq_b))]
    plan = expand(inputs, tmp_path / "out", subfolders=True)
    assert [(Path(t.left).parent.name, Path(t.right).parent.name, t.stem) for t in plan.pairs] == \
        [("img_left", "img_right", "000000"), ("img_left", "img_right", "000001")] * 2
    args = batch.build_parser().parse_args(["--inputs", str(lst), "--out-dir", str(tmp_path / "out")])
    calib = infer.calibration_from_args(args, [(i.left, i.right) for i in inputs], prog="dtd-batch")
    assert (calib.fx, calib.baseline) == (FX, pytest.approx(0.3))
    assert "dtd-batch: calibration from" in capsys.readouterr().err
    with pytest.raises(UsageError, match="some inputs are MS2 sequence folders"):
        infer.calibration_from_args(args, [(str(seq_a), None), (str(seq_a / "rgb" / "img_left"), str(seq_a / "rgb" / "img_right"))])


def test_dtd_batch_refuses_sequences_with_different_calibrations(root_copy):
    from dtd_runtime.cli import infer

    seqs = [root_copy / "sync_data" / s for s in ("night_a", "day_b")]
    np.save(seqs[1] / "calib.npy", fixture.calib_dict(baseline_m=0.25), allow_pickle=True)
    args = infer.build_parser().parse_args([])
    with pytest.raises(UsageError, match="differ; one run has one calibration"):
        infer.calibration_from_args(args, [(str(s), None) for s in seqs])


def test_dtd_batch_on_a_sequence_writes_dtd_infers_bytes(ms2_root, tmp_path, capsys, no_model):
    pytest.importorskip("ray")
    import ray

    from dtd_runtime.batch.run import init_ray
    from dtd_runtime.cli.batch import main as batch_main

    seq = ms2_root / "sync_data" / "night_a"
    common = [str(seq), "--backend", "sgm", "--save", "npy,depth", "--no-progress"]
    assert infer_main([*common, "--out-dir", str(tmp_path / "infer")]) == 0
    init_ray(None, num_cpus=3)
    try:
        assert batch_main([*common, "--out-dir", str(tmp_path / "batch"), "--threads", "1"]) == 0
    finally:
        ray.shutdown()
    names = sorted(p.name for p in (tmp_path / "infer").iterdir())
    assert names == ["000000_depth.npy", "000000_disparity.npy", "000001_depth.npy", "000001_disparity.npy"]
    for name in names:
        assert (tmp_path / "batch" / name).read_bytes() == (tmp_path / "infer" / name).read_bytes()
    assert "2 pairs done, 0 failed" in capsys.readouterr().out
