"""The platform signature that goldens are stored with (sdp/machine.py)."""

from __future__ import annotations

import torch

from sdp.machine import platform_signature, same_platform


def test_the_signature_names_cpu_isa_torch_and_blas() -> None:
    sig = platform_signature()
    assert set(sig) == {"cpu_vendor", "isa", "cpu_capability", "torch", "blas", "sdp", "moe_kernel"}
    assert sig["torch"] == torch.__version__ and sig["isa"] and sig["blas"] != ""
    assert all(isinstance(v, str) and v for v in sig.values())


def test_same_platform_needs_every_field_and_a_known_signature() -> None:
    here = platform_signature()
    assert same_platform(here, dict(here))
    other_vendor = "GenuineIntel" if here["cpu_vendor"] == "AuthenticAMD" else "AuthenticAMD"
    assert not same_platform(here, {**here, "cpu_vendor": other_vendor})
    assert not same_platform(here, {**here, "torch": "2.4.0"})
    assert not same_platform(None, here) and not same_platform(here, None)
