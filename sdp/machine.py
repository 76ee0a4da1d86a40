"""The platform signature: what decides the last bits of a CPU forward pass.

Golden actions are bit-exact only on the platform that computed them: the CPU vendor and ISA pick
the BLAS kernels (AMD and Intel round some GEMMs differently), and torch and BLAS versions change
kernels between releases, and so does the MoE inference kernel in use (sdp.kernels: native, or the
torch fallback where no C compiler is found). A golden is stored with the signature of the machine that made it, so a
difference against it can be read as a cross-platform number or as a real change.
"""

from __future__ import annotations

import functools
import platform
import re
from pathlib import Path
from typing import Any

import torch

import sdp


def _cpu_vendor() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return platform.processor() or "unknown"
    m = re.search(r"^(?:vendor_id|CPU implementer)\s*:\s*(.+)$", text, re.MULTILINE)
    return m.group(1).strip() if m else (platform.processor() or "unknown")


def cpu_model() -> str:
    """The CPU's model name (e.g. "Intel(R) Xeon(R) Processor"), for benchmark records."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return platform.processor() or platform.machine()
    m = re.search(r"^model name\s*:\s*(.+)$", text, re.MULTILINE)
    return m.group(1).strip() if m else (platform.processor() or platform.machine())


@functools.cache
def has_amx_bf16() -> bool:
    """Whether the CPU has AMX bf16 tiles (Linux's `amx_bf16` flag). torch's get_cpu_capability()
    says "AVX512" on such hosts too, so it cannot tell them apart."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return False
    m = re.search(r"^flags\s*:\s*(.+)$", text, re.MULTILINE)
    return bool(m) and "amx_bf16" in m.group(1).split()


def _blas() -> str:
    """The BLAS torch was built with, and its version, from torch's build configuration."""
    config = torch.__config__.show()
    for pattern in (r"Math Kernel Library Version ([^\s]+)", r"OpenBLAS ([^\s,]+)"):
        m = re.search(pattern, config)
        if m:
            return ("mkl " if "Math Kernel" in pattern else "openblas ") + m.group(1)
    m = re.search(r"BLAS_INFO=([^,\s]+)", config)
    return m.group(1) if m else "unknown"


@functools.cache
def platform_signature() -> dict[str, Any]:
    """{"cpu_vendor", "isa", "cpu_capability", "torch", "blas", "sdp", "moe_kernel"} of this process's
    machine."""
    from sdp import kernels

    return {
        "cpu_vendor": _cpu_vendor(),
        "isa": platform.machine(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch": torch.__version__,
        "blas": _blas(),
        "sdp": sdp.__version__,
        "moe_kernel": kernels.kernel_name(),
    }


def same_platform(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    """Whether two signatures name the same platform. An unknown one (None: a golden stored before
    signatures were kept) is never the same."""
    return a is not None and b is not None and dict(a) == dict(b)
