"""The KAIST Multi-Spectral Stereo (MS2) folder layout: where a sequence keeps its pairs, GT and calibration.

    <root>/sync_data/<seq>/rgb/img_left/<id>.png      rectified left images (rgb: 640 x 480)
    <root>/sync_data/<seq>/rgb/img_right/<id>.png     rectified right images, the same ids
    <root>/sync_data/<seq>/calib.npy                  np.save of a dict: K_rgbL, R_rgbR, T_rgbR (mm), nir, thr
    <root>/proj_depth/<seq>/rgb/depth_filtered/<id>.png   sparse GT depth, uint16 = metres x 256, 0 = none
    <root>/test_night_list.txt                        split files: one sequence name per line

Paths only: ``calib.npy`` is read by :func:`dtd_runtime.calibration.formats.read_ms2`, the dataset by
:mod:`dtd_runtime.evaluation.datasets`.
"""

from __future__ import annotations

from pathlib import Path

SYNC_DATA = "sync_data"
PROJ_DEPTH = "proj_depth"
CALIB_FILE = "calib.npy"
#: GT depth folder below proj_depth/<seq>/<modality>/
GT_DIR = "depth_filtered"


def image_dirs(sequence: str | Path, modality: str = "rgb") -> tuple[Path, Path]:
    """The left and right image folders of a sequence folder ``sync_data/<seq>``."""
    base = Path(sequence) / modality
    return base / "img_left", base / "img_right"


def is_sequence(folder: str | Path, modality: str = "rgb") -> bool:
    """True when ``folder`` is an MS2 sequence folder: it holds ``<modality>/img_left`` and ``img_right``."""
    return all(d.is_dir() for d in image_dirs(folder, modality))


def is_root(folder: str | Path) -> bool:
    """True when ``folder`` is an MS2 dataset root: it holds ``sync_data/`` and ``proj_depth/``."""
    return (Path(folder) / SYNC_DATA).is_dir() and (Path(folder) / PROJ_DEPTH).is_dir()


def gt_dir(root: str | Path, sequence: str, modality: str = "rgb") -> Path:
    """The GT depth folder of ``sequence`` under the dataset ``root``."""
    return Path(root) / PROJ_DEPTH / sequence / modality / GT_DIR
