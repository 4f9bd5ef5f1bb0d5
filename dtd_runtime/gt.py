"""Ground-truth readers and evaluation dataset discovery.

GT encodings (disparities are float32 pixels, positive, left-referenced; 0 marks invalid):

- ``png_u16_div256`` (KITTI, Oxford): ``d = uint16 / 256``, 0 invalid;
- ``png_u8_div<N>`` (Middlebury 2001-2006, PNG or PGM): ``d = uint8 / N``, 0 invalid;
- ``pfm_float32`` (Middlebury 2014, ETH3D): read with :func:`dtd_runtime.io.decode_pfm`, inf invalid;
- ``npz_skimage``: ``np.load(f)["arr_0"]`` (``skimage.data.stereo_motorcycle``), NaN/inf invalid;
- ``npy_depth``: a float ``.npy`` depth map in metres, 0/NaN/inf invalid.

Depth from disparity: ``Z = fx * baseline / (d + doffs)`` in float64, cast to float32 (doffs is 0
except Middlebury 2014), by :func:`dtd_runtime.geometry.disparity_to_depth`.

Dataset layouts found by :func:`discover`:

- a folder of cases ``<case>/left.*``, ``right.*``, GT ``disp_gt.png`` (uint16/256), ``disp_gt.pfm``,
  ``disp_gt.npz`` or ``depth_gt.npy``, calibration ``calib.yml``/``calib.yaml``/``calib.txt``; a
  ``manifest.json`` (as in ``../shared/data/stereo``) gives the GT file, its encoding and fx /
  baseline / doffs, and wins over the file names;
- the KITTI stereo layout: ``image_2/``, ``image_3/`` (or ``image_0/``, ``image_1/``,
  ``colored_0/``, ``colored_1/``), GT in ``disp_occ_0/``, ``disp_noc_0/``, ``disp_occ/`` or
  ``disp_noc/``, calibration in ``calib_cam_to_cam/<id>.txt`` or ``calib/<id>.txt`` (its P2/P3,
  read by :class:`dtd_runtime.calibration.StereoCalibration`);
- the RobotCar test split of the authors: ``left/<timestamp>.png``, ``right/<timestamp>.png``, a
  split file ``*_test.txt`` (rows ``timestamp chunk``) and the authors' GT depth file, an ``.npy``
  of depths [N, H, W] in split order. Images keep their top 4/5 (the car bonnet fills the rest).

A case that cannot be used (no GT, no calibration for a disparity GT, unreadable manifest) is
skipped with a logged warning naming it, and listed in :attr:`Dataset.skipped`.
"""

from __future__ import annotations

import io
import json
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dtd_runtime.errors import CalibrationError, InputError
from dtd_runtime.geometry import disparity_to_depth
from dtd_runtime.image import decode_image
from dtd_runtime.io import checked_path, decode_pfm

LOG = logging.getLogger(__name__)

#: largest GT map accepted (pixels), checked from the file header before decoding where possible
MAX_GT_PIXELS = 100_000_000
#: GT files larger than this are refused unread (a float32 map at the pixel limit, plus headers)
MAX_GT_FILE_BYTES = 4 * MAX_GT_PIXELS + (1 << 20)
#: the encodings :func:`decode_gt` understands (``png_u8_div<N>`` for any integer N >= 1)
ENCODINGS = ("png_u16_div256", "png_u8_div<N>", "pfm_float32", "npz_skimage", "npy_depth")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")
#: GT file names tried in a case folder without a manifest, in order, with their encoding
CASE_GT_FILES = (
    ("disp_gt.png", "png_u16_div256"),
    ("disp_gt.pfm", "pfm_float32"),
    ("disp_gt.npz", "npz_skimage"),
    ("depth_gt.npy", "npy_depth"),
)
CASE_CALIB_FILES = ("calib.yml", "calib.yaml", "calib.txt")
KITTI_IMAGE_DIRS = (("image_2", "image_3"), ("colored_0", "colored_1"), ("image_0", "image_1"))
KITTI_GT_DIRS = ("disp_occ_0", "disp_noc_0", "disp_occ", "disp_noc")
#: Bumblebee XB3 wide pair (RobotCar SDK models/stereo_wide_*.txt), fx in px at 1280 wide
ROBOTCAR_FX_PX = 983.044006
ROBOTCAR_BASELINE_M = 0.239983
ROBOTCAR_WIDTH = 1280
_U8_DIV = re.compile(r"^png_u8_div([1-9][0-9]{0,5})$")


@dataclass(frozen=True)
class GroundTruth:
    """A decoded GT map: float32 of shape (H, W), 0 where invalid; ``kind`` "disparity" (px) or "depth" (m)."""

    values: np.ndarray
    kind: str


@dataclass(frozen=True)
class Case:
    """One evaluation frame: images, GT and what converts the GT to depth."""

    name: str
    left: Path
    right: Path
    gt: Path | None = None
    gt_encoding: str | None = None
    gt_index: int | None = None  # row of a stacked GT depth file [N, H, W] (RobotCar)
    calib: Path | None = None  # calibration file, read with dtd_runtime.calibration
    focal_px: float | None = None  # from a manifest / layout; wins over ``calib``
    baseline_m: float | None = None
    doffs_px: float = 0.0
    keep_rows: float = 1.0  # fraction of image rows kept from the top (RobotCar: 0.8)


@dataclass(frozen=True)
class Dataset:
    """What :func:`discover` found: usable cases and the skipped ones as (name, reason)."""

    root: Path
    layout: str  # "cases" | "kitti" | "robotcar"
    cases: tuple = ()
    skipped: tuple = field(default_factory=tuple)


# --------------------------------------------------------------------------- decoding


def _check_pixels(width: int, height: int, source: str) -> None:
    if width <= 0 or height <= 0:
        raise InputError(f"{source}: image size {width}x{height} must be positive")
    if width * height > MAX_GT_PIXELS:
        raise InputError(f"{source}: image size {width}x{height} exceeds the limit of {MAX_GT_PIXELS} pixels")


def _decode_image(data: bytes, source: str) -> np.ndarray:
    image = decode_image(data, max_pixels=MAX_GT_PIXELS, source=source)  # size checked from the header
    if image.ndim == 3 and image.shape[2] >= 3 and np.array_equal(image[..., 0], image[..., 1]) and np.array_equal(image[..., 0], image[..., 2]):
        image = image[..., 0]  # grey stored as RGB
    if image.ndim != 2:
        raise InputError(f"{source}: GT image must have one channel, got shape {image.shape}")
    return image


_NPY_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


def check_npy_header(fh, available: int, source: str, max_values: int | None = MAX_GT_PIXELS) -> None:
    """Check an .npy header before loading: at most ``max_values`` values, and no more data announced
    than the ``available`` bytes (so loading never allocates beyond the file's size)."""
    start = fh.tell()
    version = np.lib.format.read_magic(fh)
    reader = _NPY_HEADER_READERS.get(version)
    if reader is None:
        raise InputError(f"{source}: .npy format version {version[0]}.{version[1]} is not supported (expected 1.0 or 2.0)")
    shape, _, dtype = reader(fh, max_header_size=10_000)
    count = math.prod(shape)
    if max_values is not None and count > max_values:
        raise InputError(f"{source}: array of shape {shape} exceeds the limit of {max_values} pixels")
    needed = count * dtype.itemsize
    if available - (fh.tell() - start) < needed:
        raise InputError(f"{source}: .npy data truncated (shape {shape} of {dtype} needs {needed} bytes)")


def _load_npy(data: bytes, source: str, npz: bool) -> np.ndarray:
    try:
        if npz and data[:2] == b"PK":
            import zipfile

            with zipfile.ZipFile(io.BytesIO(data)) as archive:
                info = next((i for i in archive.infolist() if i.filename == "arr_0.npy"), None)
                if info is not None:
                    with archive.open(info) as member:
                        check_npy_header(member, info.file_size, source)
        elif data[:6] == b"\x93NUMPY":
            check_npy_header(io.BytesIO(data), len(data), source)
        loaded = np.load(io.BytesIO(data), allow_pickle=False)
        if npz:
            if not isinstance(loaded, np.lib.npyio.NpzFile):
                raise InputError(f"{source}: expected an .npz archive with 'arr_0', got a plain array")
            if "arr_0" not in loaded.files:
                raise InputError(f"{source}: .npz has no 'arr_0' (found {loaded.files[:5]})")
            return loaded["arr_0"]
        if not isinstance(loaded, np.ndarray):
            raise InputError(f"{source}: expected a .npy array, got an .npz archive")
        return loaded
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - numpy's header parser raises ValueError, SyntaxError, tokenize.TokenError, BadZipFile, ...
        raise InputError(f"{source}: not a readable numpy file ({type(exc).__name__}: {exc})") from None


def _as_map(values: np.ndarray, source: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2 or arr.size == 0:
        raise InputError(f"{source}: expected a 2-D GT map (H, W), got shape {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise InputError(f"{source}: expected a numeric GT map, got dtype {arr.dtype}")
    _check_pixels(arr.shape[1], arr.shape[0], source)
    with np.errstate(over="ignore", invalid="ignore"):  # values beyond float32 become inf, then invalid
        out = arr.astype(np.float32)
        out[~np.isfinite(out) | (out < 0)] = 0.0  # NaN, inf and negatives are invalid
    return out


def decode_gt(data: bytes, encoding: str, *, source: str = "GT") -> GroundTruth:
    """Decode GT file bytes in ``encoding`` (see :data:`ENCODINGS`). Raises only :class:`InputError`."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InputError(f"{source}: expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if encoding == "png_u16_div256":
        image = _decode_image(data, source)
        if image.dtype != np.uint16:
            raise InputError(f"{source}: png_u16_div256 needs a 16-bit image, got {image.dtype}")
        return GroundTruth(image.astype(np.float32) / 256.0, "disparity")
    match = _U8_DIV.match(encoding) if isinstance(encoding, str) else None
    if match is not None:
        image = _decode_image(data, source)
        if image.dtype != np.uint8:
            raise InputError(f"{source}: {encoding} needs an 8-bit image, got {image.dtype}")
        return GroundTruth(image.astype(np.float32) / float(match.group(1)), "disparity")
    if encoding == "pfm_float32":
        return GroundTruth(_as_map(decode_pfm(data, source=source), source), "disparity")
    if encoding == "npz_skimage":
        return GroundTruth(_as_map(_load_npy(data, source, npz=True), source), "disparity")
    if encoding == "npy_depth":
        return GroundTruth(_as_map(_load_npy(data, source, npz=False), source), "depth")
    raise InputError(f"{source}: unknown GT encoding {encoding!r}; expected one of {', '.join(ENCODINGS)}")


def guess_encoding(path: str | Path) -> str:
    """The encoding implied by a GT file name; 8-bit PNGs need an explicit ``png_u8_div<N>``."""
    name = checked_path(path, "GT", InputError).name.lower()
    if name.endswith(".pfm"):
        return "pfm_float32"
    if name.endswith(".npz"):
        return "npz_skimage"
    if name.endswith(".npy"):
        return "npy_depth"
    if name.endswith(".png"):
        return "png_u16_div256"
    raise InputError(f"{path}: unknown GT encoding for this file type; expected .png (uint16/256), .pfm, .npz or a depth .npy")


def read_gt(path: str | Path, encoding: str | None = None) -> GroundTruth:
    """Read a GT file; ``encoding`` defaults to :func:`guess_encoding`. Raises :class:`InputError`."""
    p = checked_path(path, "GT", InputError)
    encoding = encoding or guess_encoding(p)
    try:
        if p.stat().st_size > MAX_GT_FILE_BYTES:
            raise InputError(f"{str(path)!r}: {p.stat().st_size} bytes, larger than the GT file limit of {MAX_GT_FILE_BYTES}")
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read GT {str(path)!r}: {exc.strerror or exc}") from None
    return decode_gt(data, encoding, source=str(path))


# --------------------------------------------------------------------------- calibration


def _calibration_file_focal_baseline(path: Path) -> tuple[float, float, float]:
    """fx, baseline and doffs of a calibration file, read by the runtime's calibration parser."""
    from dtd_runtime.calibration import StereoCalibration  # lazy: the runtime owns calibration parsing

    calib = StereoCalibration.from_file(path)
    return float(calib.fx), float(calib.baseline), float(calib.doffs)


def case_focal_baseline(case: Case) -> tuple[float, float, float]:
    """fx (px), baseline (m) and doffs (px) of a case: its own values, else its calibration file."""
    if case.focal_px is not None and case.baseline_m is not None:
        return float(case.focal_px), float(case.baseline_m), float(case.doffs_px)
    if case.calib is None:
        raise CalibrationError(f"case {case.name!r}: no calibration (fx and baseline) to convert its disparity GT to depth")
    return _calibration_file_focal_baseline(case.calib)


def load_gt_depth(case: Case) -> np.ndarray:
    """The GT depth of a case in metres, float32 (H, W), 0 where invalid."""
    return load_gt_maps(case)[0]


def load_gt_maps(case: Case) -> tuple[np.ndarray, np.ndarray | None]:
    """The GT of a case read once: depth in metres, float32 (H, W), 0 where invalid, and the GT
    disparity (float32 px, positive, left-referenced, 0 where invalid) when the GT is a disparity
    map, else None (depth GT: ``depth_gt.npy``, RobotCar)."""
    if case.gt is None:
        raise InputError(f"case {case.name!r}: no ground truth")
    if case.gt_index is not None:
        stack = _open_depth_stack(case.gt)
        if not 0 <= case.gt_index < stack.shape[0]:
            raise InputError(f"{case.gt}: row {case.gt_index} requested, the file holds {stack.shape[0]}")
        return _as_map(np.array(stack[case.gt_index]), f"{case.gt}[{case.gt_index}]"), None
    gt = read_gt(case.gt, case.gt_encoding)
    if gt.kind == "depth":
        return gt.values, None
    focal, baseline, doffs = case_focal_baseline(case)
    return disparity_to_depth(gt.values, focal, baseline, doffs), gt.values


def _open_depth_stack(path: Path) -> np.ndarray:
    try:
        stack = np.load(path, mmap_mode="r", allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - see _load_npy
        raise InputError(f"cannot read GT depth file {str(path)!r}: {exc} (pickled object arrays are refused; save a float array [N, H, W])") from None
    if not isinstance(stack, np.ndarray) or stack.ndim != 3 or stack.dtype.kind != "f":
        raise InputError(f"{path}: expected float depths [N, H, W], got {getattr(stack, 'dtype', '?')} of shape {getattr(stack, 'shape', '?')}")
    return stack


# --------------------------------------------------------------------------- discovery


def _first_image(folder: Path, stem: str) -> Path | None:
    for suffix in IMAGE_SUFFIXES:
        candidate = folder / (stem + suffix)
        if candidate.is_file():
            return candidate
    return None


def _case_from_folder(folder: Path) -> Case:
    """A case from ``folder``; raises :class:`InputError` / :class:`CalibrationError` when unusable."""
    name = folder.name
    manifest = {}
    if (folder / "manifest.json").is_file():
        try:
            manifest = json.loads((folder / "manifest.json").read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{folder / 'manifest.json'}: unreadable manifest ({exc})") from None
        if not isinstance(manifest, dict):
            raise InputError(f"{folder / 'manifest.json'}: expected a JSON object")
    files = manifest.get("files") if isinstance(manifest.get("files"), dict) else {}

    def manifest_file(key: str) -> Path | None:
        entry = files.get(key)
        if isinstance(entry, dict) and isinstance(entry.get("file"), str):
            path = folder / entry["file"]
            if path.is_file() and path.resolve().parent == folder.resolve():
                return path
        return None

    left = manifest_file("left") or _first_image(folder, "left")
    right = manifest_file("right") or _first_image(folder, "right")
    if left is None or right is None:
        raise InputError(f"case {name!r}: no left.* / right.* image")
    gt_path, encoding = None, None
    if "ground_truth" in manifest:
        gt_info = manifest["ground_truth"]
        if isinstance(gt_info, dict):
            gt_path, encoding = manifest_file("gt"), gt_info.get("format")
            if gt_path is None or not isinstance(encoding, str):
                raise InputError(f"case {name!r}: manifest ground_truth without a GT file and format")
    else:
        for file_name, enc in CASE_GT_FILES:
            if (folder / file_name).is_file():
                gt_path, encoding = folder / file_name, enc
                break
    if gt_path is None:
        raise InputError(f"case {name!r}: no ground truth (expected {', '.join(f for f, _ in CASE_GT_FILES)})")
    calib = next((folder / f for f in CASE_CALIB_FILES if (folder / f).is_file()), None)
    focal = baseline = None
    doffs = 0.0
    cal_info = manifest.get("calibration")
    if isinstance(cal_info, dict):
        focal, baseline = _positive(cal_info.get("fx_px")), _positive(cal_info.get("baseline_m"))
        doffs_value = cal_info.get("doffs_px", 0.0)
        doffs = float(doffs_value) if isinstance(doffs_value, (int, float)) and math.isfinite(doffs_value) else 0.0
    if encoding != "npy_depth" and (focal is None or baseline is None) and calib is None:
        raise CalibrationError(f"case {name!r}: disparity GT but no calibration (fx, baseline) to convert it to depth")
    return Case(name, left, right, gt_path, encoding, None, calib, focal, baseline, doffs)


def _positive(value: object) -> float | None:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0:
        return float(value)
    return None


def _skip(skipped: list, name: str, reason: str) -> None:
    prefix = f"case {name!r}: "
    reason = reason[len(prefix):] if reason.startswith(prefix) else reason
    LOG.warning("skipping case %s: %s", name, reason)
    skipped.append((name, reason))


def _discover_cases(root: Path) -> Dataset:
    if _first_image(root, "left") is not None:
        folders = [root]  # the folder is itself one case
    else:
        folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    cases, skipped = [], []
    for folder in folders:
        if _first_image(folder, "left") is None and not (folder / "manifest.json").is_file():
            continue  # not a case folder at all
        try:
            cases.append(_case_from_folder(folder))
        except (InputError, CalibrationError) as exc:
            _skip(skipped, folder.name, str(exc))
    return Dataset(root, "cases", tuple(cases), tuple(skipped))


def _discover_kitti(root: Path, left_dir: str, right_dir: str) -> Dataset:
    gt_dir = next((root / d for d in KITTI_GT_DIRS if (root / d).is_dir()), None)
    cases, skipped = [], []
    for left in sorted((root / left_dir).glob("*_10.png")):
        name = left.stem
        right = root / right_dir / left.name
        gt = gt_dir / left.name if gt_dir is not None else None
        frame = name.split("_")[0]
        calib = next((p for p in (root / "calib_cam_to_cam" / f"{frame}.txt", root / "calib" / f"{frame}.txt") if p.is_file()), None)
        if not right.is_file():
            _skip(skipped, name, f"no right image {right}")
        elif gt is None or not gt.is_file():
            _skip(skipped, name, f"no ground truth in {', '.join(KITTI_GT_DIRS)}")
        elif calib is None:
            _skip(skipped, name, "no calibration (calib_cam_to_cam/<id>.txt or calib/<id>.txt) to convert its disparity GT to depth")
        else:
            cases.append(Case(name, left, right, gt, "png_u16_div256", None, calib))
    return Dataset(root, "kitti", tuple(cases), tuple(skipped))


def _discover_robotcar(root: Path, gt_file: Path | None, split_file: Path | None) -> Dataset:
    if split_file is None:
        splits = sorted(root.glob("*_test.txt"))
        split_file = splits[0] if splits else None
    if split_file is not None:
        try:
            rows = [line.split() for line in split_file.read_text().splitlines() if line.strip()]
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"cannot read split file {str(split_file)!r}: {exc}") from None
        stamps = [row[0] for row in rows]
    else:
        stamps = sorted(p.stem for p in (root / "left").glob("*.png"))
    if gt_file is None:
        stacks = sorted(root.glob("*.npy"))
        if len(stacks) != 1:
            raise InputError(f"{root}: RobotCar layout needs its GT depth file [N, H, W] (found {len(stacks)} .npy files); pass it with --gt")
        gt_file = stacks[0]
    stack = _open_depth_stack(gt_file)
    if stack.shape[0] != len(stamps):
        raise InputError(f"{gt_file}: {stack.shape[0]} GT depth maps but {len(stamps)} frames in the split; expected the same count")
    cases, skipped = [], []
    for i, stamp in enumerate(stamps):
        left, right = root / "left" / f"{stamp}.png", root / "right" / f"{stamp}.png"
        if not (left.is_file() and right.is_file()):
            _skip(skipped, stamp, "left or right image missing")
            continue
        cases.append(Case(stamp, left, right, gt_file, "npy_depth", i, None, ROBOTCAR_FX_PX, ROBOTCAR_BASELINE_M, 0.0, 0.8))
    return Dataset(root, "robotcar", tuple(cases), tuple(skipped))


def discover(root: str | Path, *, gt_file: str | Path | None = None, split_file: str | Path | None = None) -> Dataset:
    """Find the evaluation cases under ``root`` (layout auto-detected, see the module docstring).

    ``gt_file`` / ``split_file`` are for the RobotCar layout. Raises :class:`InputError` when
    ``root`` is not a folder or holds no usable case; bad single cases are skipped, not raised.
    """
    root = checked_path(root, "dataset", InputError)
    if not root.is_dir():
        raise InputError(f"dataset {str(root)!r} is not a folder")
    for left_dir, right_dir in KITTI_IMAGE_DIRS:
        if (root / left_dir).is_dir() and (root / right_dir).is_dir():
            dataset = _discover_kitti(root, left_dir, right_dir)
            break
    else:
        if (root / "left").is_dir() and (root / "right").is_dir():
            dataset = _discover_robotcar(root, Path(gt_file) if gt_file else None, Path(split_file) if split_file else None)
        else:
            dataset = _discover_cases(root)
    if not dataset.cases:
        detail = "; ".join(f"{n}: {r}" for n, r in dataset.skipped[:3])
        raise InputError(f"{root}: no usable evaluation case found ({dataset.layout} layout){': ' + detail if detail else ''}")
    return dataset
