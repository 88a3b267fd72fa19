"""The platform a run was made on: what decides whether two runs can be equal bit for bit.

The same configuration gives bit-identical runs on one machine (same process or not, in process
or distributed). Across machines it does not: the floating-point rounding of a run depends on
- the CPU's vector units as the libraries use them at run time: OpenBLAS picks its kernels
  for the CPU it finds (numpy's matrix products: `Haswell` on an AVX2 CPU, `SkylakeX` on an
  AVX-512 one, with other FMA orders), numpy dispatches its loops to the highest SIMD level
  the CPU has (`X86_V3` = AVX2, `X86_V4` = AVX-512);
- the wheels: another MuJoCo, Pinocchio or numpy release may compute the same step another
  way (measured here: mujoco 4.0.1 and 4.2.0 give case 1 different state hashes on one CPU);
- the environment variables that override those choices (OPENBLAS_CORETYPE, ...).
Measured on one AMD EPYC (AVX2): numba's kernels gave the same bits with NUMBA_CPU_NAME=generic
as for the host CPU, and OPENBLAS_CORETYPE=Sandybridge or Prescott changed every state hash.

`Platform.key` is a digest of all of that (the CPU's model name too: over-inclusive on purpose,
so two machines with one key can be expected to agree bit for bit; two keys may still agree).
`versions.json` keeps the whole record (coop.results.rundir), `coop replay` compares keys.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib
import json
import os
import platform
from dataclasses import asdict, dataclass, field
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any

# Distributions whose release can change the numbers of a run: the platform's libraries.
NUMERIC_PACKAGES = ("numpy", "pin", "mujoco", "mujoco-core", "numba", "llvmlite")
# Those and the ones that carry the values (transport, codec) and this package: versions.json.
KEY_PACKAGES = (*NUMERIC_PACKAGES, "eclipse-zenoh", "msgpack", "coop-manipulation")
# Environment variables that change which kernels the numerical libraries run.
KERNEL_ENV = (
    "OPENBLAS_CORETYPE",
    "NPY_DISABLE_CPU_FEATURES",
    "NPY_ENABLE_CPU_FEATURES",
    "NUMBA_CPU_NAME",
    "NUMBA_CPU_FEATURES",
    "MKL_CBWR",
)


@dataclass(frozen=True)
class Platform:
    """Where a run was computed. `blas_core`: the kernel family OpenBLAS chose at run time
    (None where numpy does not use OpenBLAS); `numpy_simd`: the highest SIMD target of numpy's
    dispatched loops that this CPU runs; `libraries`: python's and NUMERIC_PACKAGES' versions;
    `env`: the KERNEL_ENV variables set."""

    machine: str
    cpu: str
    blas_core: str | None
    numpy_simd: str | None
    libraries: dict[str, str | None] = field(default_factory=dict)
    env: dict[str, str] = field(default_factory=dict)

    @property
    def key(self) -> str:
        """12 hex digits over every field: equal keys, expect equal bits."""
        text = json.dumps(asdict(self), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    def describe(self) -> str:
        """One line: 'AMD EPYC (x86_64, OpenBLAS Haswell, numpy X86_V3, mujoco 4.2.0)'."""
        parts = [self.machine]
        if self.blas_core:
            parts.append(f"OpenBLAS {self.blas_core}")
        if self.numpy_simd:
            parts.append(f"numpy {self.numpy_simd}")
        for name in ("numpy", "mujoco", "pin"):
            if self.libraries.get(name):
                parts.append(f"{name} {self.libraries[name]}")
        parts += [f"{k}={v}" for k, v in sorted(self.env.items())]
        return f"{self.cpu} ({', '.join(parts)})"

    def differences(self, other: Platform) -> list[str]:
        """What differs from `other`, in words ('cpu: Intel Xeon -> AMD EPYC', ...)."""
        out = []
        for name in ("machine", "cpu", "blas_core", "numpy_simd"):
            a, b = getattr(other, name), getattr(self, name)
            if a != b:
                out.append(f"{name}: {a} -> {b}")
        for table in ("libraries", "env"):
            a, b = getattr(other, table), getattr(self, table)
            for k in sorted(set(a) | set(b)):
                if a.get(k) != b.get(k):
                    out.append(f"{k}: {a.get(k)} -> {b.get(k)}")
        return out

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "key": self.key}

    @classmethod
    def from_json(cls, data: object) -> Platform | None:
        """The platform of a versions.json's "platform" entry; None if absent or malformed
        (records made before it was written)."""
        if not isinstance(data, dict):
            return None
        try:
            return cls(
                machine=str(data["machine"]),
                cpu=str(data["cpu"]),
                blas_core=data.get("blas_core"),
                numpy_simd=data.get("numpy_simd"),
                libraries=dict(data.get("libraries") or {}),
                env=dict(data.get("env") or {}),
            )
        except (KeyError, TypeError, ValueError):
            return None


def package_versions(names: tuple[str, ...] = KEY_PACKAGES) -> dict[str, str | None]:
    """python's and the distributions' versions (None: not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux), else what the platform module says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("model name", "Model", "Hardware") and value.strip():
                return " ".join(value.split())
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def openblas_core() -> str | None:
    """The kernel family of the OpenBLAS that numpy loaded, as OpenBLAS names it ('Haswell'),
    or None (another BLAS, or not found in this process's mapped libraries)."""
    import numpy  # noqa: F401  # loads its BLAS

    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return None
    libs = sorted({line.split()[-1] for line in maps.splitlines() if "openblas" in line.lower()})
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for symbol in (
            "scipy_openblas_get_corename64_",
            "scipy_openblas_get_corename",
            "openblas_get_corename64_",
            "openblas_get_corename",
        ):
            fn = getattr(lib, symbol, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                name = fn()
                return name.decode() if name else None
    return None


def numpy_simd() -> str | None:
    """The highest of numpy's dispatch targets that this CPU supports ('X86_V3'), or its
    baseline where it dispatches to none."""
    try:
        umath = importlib.import_module("numpy._core._multiarray_umath")
        features: dict[str, bool] = umath.__cpu_features__
        dispatch: list[str] = list(umath.__cpu_dispatch__)
        baseline: list[str] = list(umath.__cpu_baseline__)
    except (ImportError, AttributeError):
        return None
    usable = [t for t in dispatch if features.get(t)]
    if usable:
        return usable[-1]  # numpy lists its targets lowest first
    return baseline[-1] if baseline else None


@cache
def current() -> Platform:
    """This process's platform (read once)."""
    return Platform(
        machine=platform.machine(),
        cpu=cpu_name(),
        blas_core=openblas_core(),
        numpy_simd=numpy_simd(),
        libraries=package_versions(NUMERIC_PACKAGES),
        env={k: os.environ[k] for k in KERNEL_ENV if os.environ.get(k)},
    )
