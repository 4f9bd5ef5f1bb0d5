"""Evaluation dataset discovery: the cases of a folder, their GT and their calibration.

Depth from a disparity GT: ``Z = fx * baseline / (d + doffs)`` in float64, cast to float32 (doffs
is 0 except Middlebury 2014), by :func:`dtd_runtime.geometry.disparity_to_depth`; GT files are
decoded by :mod:`dtd_runtime.io.gt`.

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
  of depths [N, H, W] in split order. Images keep their top 4/5 (the car bonnet fills the rest;
  :func:`dtd_runtime.evaluation.robotcar.keep_top_rows`).
- the KAIST MS2 layout (:mod:`dtd_runtime.io.ms2`): ``sync_data/<seq>/rgb/img_left|img_right/<id>.png``,
  ``sync_data/<seq>/calib.npy`` (fx = ``K_rgbL[0, 0]``, baseline = ``|T_rgbR[0]| / 1000``, read
  without running its pickle), GT depth ``proj_depth/<seq>/rgb/depth_filtered/<id>.png`` (uint16 /
  256, metres) and the sequences of a split file (default ``test_night_list.txt``; without one,
  every sequence in ``sync_data/``, said in a warning). Images, GT and full-frame predictions are
  centre-cropped to 384 x 640 as the authors do (:mod:`dtd_runtime.evaluation.ms2`); cases are
  named ``<seq>/<id>``.

A case that cannot be used (no GT, no calibration for a disparity GT, unreadable manifest) is
skipped with a logged warning naming it, and listed in :attr:`Dataset.skipped`; an MS2 sequence
whose ``calib.npy`` is missing or refused is skipped whole, as one entry naming the file.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dtd_runtime.evaluation import ms2, robotcar
from dtd_runtime.errors import CalibrationError, InputError, UsageError
from dtd_runtime.geometry import disparity_to_depth
from dtd_runtime.io.gt import as_map, open_depth_stack, read_gt
from dtd_runtime.io import ms2 as ms2_layout
from dtd_runtime.io.files import checked_path

LOG = logging.getLogger(__name__)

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
    keep_rows: float = 1.0  # fraction of image rows kept from the top (RobotCar: robotcar.KEEP_FRACTION)
    #: (h, w) centre crop of the images, the GT and full-frame predictions (MS2: ms2.CROP_SIZE); None: no crop
    crop: tuple[int, int] | None = None


@dataclass(frozen=True)
class Dataset:
    """What :func:`discover` found: usable cases and the skipped ones as (name, reason)."""

    root: Path
    layout: str  # "cases" | "kitti" | "robotcar" | "ms2"
    cases: tuple = ()
    skipped: tuple = field(default_factory=tuple)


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


def load_gt_maps(case: Case, *, crop: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """The GT of a case read once: depth in metres, float32 (H, W), 0 where invalid, and the GT
    disparity (float32 px, positive, left-referenced, 0 where invalid) when the GT is a disparity
    map, else None (depth GT: ``depth_gt.npy``, RobotCar, MS2). Centre-cropped to ``case.crop``
    unless ``crop`` is False (:func:`crop_maps`)."""
    depth, disparity = _read_gt_maps(case)
    return crop_maps(case, depth, disparity) if crop else (depth, disparity)


def crop_maps(case: Case, *maps: np.ndarray | None) -> tuple:
    """``maps`` (images or maps of the case's frame, None passed through) centre-cropped to ``case.crop``."""
    if case.crop is None:
        return maps
    return tuple(None if m is None else ms2.centre_crop(m, case.crop) for m in maps)


def _read_gt_maps(case: Case) -> tuple[np.ndarray, np.ndarray | None]:
    if case.gt is None:
        raise InputError(f"case {case.name!r}: no ground truth")
    if case.gt_index is not None:
        stack = open_depth_stack(case.gt)
        if not 0 <= case.gt_index < stack.shape[0]:
            raise InputError(f"{case.gt}: row {case.gt_index} requested, the file holds {stack.shape[0]}")
        return as_map(np.array(stack[case.gt_index]), f"{case.gt}[{case.gt_index}]"), None
    gt = read_gt(case.gt, case.gt_encoding)
    if gt.kind == "depth":
        return gt.values, None
    focal, baseline, doffs = case_focal_baseline(case)
    return disparity_to_depth(gt.values, focal, baseline, doffs), gt.values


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


def _split_rows(root: Path, split_file: Path) -> list[str]:
    """The first word of each non-blank, non-# line of a split file, found as given or in ``root``."""
    path = split_file if split_file.is_file() or split_file.is_absolute() else root / split_file
    if not path.is_file():
        raise InputError(f"split file {str(split_file)!r}: no such file (looked in the current folder and in {root})")
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read split file {str(path)!r}: {exc}") from None
    return [line.split()[0] for line in lines if line.strip() and not line.lstrip().startswith("#")]


def _discover_robotcar(root: Path, gt_file: Path | None, split_file: Path | None) -> Dataset:
    if split_file is None:
        splits = sorted(root.glob("*_test.txt"))
        split_file = splits[0] if splits else None
    if split_file is not None:
        stamps = _split_rows(root, split_file)
    else:
        stamps = sorted(p.stem for p in (root / "left").glob("*.png"))
    if gt_file is None:
        stacks = sorted(root.glob("*.npy"))
        if len(stacks) != 1:
            raise InputError(f"{root}: RobotCar layout needs its GT depth file [N, H, W] (found {len(stacks)} .npy files); pass it with --gt")
        gt_file = stacks[0]
    stack = open_depth_stack(gt_file)
    if stack.shape[0] != len(stamps):
        raise InputError(f"{gt_file}: {stack.shape[0]} GT depth maps but {len(stamps)} frames in the split; expected the same count")
    cases, skipped = [], []
    for i, stamp in enumerate(stamps):
        left, right = root / "left" / f"{stamp}.png", root / "right" / f"{stamp}.png"
        if not (left.is_file() and right.is_file()):
            _skip(skipped, stamp, "left or right image missing")
            continue
        cases.append(Case(stamp, left, right, gt_file, "npy_depth", i, None, robotcar.FX_PX, robotcar.BASELINE_M, 0.0, robotcar.KEEP_FRACTION))
    return Dataset(root, "robotcar", tuple(cases), tuple(skipped))


def _ms2_sequences(root: Path, split_file: Path | None) -> list[str]:
    """The sequences of the split file (as given, or the first of ms2.DEFAULT_SPLITS in ``root``), in its
    order, each once; without a split file every folder of ``sync_data/``, said in a warning."""
    if split_file is None:
        split_file = next((Path(n) for n in ms2.DEFAULT_SPLITS if (root / n).is_file()), None)
    if split_file is None:
        sequences = sorted(p.name for p in (root / ms2_layout.SYNC_DATA).iterdir() if p.is_dir() and not p.name.startswith("."))
        LOG.warning("%s: no %s: evaluating every sequence in %s/ (%d); give --split FILE for a split",
                    root, ms2.DEFAULT_SPLITS[0], ms2_layout.SYNC_DATA, len(sequences))
        return sequences
    sequences = list(dict.fromkeys(_split_rows(root, split_file)))
    if not sequences:
        raise InputError(f"split file {str(split_file)!r} lists no sequence")
    return sequences


def _discover_ms2(root: Path, split_file: Path | None) -> Dataset:
    cases, skipped = [], []
    for seq in _ms2_sequences(root, split_file):
        seq_dir = root / ms2_layout.SYNC_DATA / seq
        if Path(seq).name != seq or seq in (".", ".."):
            _skip(skipped, seq, "not a sequence name (a folder name in sync_data/, no path)")
        elif not ms2_layout.is_sequence(seq_dir):
            _skip(skipped, seq, f"no sequence folder {seq_dir} (with rgb/img_left and rgb/img_right)")
        else:
            _add_sequence(root, seq, seq_dir, cases, skipped)
    return Dataset(root, "ms2", tuple(cases), tuple(skipped))


def _add_sequence(root: Path, seq: str, seq_dir: Path, cases: list, skipped: list) -> None:
    """The frames of one MS2 sequence appended to ``cases`` as cases, or to ``skipped``."""
    from dtd_runtime.calibration.formats import read_ms2  # lazy: the runtime owns calibration parsing

    left_dir, right_dir = ms2_layout.image_dirs(seq_dir)
    lefts = sorted(left_dir.glob("*.png"))
    try:
        calib = read_ms2(seq_dir / ms2_layout.CALIB_FILE)
    except CalibrationError as exc:
        _skip(skipped, seq, f"{exc}; its {len(lefts)} frames skipped")
        return
    gt_dir = ms2_layout.gt_dir(root, seq)
    for left in lefts:
        name, right, gt = f"{seq}/{left.stem}", right_dir / left.name, gt_dir / left.name
        if not right.is_file():
            _skip(skipped, name, f"no right image {right}")
        elif not gt.is_file():
            _skip(skipped, name, f"no GT depth {gt}")
        else:
            cases.append(Case(name, left, right, gt, "png_u16_depth_div256", None, None, calib["fx"],
                              calib["baseline"], 0.0, 1.0, ms2.CROP_SIZE))


def discover(root: str | Path, *, gt_file: str | Path | None = None, split_file: str | Path | None = None) -> Dataset:
    """Find the evaluation cases under ``root`` (layout auto-detected, see the module docstring).

    ``split_file`` is for the RobotCar and MS2 layouts (a relative path not found as given is looked
    up in ``root``), ``gt_file`` for RobotCar. Raises :class:`InputError` when ``root`` is not a
    folder or holds no usable case; bad single cases are skipped, not raised.
    """
    root = checked_path(root, "dataset", InputError)
    if not root.is_dir():
        raise InputError(f"dataset {str(root)!r} is not a folder")
    if ms2_layout.is_root(root):
        if gt_file is not None:
            raise UsageError(f"--gt is for the RobotCar layout; the MS2 layout in {root} has its GT in proj_depth/")
        dataset = _discover_ms2(root, Path(split_file) if split_file else None)
        return _require_cases(root, dataset)
    for left_dir, right_dir in KITTI_IMAGE_DIRS:
        if (root / left_dir).is_dir() and (root / right_dir).is_dir():
            dataset = _discover_kitti(root, left_dir, right_dir)
            break
    else:
        if (root / "left").is_dir() and (root / "right").is_dir():
            dataset = _discover_robotcar(root, Path(gt_file) if gt_file else None, Path(split_file) if split_file else None)
        else:
            dataset = _discover_cases(root)
    return _require_cases(root, dataset)


def _require_cases(root: Path, dataset: Dataset) -> Dataset:
    if not dataset.cases:
        detail = "; ".join(f"{n}: {r}" for n, r in dataset.skipped[:3])
        raise InputError(f"{root}: no usable evaluation case found ({dataset.layout} layout){': ' + detail if detail else ''}")
    return dataset
