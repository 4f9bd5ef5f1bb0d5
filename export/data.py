"""Training datasets of rectified stereo pairs: a folder of pairs and Oxford RobotCar.

Items are dicts with ``left`` and ``right`` float32 RGB tensors of shape (3, H, W) in [0, 1]
(not ImageNet-normalised: that is the model's job) and ``name``; RobotCar items also carry ``K``
(float32 (3, 3), the authors' intrinsics at the output size).

Bad entries (a missing left or right frame, an unreadable file, a wrong size) are found when the
dataset is built, logged as warnings with their path and left out; ``dataset.skipped`` lists
them and ``dataset.summary()`` counts them. By default only image headers are read then (PNG
headers are parsed directly); ``check="full"`` decodes every image. A file that still fails to
decode when an item is loaded is logged the same way and the next good pair is returned.
"""

from __future__ import annotations

import json
import logging
import struct
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from dtd_runtime.evaluation import robotcar
from dtd_runtime.errors import CalibrationError, InputError, UsageError
from export.losses import reference_intrinsics

log = logging.getLogger(__name__)

#: OpenCV names a Bayer pattern after the 2x2 block that starts at row 1, column 1, not at the
#: top-left pixel. A GBRG sensor (row 0: G B, row 1: R G) is therefore OpenCV's "GR";
#: COLOR_BayerGB2RGB would swap red and blue. Checked on a synthetic mosaic in the tests.
GBRG_TO_RGB = cv2.COLOR_BayerGR2RGB

ROBOTCAR_RAW_SIZE = robotcar.RAW_SIZE  # (H, W) of a raw Bumblebee XB3 frame
ROBOTCAR_KEEP_ROWS = robotcar.KEEP_ROWS  # the authors keep the top 768 rows; the car bonnet fills the rest
DEFAULT_SIZE = (192, 320)  # (H, W) the network runs at
MAX_LOGGED = 20  # bad entries logged one by one; the rest are counted in one line

MISSING_LEFT = "missing left frame"
MISSING_RIGHT = "missing right frame"
UNREADABLE = "unreadable"
WRONG_SIZE = "wrong size"
NOT_RAW = "not a raw Bayer frame"

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # PNG colour type -> channels once decoded


@dataclass(frozen=True)
class SkippedEntry:
    """A pair left out of a dataset: its name, the offending file, why, and details."""

    name: str
    path: str
    reason: str
    detail: str = ""


def demosaic_gbrg(raw: np.ndarray) -> np.ndarray:
    """Demosaic a GBRG Bayer frame (bilinear) of shape (H, W) into RGB of shape (H, W, 3), same dtype."""
    if raw.ndim != 2:
        raise InputError(f"a raw Bayer frame has one channel, got an array of shape {raw.shape}")
    return cv2.cvtColor(raw, GBRG_TO_RGB)


def probe_image(path: Path, full: bool = False) -> tuple[int, int, int]:
    """(height, width, channels) of an image file, from the PNG header unless ``full``.

    Raises InputError naming the file when it cannot be read.
    """
    if not full and path.suffix.lower() == ".png":
        try:
            with open(path, "rb") as f:
                head = f.read(26)
        except OSError as e:
            raise InputError(f"cannot read {path}: {e}") from e
        if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
            raise InputError(f"{path} is not a PNG file (bad header)")
        width, height = struct.unpack(">II", head[16:24])
        if width == 0 or height == 0 or head[25] not in _PNG_CHANNELS:
            raise InputError(f"{path} has a corrupt PNG header")
        return int(height), int(width), _PNG_CHANNELS[head[25]]
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    return img.shape[0], img.shape[1], 1 if img.ndim == 2 else img.shape[2]


def _imread(path: Path, flags: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise InputError(f"cannot decode image {path}")
    return img


def load_rgb(path: Path) -> np.ndarray:
    """An image file as uint8 RGB of shape (H, W, 3)."""
    img = _imread(path, cv2.IMREAD_COLOR)  # [H, W, 3] BGR uint8
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def to_tensor(rgb: np.ndarray, size: tuple[int, int] | None) -> torch.Tensor:
    """uint8 RGB (H, W, 3) -> float32 (3, h, w) in [0, 1], resized (bilinear, on uint8) to ``size`` = (h, w)."""
    if size is not None and rgb.shape[:2] != tuple(size):
        rgb = cv2.resize(rgb, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
    return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float() / 255.0  # [3, h, w]


def _check_size(size: tuple[int, int] | None) -> tuple[int, int] | None:
    if size is None:
        return None
    if len(size) != 2 or min(size) < 1:
        raise UsageError(f"size must be (height, width) with positive values, got {size}")
    return int(size[0]), int(size[1])


class _PairDataset(torch.utils.data.Dataset):
    """Shared bookkeeping: the kept pairs, the skipped ones and their reporting."""

    def __init__(self, label: str) -> None:
        self._label = label
        self.pairs: list[tuple[str, Path, Path]] = []  # (name, left path, right path)
        self.skipped: list[SkippedEntry] = []
        self._failed: set[int] = set()  # indices into pairs that failed to decode when loaded
        self._total = 0

    def _skip(self, name: str, path: Path, reason: str, detail: str = "") -> None:
        self.skipped.append(SkippedEntry(name, str(path), reason, detail))
        if len(self.skipped) <= MAX_LOGGED:
            log.warning("%s: skipping %s (%s%s)", self._label, path, reason, f": {detail}" if detail else "")

    def _finish_scan(self) -> None:
        if len(self.skipped) > MAX_LOGGED:
            log.warning("%s: %d more bad entries not listed one by one (see .skipped)", self._label,
                        len(self.skipped) - MAX_LOGGED)
        if self.skipped:
            counts = ", ".join(f"{k}: {v}" for k, v in sorted(Counter(s.reason for s in self.skipped).items()))
            log.warning("%s: kept %d of %d pairs, skipped %d (%s)", self._label, len(self.pairs), self._total,
                        len(self.skipped), counts)
        if not self.pairs:
            raise InputError(f"{self._label}: no usable stereo pairs ({self._total} entries, {len(self.skipped)} bad)")

    def summary(self) -> dict:
        """Counts: ``total`` entries seen, ``kept``, ``skipped`` and ``by_reason`` (in this process)."""
        return {"total": self._total, "kept": len(self.pairs) - len(self._failed), "skipped": len(self.skipped),
                "by_reason": dict(Counter(s.reason for s in self.skipped))}

    def __len__(self) -> int:
        return len(self.pairs)

    def _load_view(self, path: Path) -> torch.Tensor:
        raise NotImplementedError

    def _extra(self) -> dict:
        return {}

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.pairs):
            raise IndexError(f"index {index} out of range for {len(self.pairs)} pairs")
        for attempt in range(len(self.pairs)):
            k = (index + attempt) % len(self.pairs)
            if k in self._failed:
                continue
            name, *paths = self.pairs[k]
            views = []
            for path in paths:
                try:
                    views.append(self._load_view(path))  # [3, H, W]
                except InputError as e:
                    self._failed.add(k)  # reported once, then passed over
                    self._skip(name, path, UNREADABLE, f"at load time: {e}")
                    break
            if len(views) == 2:
                return {"left": views[0], "right": views[1], "name": name, **self._extra()}
        raise InputError(f"{self._label}: no pair could be loaded")


class FolderPairs(_PairDataset):
    """Rectified pairs ``root/left/<name>`` and ``root/right/<name>``, matched by file name.

    Args:
        root: folder holding ``left/`` and ``right/``.
        size: output (H, W); None keeps each image's own size.
        image_size: if given, the (H, W) every input must have; others are skipped as wrong size.
            Left and right of a pair must always have the same size.
        keep_top: fraction of rows kept from the top before resizing (0.8 is the authors' test
            crop), None keeps all rows.
        extensions: file suffixes considered.
        check: "header" (sizes from the headers) or "full" (decode every image when building).
    """

    def __init__(self, root: str | Path, size: tuple[int, int] | None = DEFAULT_SIZE,
                 image_size: tuple[int, int] | None = None, keep_top: float | None = None,
                 extensions: tuple[str, ...] = (".png",), check: str = "header") -> None:
        super().__init__(f"FolderPairs({root})")
        root = Path(root)
        self.size = _check_size(size)
        if check not in ("header", "full"):
            raise UsageError(f"check must be 'header' or 'full', got {check!r}")
        if keep_top is not None and not 0 < keep_top <= 1:
            raise UsageError(f"keep_top must be a fraction in (0, 1], got {keep_top}")
        self.keep_top = keep_top
        left_dir, right_dir = root / "left", root / "right"
        if not left_dir.is_dir() or not right_dir.is_dir():
            raise InputError(f"{root} must contain the folders left/ and right/")
        exts = tuple(e.lower() for e in extensions)
        lefts = {p.name: p for p in sorted(left_dir.iterdir()) if p.suffix.lower() in exts}
        rights = {p.name: p for p in sorted(right_dir.iterdir()) if p.suffix.lower() in exts}
        names = sorted(set(lefts) | set(rights))
        self._total = len(names)
        for name in names:
            if name not in rights:
                self._skip(name, right_dir / name, MISSING_RIGHT)
                continue
            if name not in lefts:
                self._skip(name, left_dir / name, MISSING_LEFT)
                continue
            shapes = []
            for path in (lefts[name], rights[name]):
                try:
                    shapes.append(probe_image(path, full=check == "full")[:2])
                except InputError as e:
                    self._skip(name, path, UNREADABLE, str(e))
                    break
            if len(shapes) < 2:
                continue
            if shapes[0] != shapes[1]:
                self._skip(name, rights[name], WRONG_SIZE, f"right is {shapes[1]}, left is {shapes[0]} (H, W)")
            elif image_size is not None and shapes[0] != tuple(image_size):
                self._skip(name, lefts[name], WRONG_SIZE, f"{shapes[0]} (H, W), expected {tuple(image_size)}")
            else:
                self.pairs.append((Path(name).stem, lefts[name], rights[name]))
        self._finish_scan()

    def _load_view(self, path: Path) -> torch.Tensor:
        rgb = load_rgb(path)  # [H, W, 3] uint8
        if self.keep_top is not None:
            rgb = rgb[: max(1, int(rgb.shape[0] * self.keep_top))]
        return to_tensor(rgb, self.size)  # [3, h, w]


def read_split(split_file: str | Path, column: int | None = None) -> list[int]:
    """Timestamps of an authors' RobotCar split file.

    Train files have rows ``t_prev t t_next`` (the authors train on the middle column), test
    files ``timestamp chunk``; ``column`` overrides the choice (default: middle of 3, else first).
    """
    path = Path(split_file)
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
        table = np.array(rows, dtype=np.int64)
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read split file {path}: {e}") from e
    if table.ndim != 2 or table.shape[0] == 0:
        raise InputError(f"split file {path} must hold rows of integer timestamps")
    col = (1 if table.shape[1] == 3 else 0) if column is None else column
    if not 0 <= col < table.shape[1]:
        raise UsageError(f"column {col} out of range for {path} with {table.shape[1]} columns")
    return [int(t) for t in table[:, col]]


def load_distortion_lut(path: Path, raw_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A RobotCar SDK ``*_distortion_lut.bin`` as cv2.remap maps (x, y), each float32 (H, W).

    The file holds 2 x (H * W) float64: the distorted column (x) then row (y) that each
    undistorted pixel samples.
    """
    try:
        lut = np.fromfile(path, np.float64)
    except OSError as e:
        raise CalibrationError(f"cannot read distortion LUT {path}: {e}") from e
    h, w = raw_size
    if lut.size != 2 * h * w:
        raise CalibrationError(f"distortion LUT {path} has {lut.size} values, expected 2 x {h} x {w}")
    lut = lut.reshape(2, h, w).astype(np.float32)  # [2, H, W]
    return lut[0], lut[1]


class RobotCarStereo(_PairDataset):
    """Oxford RobotCar stereo frames listed by an authors' split file.

    ``root`` is a traverse folder holding ``stereo/left/<t>.png`` and ``stereo/right/<t>.png``
    (or the ``stereo`` folder itself): raw GBRG Bayer frames of ``raw_size``. Each frame is
    demosaiced (bilinear), optionally undistorted with the SDK's LUTs, cut to the top
    ``keep_rows`` rows and resized as the authors do: OpenCV bilinear on uint8, first to twice
    ``size`` (their pre-converted 640x384 PNGs) and then to ``size``.

    Args:
        root: traverse or stereo folder.
        split_file: e.g. ``2014-12-16-18-44-24_train.txt``; see :func:`read_split`.
        size: output (H, W).
        undistort: apply ``models_dir/stereo_wide_{left,right}_distortion_lut.bin``.
        models_dir: the SDK's camera models folder, needed with ``undistort``.
        column: split-file column holding the timestamp (default as :func:`read_split`).
        check: "header" or "full", as for :class:`FolderPairs`.
    """

    def __init__(self, root: str | Path, split_file: str | Path, size: tuple[int, int] = DEFAULT_SIZE,
                 undistort: bool = False, models_dir: str | Path | None = None, column: int | None = None,
                 raw_size: tuple[int, int] = ROBOTCAR_RAW_SIZE, keep_rows: int = ROBOTCAR_KEEP_ROWS,
                 check: str = "header") -> None:
        super().__init__(f"RobotCarStereo({root})")
        self.size = _check_size(size)
        if self.size is None:
            raise UsageError("RobotCarStereo needs an output size")
        self.raw_size = (int(raw_size[0]), int(raw_size[1]))
        if not 0 < keep_rows <= self.raw_size[0]:
            raise UsageError(f"keep_rows must be in 1..{self.raw_size[0]}, got {keep_rows}")
        if check not in ("header", "full"):
            raise UsageError(f"check must be 'header' or 'full', got {check!r}")
        self.keep_rows = int(keep_rows)
        root = Path(root)
        stereo = root / "stereo" if (root / "stereo").is_dir() else root
        if not (stereo / "left").is_dir():
            raise InputError(f"{root} has no stereo/left/ folder of RobotCar frames")
        self._luts: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if undistort:
            if models_dir is None:
                raise UsageError("undistort=True needs models_dir (the RobotCar SDK camera models)")
            for side in ("left", "right"):
                lut_path = Path(models_dir) / f"stereo_wide_{side}_distortion_lut.bin"
                if not lut_path.is_file():
                    raise CalibrationError(f"distortion LUT not found: {lut_path}")
                self._luts[side] = load_distortion_lut(lut_path, self.raw_size)
        # the authors' RobotCar K scaled to the output size (the crop keeps cx, cy in place)
        self.K = reference_intrinsics(*self.size)[0]  # [3, 3]

        stamps = read_split(split_file, column)
        self._total = len(stamps)
        for t in stamps:
            name = f"{t:010d}"  # the authors' file-name format
            paths = {side: stereo / side / f"{name}.png" for side in ("left", "right")}
            bad = False
            for side, reason in (("left", MISSING_LEFT), ("right", MISSING_RIGHT)):
                if not paths[side].is_file():
                    self._skip(name, paths[side], reason)
                    bad = True
                    break
                bad = self._bad_frame(name, paths[side], check == "full")
                if bad:
                    break
            if not bad:
                self.pairs.append((name, paths["left"], paths["right"]))
        self._finish_scan()

    def _bad_frame(self, name: str, path: Path, full: bool) -> bool:
        try:
            h, w, channels = probe_image(path, full=full)
        except InputError as e:
            self._skip(name, path, UNREADABLE, str(e))
            return True
        if channels != 1:
            self._skip(name, path, NOT_RAW, f"{channels} channels, expected 1 (already demosaiced?)")
            return True
        if (h, w) != self.raw_size:
            self._skip(name, path, WRONG_SIZE, f"{(h, w)} (H, W), expected {self.raw_size}")
            return True
        return False

    def _load_view(self, path: Path) -> torch.Tensor:
        raw = _imread(path, cv2.IMREAD_UNCHANGED)  # [H, W] Bayer
        if raw.ndim != 2 or raw.shape != self.raw_size:
            raise InputError(f"{path}: raw frame of shape {raw.shape}, expected {self.raw_size}")
        if raw.dtype == np.uint16:
            raw = (raw >> 8).astype(np.uint8)
        rgb = demosaic_gbrg(raw)  # [H, W, 3] uint8
        lut = self._luts.get(path.parent.name)
        if lut is not None:
            rgb = cv2.remap(rgb, lut[0], lut[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        rgb = rgb[: self.keep_rows]  # [keep_rows, W, 3]
        h, w = self.size
        if rgb.shape[0] > 2 * h and rgb.shape[1] > 2 * w:
            rgb = cv2.resize(rgb, (2 * w, 2 * h), interpolation=cv2.INTER_LINEAR)  # the authors' stored size
        return to_tensor(rgb, self.size)  # [3, h, w]

    def _extra(self) -> dict:
        return {"K": self.K.clone()}


class CaseFolders(_PairDataset):
    """Pairs laid out as cases, ``root/<case>/left.*`` and ``right.*`` (``../shared/data/stereo``,
    the held-back synthetic set), resized to ``size``.

    ``unlabelled_only=True`` keeps only the cases without ground truth (no ``disp_gt.*`` /
    ``depth_gt.*`` file and no ``ground_truth`` in their ``manifest.json``): pairs with GT are for
    evaluation and are never trained on.
    """

    def __init__(self, root: str | Path, size: tuple[int, int] | None = DEFAULT_SIZE,
                 unlabelled_only: bool = True) -> None:
        super().__init__(f"CaseFolders({root})")
        root = Path(root)
        self.size = _check_size(size)
        if not root.is_dir():
            raise InputError(f"{root} is not a folder of cases")
        for case in sorted(p for p in root.iterdir() if p.is_dir()):
            self._total += 1
            views = [next(iter(sorted(case.glob(f"{stem}.*"))), None) for stem in ("left", "right")]
            if views[0] is None or views[1] is None:
                self._skip(case.name, case, MISSING_LEFT if views[0] is None else MISSING_RIGHT)
            elif unlabelled_only and _has_gt(case):
                continue
            else:
                self.pairs.append((case.name, views[0], views[1]))
        self._finish_scan()

    def _load_view(self, path: Path) -> torch.Tensor:
        return to_tensor(load_rgb(path), self.size)  # [3, h, w]


def _has_gt(case: Path) -> bool:
    if any(case.glob("disp_gt.*")) or any(case.glob("depth_gt.*")):
        return True
    manifest = case / "manifest.json"
    if manifest.is_file():
        try:
            return json.loads(manifest.read_text()).get("ground_truth") is not None
        except (OSError, ValueError):
            return True  # unreadable: assume it may hold GT, never train on it
    return False
