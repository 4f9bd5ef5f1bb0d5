"""Bad inputs not covered elsewhere, each with the error class, exit code and message it gets.

The README table "Bad inputs and what they get" lists these rows together with the cases tested
in test_infer_cli.py, test_stereo.py, test_image.py, test_calibration.py, test_gt.py,
test_eval_cli.py, test_fuzz.py and tests/export/ (referenced there by test name).
"""

from __future__ import annotations

import io
import os
import pickle
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from dtd_testing.onnx_models import contract_metadata, with_external_data, write_model
from dtd_runtime import __version__
from dtd_runtime.bench.latency import synthetic_pair
from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.cli.infer import main as infer_main
from dtd_runtime.errors import (EXIT_CODES, CalibrationError, DTDError, InputError, ModelError, OutputError,
                                UsageError)
from dtd_runtime.io.gt import decode_gt, read_gt
from dtd_runtime.io.image import decode_image, read_image, to_float_rgb
from dtd_runtime.io.files import read_pfm
from dtd_runtime.backends.onnxruntime import OnnxBackend
from dtd_runtime.sgm import SGMParams
from dtd_runtime.stereo import StereoDepth

LEFT, RIGHT = synthetic_pair(200, 64, disparity=6.0)


@pytest.fixture(autouse=True)
def no_model(monkeypatch, tmp_path):
    monkeypatch.delenv("DTD_MODEL", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "empty-cache"))


def _infer(capsys, *argv) -> tuple[int, str, str]:
    code = infer_main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _one_error_line(err: str, prog: str = "dtd-infer") -> str:
    lines = [ln for ln in err.strip().splitlines() if "using the SGM backend" not in ln]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: ") and "Traceback" not in err, err
    return lines[0]


def _png_header(width: int, height: int, bit_depth: int = 8, color: int = 2) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk + b"\0\0\0\0IEND\xaeB`\x82"


def _tiff_header(width: int, height: int) -> bytes:
    entries = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, 8), (259, 3, 1, 1), (262, 3, 1, 1)]
    ifd = struct.pack("<H", len(entries)) + b"".join(struct.pack("<HHII", *e) for e in entries) + b"\0\0\0\0"
    return b"II*\0" + struct.pack("<I", 8) + ifd + b"\0" * 64


def _webp_vp8x_header(width: int, height: int) -> bytes:
    body = b"\0\0\0\0" + (width - 1).to_bytes(3, "little") + (height - 1).to_bytes(3, "little")
    return b"RIFF" + struct.pack("<I", 4 + 8 + len(body)) + b"WEBP" + b"VP8X" + struct.pack("<I", len(body)) + body


def _npy_header(shape: tuple[int, ...]) -> bytes:
    header = repr({"descr": "<f4", "fortran_order": False, "shape": shape}).encode()
    header += b" " * (117 - len(header)) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header


# ---------------------------------------------------------------- image and GT files (library)
IMAGE_FILES = {
    "PNG header announcing 100,000 x 100,000": (_png_header(100_000, 100_000), "100000x100000 pixels exceeds"),
    "TIFF header announcing 100,000 x 100,000": (_tiff_header(100_000, 100_000), "100000x100000 pixels exceeds"),
    "WebP header announcing 16,384 x 16,384": (_webp_vp8x_header(16384, 16384), "16384x16384 pixels exceeds"),
    "TIFF without size tags": (b"II*\0" + struct.pack("<I", 8) + b"\0\0" + b"\0" * 8, "TIFF header is truncated"),
    "JPEG 2000 (unsupported format)": (b"\0\0\0\x0cjP  \r\n\x87\n" + b"\0" * 64, "supported format"),
    "OpenEXR (unsupported format)": (b"\x76\x2f\x31\x01" + b"\0" * 64, "supported format"),
    "PFM given as an image": (b"Pf\n4 4\n-1\n" + b"\0" * 64, "supported format"),
    "GIF (unsupported format)": (b"GIF89a" + b"\0" * 64, "supported format"),
}


@pytest.mark.parametrize("case", sorted(IMAGE_FILES))
def test_image_files_refused_before_decoding(case, tmp_path):
    data, match = IMAGE_FILES[case]
    path = tmp_path / "img.bin"
    path.write_bytes(data)
    with pytest.raises(InputError, match=match) as info:
        read_image(path)
    assert "\n" not in str(info.value)


def test_float_tiff_file_is_refused(tmp_path, capsys):
    path = tmp_path / "f.tif"
    assert cv2.imwrite(str(path), np.full((64, 200), 0.5, np.float32))
    with pytest.raises(InputError, match="float32 images are not supported"):
        read_image(path)
    code, out, err = _infer(capsys, path, path, "--out-dir", tmp_path / "out")
    assert code == EXIT_CODES["input"] and "not supported" in _one_error_line(err) and not (tmp_path / "out").exists()


@pytest.mark.parametrize("encoding, data", [
    ("npy_depth", _npy_header((100_000, 100_000))),
    ("npy_depth", _npy_header((2, 3)) + b"\0" * 8),  # 24 bytes announced, 8 given
    ("png_u16_div256", _png_header(100_000, 100_000, 16, 0)),
])
def test_gt_headers_checked_before_allocating(encoding, data):
    with pytest.raises(InputError, match="exceeds the limit|truncated"):
        decode_gt(data, encoding)


def test_npz_member_header_checked_before_allocating():
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as archive:
        archive.writestr("arr_0.npy", _npy_header((100_000, 100_000)))
    with pytest.raises(InputError, match="exceeds the limit"):
        decode_gt(buf.getvalue(), "npz_skimage")


@pytest.mark.parametrize("which", ["--pred", "--gt"])
def test_eval_npy_header_announcing_more_than_the_file_holds(which, tmp_path, capsys):
    from dtd_runtime.cli.eval import main as eval_main

    files = {"--pred": tmp_path / "p.npy", "--gt": tmp_path / "g.npy"}
    np.save(files["--pred"], np.ones((2, 8, 8), np.float32))
    np.save(files["--gt"], np.ones((2, 8, 8), np.float32))
    files[which].write_bytes(_npy_header((30_000, 30_000)))  # 3.6 GB announced in 128 bytes
    code = eval_main(["--pred", str(files["--pred"]), "--gt", str(files["--gt"])])
    line = _one_error_line(capsys.readouterr().err, "dtd-eval")
    assert code == EXIT_CODES["input"] and ("truncated" in line or "mmap length" in line), line


@pytest.mark.parametrize("reader, error", [
    (read_image, InputError), (read_pfm, InputError), (read_gt, InputError),
    (StereoCalibration.from_file, CalibrationError), (OnnxBackend, ModelError),
])
@pytest.mark.parametrize("path", ["bad\0path.png", None, 42])
def test_paths_that_are_not_paths(reader, error, path):
    with pytest.raises(error, match="NUL byte|expected a file path"):
        reader(path)


def test_calibration_matrix_announcing_huge_size_is_refused(tmp_path):
    path = tmp_path / "calib.yml"
    path.write_text("%YAML:1.0\n---\nK1: !!opencv-matrix\n   rows: 100000\n   cols: 100000\n   dt: d\n"
                    "   data: [ 1. ]\n")
    with pytest.raises(CalibrationError, match="100000x100000"):
        StereoCalibration.from_file(path)


# ---------------------------------------------------------------- StereoDepth
@pytest.mark.parametrize("kwargs, match", [
    (dict(backend="sgm", calibration={"fx": 700, "baseline": 0.5}), "calibration must be"),
    (dict(backend="sgm", sgm_params={"num_disparities": 64}), "sgm_params must be"),
    (dict(backend="sgm", threads="2"), "threads"),
    (dict(backend="sgm", threads=0), "threads"),
    (dict(backend="sgm", max_pixels=0), "max_pixels"),
    (dict(backend="sgm", crop_bottom="0.2"), "crop_bottom"),
    (dict(backend="sgm", crop_bottom=float("nan")), "crop_bottom"),
    (dict(backend="sgm", bits=8.0), "bits"),
    (dict(model=5), "model must be a path"),
])
def test_stereo_depth_bad_argument_types(kwargs, match):
    with pytest.raises(UsageError, match=match):
        StereoDepth(**kwargs)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.float16])
def test_non_finite_float_images(value, dtype):
    """One bad pixel is enough; the error says which image."""
    left = LEFT.astype(dtype) / 255
    left[10, 20, 1] = value
    with pytest.raises(InputError, match="left image: float image contains NaN or inf"):
        StereoDepth(backend="sgm").predict(left, RIGHT.astype(dtype) / 255)


@pytest.mark.parametrize("bits", [10, 12])
def test_16_bit_image_beyond_8_bits_is_valid_and_scaled_by_its_bit_range(bits, tmp_path, capsys):
    """uint16 with values above 255 is a valid 10/12-bit image: normalised by 2**bits - 1, not by 65535."""
    scale = ((1 << bits) - 1) / 255
    left16, right16 = (np.round(im * scale).astype(np.uint16) for im in (LEFT, RIGHT))
    assert left16.max() > 255
    np.testing.assert_allclose(to_float_rgb(left16), LEFT / 255, atol=0.6 / ((1 << bits) - 1))
    engine = StereoDepth(backend="sgm", sgm_params=SGMParams(num_disparities=16))
    ref, res = engine.predict(LEFT, RIGHT), engine.predict(left16, right16)
    assert (res.disparity == ref.disparity).mean() > 0.98 and res.mask.mean() > 0.5
    for name, img in (("l.png", left16), ("r.png", right16)):
        cv2.imwrite(str(tmp_path / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    code, out, err = _infer(capsys, tmp_path / "l.png", tmp_path / "r.png", "--num-disparities", 16,
                            "--out-dir", tmp_path / "out", "--save", "npy")
    assert code == 0, err
    disp = np.load(tmp_path / "out" / "l_disparity.npy")
    assert (disp == ref.disparity).mean() > 0.98


# ---------------------------------------------------------------- models
def test_incompatible_package_version_names_both_versions(tmp_path, capsys):
    path = write_model(tmp_path / "m.onnx", metadata=contract_metadata(48, 96, **{"dtd.package_version": "7.0.0"}))
    with pytest.raises(ModelError) as info:
        StereoDepth(model=path)
    msg = str(info.value)
    assert "7.0.0" in msg and __version__ in msg and "major versions differ" in msg
    png = tmp_path / "l.png"
    cv2.imwrite(str(png), LEFT)
    code, _, err = _infer(capsys, png, png, "--model", path, "--out-dir", tmp_path / "out")
    assert code == EXIT_CODES["model"] and "7.0.0" in _one_error_line(err) and __version__ in err


@pytest.mark.parametrize("location", ["../x.bin", "/abs/x.bin", "symlink.bin", "sub/../../x.bin"])
def test_external_data_outside_model_folder_via_cli(location, tmp_path, capsys):
    folder = tmp_path / "model"
    folder.mkdir()
    (tmp_path / "x.bin").write_bytes(np.float32(10).tobytes())
    (folder / "symlink.bin").symlink_to(tmp_path / "x.bin")
    (folder / "m.onnx").write_bytes(with_external_data(str(tmp_path / "x.bin") if location == "/abs/x.bin" else location))
    with pytest.raises(ModelError, match="outside the model folder|absolute"):
        OnnxBackend(folder / "m.onnx")
    png = tmp_path / "l.png"
    cv2.imwrite(str(png), LEFT)
    code, _, err = _infer(capsys, png, png, "--model", folder / "m.onnx", "--out-dir", tmp_path / "out")
    assert code == EXIT_CODES["model"] and "external data location" in _one_error_line(err)


class _CodePayload:
    """Unpickling this creates the marker file named in ``MARKER`` (harmless, but it is code execution)."""

    marker = ""

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture()
def restore_logging():
    """dtd-export's main() sets propagate=False on the dtd_runtime/export loggers for good; undo it here."""
    import logging

    saved = {name: (lg.propagate, lg.level, list(lg.handlers))
             for name in ("dtd_runtime", "export") for lg in [logging.getLogger(name)]}
    yield
    for name, (propagate, level, handlers) in saved.items():
        lg = logging.getLogger(name)
        lg.propagate, lg.handlers[:] = propagate, handlers
        lg.setLevel(level)


@pytest.mark.parametrize("layout", ["torch.save zip", "raw pickle"])
def test_checkpoint_with_code_payload_is_refused(layout, tmp_path, capsys, restore_logging):
    torch = pytest.importorskip("torch")
    export = pytest.importorskip("export")
    marker = tmp_path / "pwned"
    payload = _CodePayload()
    payload.marker = str(marker)
    bad = tmp_path / "evil.pth"
    if layout == "raw pickle":
        bad.write_bytes(pickle.dumps({"model.x": payload}, protocol=2))
    else:
        torch.save({"model.x": payload}, bad)
    with pytest.raises(ModelError, match="refused|not a torch file|corrupt"):
        export.load_model(checkpoint=bad, random_encoder=True)
    with pytest.raises(ModelError, match="refused|not a torch file|corrupt"):
        export.load_model(dino_weights=bad)
    assert not marker.exists()
    cli = pytest.importorskip("export.cli")
    out = tmp_path / "out" / "m.onnx"
    out.parent.mkdir()
    code = cli.main(["--dino-weights", str(bad), "--checkpoint", str(bad), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == EXIT_CODES["model"], err
    assert _one_error_line(err, "dtd-export") and not marker.exists() and not list(out.parent.iterdir())


# ---------------------------------------------------------------- batches: no partial results
def test_failure_mid_batch_keeps_finished_pairs_and_lists_the_failure(tmp_path, capsys, monkeypatch):
    import dtd_runtime.io.files as dio

    lefts, rights = tmp_path / "L", tmp_path / "R"
    lefts.mkdir(), rights.mkdir()
    for name in ("a.png", "b.png", "c.png"):
        cv2.imwrite(str(lefts / name), LEFT)
        cv2.imwrite(str(rights / name), RIGHT)
    real = dio.os.replace
    renamed = []

    def disk_full_for_b(src, dst):
        if Path(dst).name.startswith("b_") and renamed.count("b") >= 1:
            raise OSError(28, "No space left on device")
        renamed.append(Path(dst).name[0])
        return real(src, dst)

    monkeypatch.setattr(dio.os, "replace", disk_full_for_b)
    out = tmp_path / "out"
    code, stdout, err = _infer(capsys, lefts, rights, "--out-dir", out, "--no-progress", "--focal", 500,
                               "--baseline", 0.1, "--num-disparities", 16)
    assert code == EXIT_CODES["output"]
    assert [ln.split(":")[0] for ln in stdout.strip().splitlines()] == ["a.png", "c.png"]
    assert "2 of 3 pairs done, 1 failed:" in err and f"  {lefts / 'b.png'}: cannot write outputs: No space" in err
    full = ["_depth.npy", "_disparity.npy", "_disparity.png", "_mask.png", "_preview.png"]
    assert sorted(p.name for p in out.iterdir()) == sorted(s + f for s in "ac" for f in full)  # b absent, no temporaries
    for stem in "ac":
        assert np.load(out / f"{stem}_disparity.npy").shape == (64, 200)


def test_every_error_class_has_its_documented_exit_code():
    assert EXIT_CODES == {"ok": 0, "error": 1, "usage": 2, "input": 3, "calibration": 4, "model": 5, "output": 6}
    assert [c.exit_code for c in (DTDError, UsageError, InputError, CalibrationError, ModelError, OutputError)] == [
        1, 2, 3, 4, 5, 6]
    assert all(issubclass(c, DTDError) for c in (UsageError, InputError, CalibrationError, ModelError, OutputError))


def test_interrupt_exits_130(tmp_path, capsys, monkeypatch):
    import dtd_runtime.cli.infer as infer

    def interrupted(*_args, **_kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(infer, "_run_pair", interrupted)
    png = tmp_path / "l.png"
    cv2.imwrite(str(png), LEFT)
    code, _, err = _infer(capsys, png, png, "--out-dir", tmp_path / "out")
    assert code == 130 and err.strip().splitlines()[-1] == "dtd-infer: interrupted"
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------- library boundaries (each raised a stray error before)
def _stray_cases(tmp: Path) -> dict:
    from dtd_runtime import geometry, sgm
    from dtd_runtime.io import files as dio
    from dtd_runtime.io import outputs

    rgb = np.zeros((64, 200, 3), np.float32)
    return {
        "disparity_to_depth of a string": (lambda: geometry.disparity_to_depth("x", 500, 0.1), InputError),
        "disparity_to_depth with focal 'a'": (lambda: geometry.disparity_to_depth(np.ones(3), "a", 0.1), CalibrationError),
        "resize_disparity to 0x0": (lambda: geometry.resize_disparity(np.ones((4, 4)), np.ones((4, 4), bool), (0, 0)), InputError),
        "resize_disparity with a mask of another shape": (
            lambda: geometry.resize_disparity(np.ones((4, 4)), np.ones((3, 4), bool), (8, 8)), InputError),
        "SGMParams(num_disparities='x')": (lambda: SGMParams(num_disparities="x"), InputError),
        "sgm_disparity of different sizes": (lambda: sgm.sgm_disparity(rgb, rgb[:, :150]), InputError),
        "encode_disparity_png16 of a string": (lambda: outputs.encode_disparity_png16("x"), OutputError),
        "encode_preview_png of an empty map": (lambda: outputs.encode_preview_png(np.ones((0, 0)), np.ones((0, 0))), OutputError),
        "encode_ply of (N, 2) points": (lambda: outputs.encode_ply(np.ones((3, 2))), OutputError),
        "write_bytes_atomic onto a folder": (lambda: dio.write_bytes_atomic(tmp, b"x"), OutputError),
        "OnnxBackend(threads='x')": (lambda: OnnxBackend(write_model(tmp / "m.onnx"), threads="x"), UsageError),
        "StereoCalibration(doffs=None)": (lambda: StereoCalibration.from_focal_baseline(500, 0.1, None), CalibrationError),
        "StereoCalibration(image_size=(inf, 1))": (
            lambda: StereoCalibration(fx=500, baseline=0.1, image_size=(float("inf"), 1)), CalibrationError),
    }


@pytest.mark.parametrize("case", sorted(_stray_cases(Path("."))))
def test_public_functions_raise_only_package_errors(case, tmp_path):
    fn, error = _stray_cases(tmp_path)[case]
    with pytest.raises(error) as info:
        fn()
    assert "\n" not in str(info.value)
