"""dtd-infer: outputs, batch forms, the demo, and every bad input giving one line and no files."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from dtd_testing.onnx_models import write_model
from dtd_runtime.cli.infer import main
from dtd_runtime.errors import EXIT_CODES

skdata = pytest.importorskip("skimage.data")

F, B, DOFFS = 994.978, 0.193001, 31.086


@pytest.fixture(scope="module")
def moto(tmp_path_factory):
    """The motorcycle pair, cropped to keep the CLI tests quick, as PNG files."""
    d = tmp_path_factory.mktemp("moto")
    left, right, gt = skdata.stereo_motorcycle()
    left, right = left[100:300, 100:500], right[100:300, 100:500]
    for name, img in (("left.png", left), ("right.png", right)):
        cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tofile(d / name)
    return d, left, right


@pytest.fixture(autouse=True)
def no_model(monkeypatch, tmp_path):
    monkeypatch.delenv("DTD_MODEL", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "empty-cache"))


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_single_pair_all_outputs(moto, tmp_path, capsys):
    d, left, _ = moto
    out_dir = tmp_path / "out"
    code, out, err = _run(capsys, d / "left.png", d / "right.png", "--focal", F, "--baseline", B, "--doffs", DOFFS,
                          "--out-dir", out_dir, "--save", "npy,depth,png16,preview,mask,ply", "--num-disparities", 80)
    assert code == 0, err
    assert "using the SGM backend" in err and len(err.strip().splitlines()) == 1
    assert out.startswith("left.png: 400x200 sgm") and "depth" in out and len(out.strip().splitlines()) == 1
    names = sorted(p.name for p in out_dir.iterdir())
    assert names == ["left_depth.npy", "left_disparity.npy", "left_disparity.png", "left_mask.png",
                     "left_points.ply", "left_preview.png"]
    disp, depth = np.load(out_dir / "left_disparity.npy"), np.load(out_dir / "left_depth.npy")
    assert disp.shape == depth.shape == (200, 400) and disp.dtype == depth.dtype == np.float32
    png16 = cv2.imread(str(out_dir / "left_disparity.png"), cv2.IMREAD_UNCHANGED)
    assert png16.dtype == np.uint16 and png16.shape == (200, 400)
    np.testing.assert_allclose(png16[disp > 0] / 256.0, disp[disp > 0], atol=1 / 512)
    mask = cv2.imread(str(out_dir / "left_mask.png"), cv2.IMREAD_UNCHANGED)
    assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
    np.testing.assert_array_equal(mask > 0, disp > 0)
    preview = cv2.imread(str(out_dir / "left_preview.png"), cv2.IMREAD_UNCHANGED)
    assert preview.shape == (200, 400, 3) and preview.dtype == np.uint8
    valid = disp > 0
    np.testing.assert_allclose(depth[valid], F * B / (disp[valid] + DOFFS), rtol=1e-5)
    assert not depth[~valid].any()
    head = (out_dir / "left_points.ply").read_bytes().split(b"end_header\n")[0]
    assert f"element vertex {int(valid.sum())}".encode() in head and b"binary_little_endian" in head
    assert not [p for p in out_dir.iterdir() if p.name.startswith(".")]  # no temporaries left


@pytest.mark.parametrize("variant", ["gray", "rgba", "u16", "u16_gray", "jpeg"])
def test_valid_file_variants(moto, tmp_path, capsys, variant):
    _, left, right = moto
    folder = tmp_path / "dir with space ü"
    folder.mkdir()
    ext = ".jpg" if variant == "jpeg" else ".png"
    paths = []
    for name, img in (("l", left), ("r", right)):
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        conv = {"gray": cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), "rgba": cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA),
                "u16": bgr.astype(np.uint16) * 257, "u16_gray": cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 16,
                "jpeg": bgr}[variant]
        paths.append(folder / f"ïmage {name}{ext}")
        cv2.imencode(ext, conv)[1].tofile(paths[-1])
    out_dir = tmp_path / "out"
    code, out, err = _run(capsys, *paths, "--focal", F, "--baseline", B, "--out-dir", out_dir)
    assert code == 0, err
    disp = np.load(out_dir / "ïmage l_disparity.npy")
    assert disp.shape == (200, 400) and (disp > 0).mean() > 0.5


def test_demo(tmp_path, capsys):
    code, out, err = _run(capsys, "--demo", "--out-dir", tmp_path / "demo")
    assert code == 0, err
    lines = out.strip().splitlines()
    assert "EPE" in lines[-1] and "bad-3px" in lines[-1]
    epe = float(lines[-1].split("EPE ")[1].split()[0])
    assert epe < 1.5
    names = sorted(p.name for p in (tmp_path / "demo").iterdir())
    assert names == ["motorcycle_depth.npy", "motorcycle_disparity.npy", "motorcycle_disparity.png",
                     "motorcycle_mask.png", "motorcycle_preview.png"]
    assert np.load(tmp_path / "demo" / "motorcycle_depth.npy").shape == (500, 741)


def test_batch_folders_and_list(moto, tmp_path, capsys):
    d, left, right = moto
    lefts, rights = tmp_path / "L dir", tmp_path / "R dir"
    lefts.mkdir(), rights.mkdir()
    for i, name in enumerate(["a.png", "b ü.png"]):
        (lefts / name).write_bytes((d / "left.png").read_bytes())
        (rights / name).write_bytes((d / "right.png").read_bytes())
    (lefts / "c.png").write_bytes(b"not a png")  # fails: nothing of it written
    (rights / "c.png").write_bytes((d / "right.png").read_bytes())
    out_dir = tmp_path / "out"
    code, out, err = _run(capsys, lefts, rights, "--out-dir", out_dir, "--no-progress")
    assert code == EXIT_CODES["input"]
    assert len(out.strip().splitlines()) == 2
    assert "2 of 3 pairs done, 1 failed" in err and "c.png" in err
    stems = {p.name.split("_")[0] for p in out_dir.iterdir()}
    assert stems == {"a", "b ü"}
    assert not (out_dir / "a_depth.npy").exists()  # no calibration: disparity only
    lst = tmp_path / "pairs.txt"
    lst.write_text(f"# comment\n'L dir/a.png' 'R dir/a.png'\nL dir/b ü.png\tR dir/b ü.png\n")
    out2 = tmp_path / "out2"
    code, out, err = _run(capsys, "--pairs", lst, "--out-dir", out2, "--focal", F, "--baseline", B)
    assert code == 0, err
    assert len(list(out2.glob("*_depth.npy"))) == 2


def test_model_lookup_order(moto, tmp_path, capsys, monkeypatch):
    d, _, _ = moto
    model = write_model(tmp_path / "m.onnx", 48, 96, kind="constant", scale=3.0)
    monkeypatch.setenv("DTD_MODEL", str(model))
    code, out, err = _run(capsys, d / "left.png", d / "right.png", "--out-dir", tmp_path / "o1")
    assert code == 0, err
    assert " onnx " in out and not err
    np.testing.assert_allclose(np.load(tmp_path / "o1" / "left_disparity.npy"), 3.0 * 400 / 96, rtol=1e-5)
    code, out, err = _run(capsys, d / "left.png", d / "right.png", "--backend", "sgm", "--out-dir", tmp_path / "o2")
    assert code == 0 and " sgm " in out and not err  # forced: no fallback notice
    monkeypatch.setenv("DTD_MODEL", str(tmp_path / "gone.onnx"))
    code, out, err = _run(capsys, d / "left.png", d / "right.png", "--out-dir", tmp_path / "o3")
    assert code == EXIT_CODES["model"] and "gone.onnx" in err and not (tmp_path / "o3").exists()
    monkeypatch.delenv("DTD_MODEL")
    cache = tmp_path / "empty-cache" / "dtd-runtime" / "model.onnx"
    cache.parent.mkdir(parents=True)
    write_model(cache, 48, 96, kind="constant", scale=2.0)
    code, out, err = _run(capsys, d / "left.png", d / "right.png", "--out-dir", tmp_path / "o4")
    assert code == 0 and " onnx " in out


def _setup_bad(case: str, moto, tmp: Path) -> list:
    d, left, right = moto
    L, R = d / "left.png", d / "right.png"
    out = tmp / "out"
    png = (d / "left.png").read_bytes()
    calib = tmp / "calib.txt"

    def f(name: str, data: bytes) -> Path:
        (tmp / name).write_bytes(data)
        return tmp / name

    def img(name: str, a: np.ndarray) -> Path:
        cv2.imencode(".png", a)[1].tofile(tmp / name)
        return tmp / name

    table = {
        "missing left": [tmp / "nope.png", R],
        "empty left": [f("empty.png", b""), R],
        "truncated left": [f("trunc.png", png[: len(png) // 3]), R],
        "non-image left": [f("text.png", b"hello world\n" * 10), R],
        "huge header": [f("huge.png", png[:16] + (100000).to_bytes(4, "big") * 2 + png[24:]), R],
        "size mismatch": [L, img("small.png", np.zeros((150, 400, 3), np.uint8))],
        "too small for SGM": [img("s1.png", np.zeros((200, 100), np.uint8)), img("s2.png", np.zeros((200, 100), np.uint8))],
        "too small for model": [img("s3.png", np.zeros((40, 40), np.uint8)), img("s4.png", np.zeros((40, 40), np.uint8)),
                                "--model", write_model(tmp / "big.onnx", 480, 640)],
        "calib missing": [L, R, "--calib", tmp / "nocalib.txt"],
        "calib malformed": [L, R, "--calib", f("bad.yml", b"%YAML:1.0\nK1: [1, 2\n")],
        "calib unknown format": [L, R, "--calib", f("c.txt", b"just some words\n")],
        "calib zero focal": [L, R, "--calib", f("mb.txt", b"cam0=[0 0 1; 0 0 1; 0 0 1]\ncam1=[0 0 1; 0 0 1; 0 0 1]\nbaseline=100\n")],
        "calib negative baseline": [L, R, "--calib", f("mb2.txt", b"cam0=[500 0 1; 0 500 1; 0 0 1]\ncam1=[500 0 1; 0 500 1; 0 0 1]\nbaseline=-100\n")],
        "calib nan baseline": [L, R, "--calib", f("mb3.txt", b"cam0=[500 0 1; 0 500 1; 0 0 1]\ncam1=[500 0 1; 0 500 1; 0 0 1]\nbaseline=nan\n")],
        "focal zero": [L, R, "--focal", 0, "--baseline", 0.1],
        "focal negative": [L, R, "--focal", -500, "--baseline", 0.1],
        "focal inf": [L, R, "--focal", "inf", "--baseline", 0.1],
        "baseline zero": [L, R, "--focal", 500, "--baseline", 0],
        "baseline nan": [L, R, "--focal", 500, "--baseline", "nan"],
        "focal without baseline": [L, R, "--focal", 500],
        "model missing": [L, R, "--model", tmp / "none.onnx"],
        "model not onnx": [L, R, "--model", f("text.onnx", b"definitely not onnx")],
        "model truncated": [L, R, "--model", f("t.onnx", write_model(tmp / "ok.onnx").read_bytes()[:300])],
        "model without contract": [L, R, "--model", write_model(tmp / "nometa.onnx", metadata=None)],
        "out dir is a file": [L, R, "--out-dir", f("file.txt", b"x")],
        "out dir under a file": [L, R, "--out-dir", tmp / "file2.txt" / "sub"],
        "unknown save": [L, R, "--save", "npy,gif"],
        "unknown option": [L, R, "--frobnicate"],
        "no inputs": [],
    }
    args = table[case]
    if case == "out dir under a file":
        f("file2.txt", b"x")
    if "--out-dir" not in args:
        args = args + ["--out-dir", out]
    return args


EXPECT = {
    "missing left": "input", "empty left": "input", "truncated left": "input", "non-image left": "input",
    "huge header": "input", "size mismatch": "input", "too small for SGM": "input", "too small for model": "input",
    "calib missing": "calibration", "calib malformed": "calibration", "calib unknown format": "calibration",
    "calib zero focal": "calibration", "calib negative baseline": "calibration", "calib nan baseline": "calibration",
    "focal zero": "calibration", "focal negative": "calibration", "focal inf": "calibration",
    "baseline zero": "calibration", "baseline nan": "calibration", "focal without baseline": "usage",
    "model missing": "model", "model not onnx": "model", "model truncated": "model", "model without contract": "model",
    "out dir is a file": "output", "out dir under a file": "output", "unknown save": "usage",
    "unknown option": "usage", "no inputs": "usage",
}


@pytest.mark.parametrize("case", sorted(EXPECT))
def test_bad_input_one_line_no_files(case, moto, tmp_path, capsys):
    args = _setup_bad(case, moto, tmp_path)
    before = set(tmp_path.rglob("*"))
    code, out, err = _run(capsys, *args)
    assert code == EXIT_CODES[EXPECT[case]], err
    lines = [ln for ln in err.strip().splitlines() if "using the SGM backend" not in ln]
    assert len(lines) == 1 and lines[0].startswith("dtd-infer: error: "), err
    assert "Traceback" not in err and not out
    assert set(tmp_path.rglob("*")) == before  # nothing written, no output folder created


def test_debug_shows_traceback(tmp_path, capsys):
    code, _, err = _run(capsys, tmp_path / "a.png", tmp_path / "b.png", "--debug", "--out-dir", tmp_path)
    assert code == EXIT_CODES["input"] and "Traceback" in err


def test_failure_mid_write_leaves_nothing(moto, tmp_path, capsys, monkeypatch):
    d, _, _ = moto
    import dtd_runtime.io.files as dio

    real = dio.os.replace
    calls = []

    def flaky(src, dst):
        calls.append(dst)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(dio.os, "replace", flaky)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code, _, err = _run(capsys, d / "left.png", d / "right.png", "--out-dir", out_dir)
    assert code == EXIT_CODES["output"] and "No space left" in err
    assert list(out_dir.iterdir()) == []


def test_console_script_runs(moto, tmp_path):
    d, _, _ = moto
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path))
    env.pop("DTD_MODEL", None)
    proc = subprocess.run([sys.executable, "-m", "dtd_runtime.cli.infer", str(d / "left.png"), str(tmp_path / "x.png"),
                           "--out-dir", str(tmp_path)], capture_output=True, text=True, env=env, timeout=60)
    assert proc.returncode == EXIT_CODES["input"]
    assert proc.stderr.strip().splitlines()[-1].startswith("dtd-infer: error:")
