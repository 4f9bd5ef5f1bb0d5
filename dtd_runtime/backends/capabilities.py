"""What this CPU offers the network backends, read without torch: instruction-set flags and OpenVINO's view.

    from dtd_runtime.backends import capabilities
    caps = capabilities.cpu_capabilities()      # CpuCapabilities, cached after the first call
    caps.cpu_class                              # "amx", "avx512-bf16", "vnni", "avx512", "avx2" or "baseline"
    caps.native_bf16                            # OpenVINO's OPTIMIZATION_CAPABILITIES has BF16 (else the flags)

:func:`cpu_capabilities` is the one query the fast mode (:mod:`dtd_runtime.fast`) asks; tests
replace it (``monkeypatch.setattr(capabilities, "cpu_capabilities", lambda: CpuCapabilities(...))``)
to simulate another CPU. Flags come from ``/proc/cpuinfo`` (Linux; elsewhere none are known and
the class is "baseline" unless OpenVINO reports bf16). OpenVINO is asked only when it is installed
(creating its ``Core`` takes about a second, so the answer is cached).
"""

from __future__ import annotations

import functools
import importlib.util
import logging
from dataclasses import dataclass

log = logging.getLogger(__name__)

#: the /proc/cpuinfo flags the fast mode looks at
FLAGS = ("amx_bf16", "amx_int8", "avx512_bf16", "avx512_vnni", "avx_vnni", "avx512f", "avx2", "fma")
#: CPU classes, most capable first; each fast-mode speed order is per class
CPU_CLASSES = {
    "amx": "AMX (amx_bf16): native bf16 and int8 tile products",
    "avx512-bf16": "native bf16 without AMX (avx512_bf16)",
    "vnni": "int8 dot products (avx512_vnni or avx_vnni), no native bf16",
    "avx512": "AVX-512 without VNNI or bf16",
    "avx2": "AVX2 (+FMA) only: no AVX-512, no VNNI, no native bf16",
    "baseline": "none of the above known",
}


@dataclass(frozen=True)
class CpuCapabilities:
    """What one CPU offers: its model name, the :data:`FLAGS` it has, OpenVINO's CPU capabilities.

    ``openvino``: ``OPTIMIZATION_CAPABILITIES`` of OpenVINO's CPU plugin (e.g. ``("FP32", "INT8",
    "BIN", "EXPORT_IMPORT")``); None when OpenVINO is not installed or did not answer.
    """

    model: str = ""
    flags: frozenset[str] = frozenset()
    openvino: tuple[str, ...] | None = None

    @property
    def native_bf16(self) -> bool:
        """bf16 arithmetic in hardware: OpenVINO reports BF16 (when asked), else amx_bf16 / avx512_bf16."""
        if self.openvino is not None:
            return "BF16" in self.openvino
        return bool({"amx_bf16", "avx512_bf16"} & self.flags)

    @property
    def vnni(self) -> bool:
        """int8 dot-product instructions (avx512_vnni, avx_vnni) or AMX int8 tiles."""
        return bool({"avx512_vnni", "avx_vnni", "amx_int8"} & self.flags)

    @property
    def cpu_class(self) -> str:
        """One of :data:`CPU_CLASSES`, the most capable that applies."""
        if self.native_bf16:
            return "amx" if "amx_bf16" in self.flags else "avx512-bf16"
        if self.vnni:
            return "vnni"
        if "avx512f" in self.flags:
            return "avx512"
        return "avx2" if "avx2" in self.flags else "baseline"

    def describe(self) -> str:
        """Short words for log lines: ``'avx2: no native bf16, no VNNI'``."""
        words = [self.cpu_class]
        if not self.native_bf16:
            words.append("no native bf16" + (" (OpenVINO capabilities " + ",".join(self.openvino) + ")"
                                             if self.openvino is not None else ""))
        if not self.vnni:
            words.append("no VNNI")
        return words[0] + (": " + ", ".join(words[1:]) if len(words) > 1 else "")

    def to_dict(self) -> dict:
        return {"model": self.model, "flags": sorted(self.flags), "openvino": None if self.openvino is None
                else list(self.openvino), "cpu_class": self.cpu_class, "native_bf16": self.native_bf16,
                "vnni": self.vnni}


def read_cpuinfo(path: str = "/proc/cpuinfo") -> tuple[str, frozenset[str]]:
    """(model name, the :data:`FLAGS` present) of the first processor in ``path``; ("", {}) if unreadable."""
    model, flags = "", frozenset()
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and not model:
                    model = value.strip()
                elif key == "flags" and not flags:
                    flags = frozenset(value.split()) & frozenset(FLAGS)
                if model and flags:
                    break
    except OSError:
        pass
    return model, flags


def openvino_capabilities() -> tuple[str, ...] | None:
    """OpenVINO CPU plugin's ``OPTIMIZATION_CAPABILITIES``; None without OpenVINO or when it fails."""
    if importlib.util.find_spec("openvino") is None:
        return None
    try:
        import openvino

        return tuple(str(c) for c in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
    except Exception as exc:  # OpenVINO's own exception types: treat as unknown
        log.debug("OpenVINO CPU capabilities unavailable: %s", exc)
        return None


@functools.lru_cache(maxsize=1)
def _query() -> CpuCapabilities:
    model, flags = read_cpuinfo()
    return CpuCapabilities(model=model, flags=flags, openvino=openvino_capabilities())


def cpu_capabilities() -> CpuCapabilities:
    """This machine's :class:`CpuCapabilities` (cached); the function tests monkeypatch."""
    return _query()
