"""`StereoDepth`: images in, disparity / depth / mask out.

Pipeline of :meth:`StereoDepth.predict`:

1. check the pair (numpy uint8/uint16/float, gray/RGB/RGBA, same size,
   at least ``MIN_SIDE`` px, at most ``max_pixels``);
2. rectify with the calibration's maps when it describes a raw rig;
3. normalise to float RGB [0, 1] (:func:`dtd_runtime.io.image.pair_float_rgb`;
   a uint16 pair shares one bit depth);
4. crop the bottom ``crop_bottom`` fraction of rows (e.g. 0.2 drops a car
   bonnet, as the DTD authors keep the top 4/5 of RobotCar frames);
5. network (a :mod:`dtd_runtime.backends` backend: onnxruntime or OpenVINO): resize to the model's input size, run, scale disparity by
   (cropped width / network width) and resize it back with valid-normalised
   interpolation; SGM: match at full resolution;
6. cropped rows get disparity 0 and mask False; depth = fx * B / (d + doffs),
   0 where d <= eps.

Instances hold only read-only state (session, maps built once under a
lock), so ``predict`` may be called from several threads at once.
"""

from __future__ import annotations

import numbers
import os
import time
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Mapping, Sequence

import cv2
import numpy as np

from dtd_runtime.backends import backend_info, check_fast_providers, check_providers, new_backend, resolve_precision
from dtd_runtime.backends.base import NetworkBackend
from dtd_runtime.backends.providers import ProviderSpec
from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.model.contract import FAST
from dtd_runtime.errors import InputError, UsageError
from dtd_runtime.fast import new_fast_backend
from dtd_runtime.geometry import disparity_to_depth, resize_disparity
from dtd_runtime.io.image import check_image, pair_float_rgb
from dtd_runtime.limits import DEFAULT_MAX_PIXELS, check_pixels
from dtd_runtime.sgm import SGMParams, sgm_disparity

if TYPE_CHECKING:
    from dtd_runtime.fast import FastChoice, FastContract

#: smallest image side accepted, px
MIN_SIDE = 32
#: an ONNX model may upsample the (cropped) image at most this much per axis
MAX_UPSAMPLING = 4.0
#: disparities at or below this are invalid for depth, px
DISPARITY_EPS = 1e-3


@dataclass(frozen=True)
class StereoResult:
    """Output of :meth:`StereoDepth.predict`; arrays are read-only, all of shape (H, W) of the rectified input.

    ``disparity``: float32 px, positive, left-referenced, 0 where invalid;
    ``depth``: float32 metres, 0 where invalid, None without calibration;
    ``mask``: bool, True where the disparity is valid;
    ``timings``: seconds per stage (rectify, preprocess, inference, postprocess, depth, total);
    ``feature_mask``: bool, the DTD network's feature-distance mask (True where the feature is
    distinctive enough to be matched directly, False where the disparity comes from
    propagation); None for SGM.
    ``left_rgb``: float32 RGB in [0, 1] of shape (H, W, 3), the rectified, normalised left image
    the disparity refers to (uncropped), for outputs that need colours (the PLY point cloud).
    ``provider``: the onnxruntime execution provider that ran the network (e.g.
    "CUDAExecutionProvider"); "" for OpenVINO and SGM.
    """

    disparity: np.ndarray
    depth: np.ndarray | None
    mask: np.ndarray
    timings: Mapping[str, float] = field(default_factory=dict)
    backend: str = ""
    feature_mask: np.ndarray | None = None
    left_rgb: np.ndarray | None = None
    provider: str = ""


def network_input(image: np.ndarray, input_size: tuple[int, int]) -> np.ndarray:
    """Float RGB image of shape (h, w, 3) -> the network input of shape (H, W, 3) for
    ``input_size`` = (W, H), resized as :meth:`StereoDepth.predict` does (area when both sides
    shrink, else bilinear)."""
    net_w, net_h = input_size
    h, w = image.shape[:2]
    interp = cv2.INTER_AREA if (net_w < w and net_h < h) else cv2.INTER_LINEAR
    return cv2.resize(image, (net_w, net_h), interpolation=interp)  # [H, W, 3]


def image_disparity(disp_n: np.ndarray, valid_n: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The network's disparity (px of its input width, positive, left-referenced) and valid mask,
    each of shape (H, W) -> (disparity, mask) at ``size`` = (w, h) of the image, as
    :meth:`StereoDepth.predict` returns them: values rescaled by w / W, valid only above
    :data:`DISPARITY_EPS`, 0 where invalid."""
    return _above_eps(*resize_disparity(disp_n, valid_n, size))  # [h, w] px of the image width


def _above_eps(disp: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(disparity, mask) with the mask True only above :data:`DISPARITY_EPS` and the disparity 0 elsewhere."""
    mask = mask & (disp > DISPARITY_EPS)
    return np.where(mask, disp, 0).astype(np.float32), mask


def _readonly(a: np.ndarray | None) -> np.ndarray | None:
    if a is not None:
        a.setflags(write=False)
    return a


class StereoDepth:
    """Stereo depth with an exported DTD ONNX model (``model=PATH``) or OpenCV SGM (``backend="sgm"``).

    ``backend``: "onnx" (default with a model: onnxruntime), "openvino" (the same
    file on OpenVINO's CPU plugin, optional extra ``[openvino]``) or "sgm".
    ``precision``: "fp32" (default) or, with backend "openvino", "bf16" (AMX) or
    "bf16-encoder" (ViT in bf16, head in fp32); both approximations, see
    :mod:`dtd_runtime.backends.openvino`. ``"fast"``: the fastest configuration this CPU runs
    that meets the accuracy contract (backend, precision and model file: ``model`` or its
    ``.int8.onnx`` beside it), picked by :func:`dtd_runtime.fast.resolve_fast` from the contract
    table ``fast_contract`` (default: the package's, measured on the stand-in model; pass one
    measured on your model), among all backends or only ``backend``'s; :attr:`fast_choice` says
    what it chose and why (also logged at INFO).
    ``cache_dir``: the runtime's compiled-model cache folder (OpenVINO ``CACHE_DIR``,
    onnxruntime's saved optimised model); None: no cache.
    ``providers``: with backend "onnx", onnxruntime execution providers in order of preference
    (``["cuda", "cpu"]``, full names, or (name, options) pairs such as
    ``("tensorrt", {"trt_fp16_enable": True})``); default the CPU provider; no silent fallback,
    see :mod:`dtd_runtime.backends.providers`.
    ``calibration``: a :class:`StereoCalibration` or a path to a calibration
    file; without one, depth is None. ``color_order``: "rgb" (default) or
    "bgr" (arrays from ``cv2.imread``) for 3/4-channel inputs. ``threads``:
    inference threads (onnxruntime intra-op, OpenVINO's INFERENCE_NUM_THREADS). ``bits``: bit depth of uint16 images
    (None: the smallest of 8/10/12/14/16 holding the pair's peak value; set it
    for video so frames are scaled alike).
    """

    def __init__(self, model: str | os.PathLike | None = None, backend: str | None = None,
                 calibration: StereoCalibration | str | os.PathLike | None = None, threads: int = 2,
                 color_order: str = "rgb", crop_bottom: float = 0.0, sgm_params: SGMParams | None = None,
                 max_pixels: int = DEFAULT_MAX_PIXELS, bits: int | None = None, precision: str = "fp32",
                 providers: Sequence[ProviderSpec] | None = None, cache_dir: str | os.PathLike | None = None,
                 fast_contract: "FastContract | str | os.PathLike | None" = None) -> None:
        if backend is not None:
            backend_info(backend)
        if model is not None and backend == "sgm":
            raise UsageError("give either model=PATH or backend='sgm', not both")
        if model is None and backend != "sgm":
            raise UsageError("no model: pass model=PATH (an exported DTD .onnx) or backend='sgm'")
        precision = resolve_precision(backend, precision)
        if precision != FAST and fast_contract is not None:
            raise UsageError(f"fast_contract goes with precision={FAST!r}, not precision={precision!r}")
        check_providers(backend or "onnx", providers)
        if color_order not in ("rgb", "bgr"):
            raise UsageError(f"color_order={color_order!r}, expected 'rgb' or 'bgr'")
        if not isinstance(crop_bottom, numbers.Real) or isinstance(crop_bottom, bool) or not 0.0 <= crop_bottom < 0.9:
            raise UsageError(f"crop_bottom={crop_bottom!r} must be a number in [0, 0.9)")
        if bits is not None and (not isinstance(bits, numbers.Integral) or bits not in (8, 10, 12, 14, 16)):
            raise UsageError(f"bits={bits!r}, expected 8, 10, 12, 14 or 16")
        for name, value in (("threads", threads), ("max_pixels", max_pixels)):
            if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
                raise UsageError(f"{name}={value!r} must be an integer >= 1")
        if sgm_params is not None and not isinstance(sgm_params, SGMParams):
            raise UsageError(f"sgm_params must be a dtd_runtime.sgm.SGMParams, got {type(sgm_params).__name__}")
        if model is not None and not isinstance(model, (str, os.PathLike)):
            raise UsageError(f"model must be a path to an exported DTD .onnx, got {type(model).__name__}")
        if isinstance(calibration, (str, os.PathLike)):
            calibration = StereoCalibration.from_file(calibration)
        elif calibration is not None and not isinstance(calibration, StereoCalibration):
            raise UsageError(f"calibration must be a StereoCalibration or a calibration file path, "
                             f"got {type(calibration).__name__}")
        self.calibration = calibration
        self.rectifier = calibration.rectifier() if calibration is not None and calibration.needs_rectification else None
        self.color_order = color_order
        self.crop_bottom = float(crop_bottom)
        self.max_pixels = int(max_pixels)
        self.bits = None if bits is None else int(bits)
        self.sgm_params = sgm_params or SGMParams()
        #: the network backend (None for SGM), from :func:`dtd_runtime.backends.new_backend`
        self.network: NetworkBackend | None = None
        if model is not None:
            if precision == FAST:
                check_fast_providers(providers)
                self.network = new_fast_backend(model, backend=backend, threads=threads, cache_dir=cache_dir,
                                                contract=fast_contract)
            else:
                self.network = new_backend(backend or "onnx", model, threads=threads, precision=precision,
                                           providers=providers, cache_dir=cache_dir)
        #: the registry name of the backend that runs: one of dtd_runtime.backends.BACKENDS
        self.backend = "sgm" if self.network is None else self.network.name
        #: "fp32"/"int8" (the model file's, onnxruntime), "fp32"/"bf16"/"bf16-encoder" (OpenVINO) or "classical" (SGM)
        self.precision = "classical" if self.network is None else self.network.precision
        #: the onnxruntime execution provider that runs the network ("" for OpenVINO and SGM)
        self.provider = "" if self.network is None else self.network.provider

    @property
    def fast_choice(self) -> "FastChoice | None":
        """With ``precision="fast"``: the configuration chosen, why, and its contract figures
        (:class:`dtd_runtime.fast.FastChoice`, frozen); None for an explicit precision."""
        return None if self.network is None else self.network.fast_choice

    def _check_pair(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        left, right = check_image(left, "left image"), check_image(right, "right image")
        if left.shape[:2] != right.shape[:2]:
            raise InputError(f"left image is {left.shape[1]}x{left.shape[0]} but right image is "
                             f"{right.shape[1]}x{right.shape[0]}; they must match")
        if left.dtype != right.dtype:
            raise InputError(f"left image is {left.dtype} but right image is {right.dtype}; they must match")
        h, w = left.shape[:2]
        check_pixels(w, h, self.max_pixels)
        if min(h, w) < MIN_SIDE:
            raise InputError(f"image of {w}x{h} is too small (each side must be >= {MIN_SIDE} px)")
        return left, right

    def predict(self, left: np.ndarray, right: np.ndarray) -> StereoResult:
        """Disparity, depth and mask of a stereo pair; see the module docstring for the pipeline."""
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        left, right = self._check_pair(left, right)
        if self.rectifier is not None:
            left, right = self.rectifier(left, right)
        t1 = time.perf_counter()
        timings["rectify"] = t1 - t0
        left_rgb, right_f = pair_float_rgb(left, right, bits=self.bits, color_order=self.color_order)  # [H, W, 3]
        left_rgb = _readonly(left_rgb)  # kept in the result
        h, w = left_rgb.shape[:2]
        keep = h - int(round(h * self.crop_bottom))
        left_f, right_f = left_rgb[:keep], right_f[:keep]
        if self.network is not None:
            net_w, net_h = self.network.input_size
            if keep * MAX_UPSAMPLING < net_h or w * MAX_UPSAMPLING < net_w:
                raise InputError(f"image region of {w}x{keep} is too small for the model's {net_w}x{net_h} input "
                                 f"(at most {MAX_UPSAMPLING:g}x upsampling)")
            left_n = network_input(left_f, (net_w, net_h))  # [h, w, 3]
            right_n = network_input(right_f, (net_w, net_h))  # [h, w, 3]
            t2 = time.perf_counter()
            timings["preprocess"] = t2 - t1
            disp_n, mask_n, feat_n = self.network.run(left_n, right_n)
            t3 = time.perf_counter()
            timings["inference"] = t3 - t2
            disp_c, mask_c = image_disparity(disp_n, mask_n, (w, keep))  # scales values by w / net_w
            feature_mask = np.zeros((h, w), bool)
            feature_mask[:keep] = cv2.resize(feat_n.astype(np.uint8), (w, keep), interpolation=cv2.INTER_NEAREST) > 0
        else:
            t2 = time.perf_counter()
            timings["preprocess"] = t2 - t1
            disp_c, mask_c = sgm_disparity(left_f, right_f, self.sgm_params)
            feature_mask = None
            t3 = time.perf_counter()
            timings["inference"] = t3 - t2
            disp_c, mask_c = _above_eps(disp_c, mask_c)
        disp = np.zeros((h, w), np.float32)
        mask = np.zeros((h, w), bool)
        disp[:keep], mask[:keep] = disp_c, mask_c  # both valid only above DISPARITY_EPS, 0 elsewhere
        t4 = time.perf_counter()
        timings["postprocess"] = t4 - t3
        depth = None
        if self.calibration is not None:
            c = self.calibration
            depth = disparity_to_depth(disp, c.fx, c.baseline, c.doffs, eps=DISPARITY_EPS)
        t5 = time.perf_counter()
        timings["depth"] = t5 - t4
        timings["total"] = t5 - t0
        return StereoResult(disparity=_readonly(disp), depth=_readonly(depth), mask=_readonly(mask),
                            timings=MappingProxyType(timings), backend=self.backend,
                            feature_mask=_readonly(feature_mask), left_rgb=left_rgb, provider=self.provider)
