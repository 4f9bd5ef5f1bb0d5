"""Where the shared fixtures live (../shared, or $DTD_SHARED) and what a missing one does.

Locally a missing fixture skips its test, with the path in the reason (shown by `-ra`). Under CI
(`CI` truthy) or with `DTD_REQUIRE_FIXTURES=1` it fails the test instead, so a run without the
fixtures cannot pass by skipping them.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DTD_SHARED", REPO.parent / "shared"))
REFERENCE = SHARED / "reference"
STEREO = SHARED / "data" / "stereo"
SPLITS = SHARED / "data" / "robotcar-splits"

REQUIRE_VARS = ("CI", "DTD_REQUIRE_FIXTURES")
_FALSE = {"", "0", "false", "no", "off"}


def fixtures_required() -> str | None:
    """The first of CI / DTD_REQUIRE_FIXTURES set to a true value ("NAME=value"), or None."""
    for name in REQUIRE_VARS:
        value = os.environ.get(name, "")
        if value.strip().lower() not in _FALSE:
            return f"{name}={value}"
    return None


def require_fixture(path: Path, what: str = "fixture") -> Path:
    """`path` if it exists; otherwise skip the test, or fail it when fixtures are required."""
    if path.exists():
        return path
    required = fixtures_required()
    if required:
        pytest.fail(f"{what} missing: {path} ({required} requires every fixture; set DTD_SHARED "
                    f"to the folder holding reference/ and data/)", pytrace=False)
    pytest.skip(f"{what} not found: {path} (set DTD_SHARED; CI=true or DTD_REQUIRE_FIXTURES=1 "
                f"makes this a failure)")


#: torch's kernel ISA (``torch.backends.cpu.get_cpu_capability()``) where the shared reference was
#: recorded and our torch model reproduced it bit for bit (Intel Xeon, AVX-512); kernels of other
#: ISAs sum fp32 in another order
RECORDED_CPU_CAPABILITY = "AVX512"
#: the recording CPU's vendor (``vendor_id`` of /proc/cpuinfo): the ISA alone does not fix the
#: order; an AMD EPYC with AVX-512 (family 26, 2026-12-20) runs torch's AVX512 kernels and its
#: projector outputs differ by 7e-7, as on an AVX2-only AMD EPYC
RECORDED_CPU_VENDOR = "GenuineIntel"


def cpu_vendor() -> str | None:
    """``vendor_id`` of /proc/cpuinfo (e.g. "GenuineIntel", "AuthenticAMD"), None where unreadable."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("vendor_id"):
            return line.split(":", 1)[1].strip()
    return None


def on_recorded_cpu() -> bool:
    """True where torch should reproduce the shared reference bit for bit: the recording's kernel
    ISA on the recording's CPU vendor."""
    import torch

    return torch.backends.cpu.get_cpu_capability() == RECORDED_CPU_CAPABILITY and cpu_vendor() == RECORDED_CPU_VENDOR
