"""The platform a dataset's rows were computed on: CPU, SIMD kernels and library versions.

The same build gives the same bytes only on the same platform: numpy's sin, exp, sorts and sums,
Embree's ray tests and qhull see other last bits on a CPU with other SIMD kernels, and now and
then a decision (a grazing ray, a label at its threshold) flips for one grasp or one pixel. The
manifest records every platform that built its objects (`platform_record`), keyed by
`platform_key`, so a repair on another machine can say why its bytes differ.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import socket
from functools import cache
from importlib import metadata

# Packages whose kernels compute the rows (torch only for the record: the build does not use it).
PACKAGES = ("numpy", "scipy", "trimesh", "open3d", "python-fcl", "manifold3d", "h5py", "torch")
# Environment variables that change which SIMD kernels numpy and oneDNN run.
KERNEL_VARIABLES = ("NPY_DISABLE_CPU_FEATURES", "NPY_ENABLE_CPU_FEATURES", "ONEDNN_MAX_CPU_ISA")


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux, else what `platform` says)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def simd_features() -> list[str]:
    """numpy's names of the SIMD extensions this CPU has, from AVX on (AVX2, AVX512F, ...)."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_features__
    return [name for name, present in __cpu_features__.items()
            if present and name.startswith(("AVX", "FMA", "AMX"))]


def simd_level(features: list[str]) -> str:
    """The x86-64 micro-architecture level these features reach (v4: AVX-512, v3: AVX2)."""
    have = set(features)
    if {"AVX512F", "AVX512CD", "AVX512BW", "AVX512DQ", "AVX512VL"} <= have:
        return "x86-64-v4"
    if {"AVX", "AVX2", "FMA3"} <= have:
        return "x86-64-v3"
    return platform.machine()


@cache
def platform_record() -> dict:
    """This process's platform: CPU, SIMD level, kernel variables, Python and package versions."""
    features = simd_features()
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "cpu": cpu_model(),
        "machine": platform.machine(),
        "simd": simd_level(features),
        "simd_features": features,
        "kernel_variables": {name: os.environ[name] for name in KERNEL_VARIABLES
                             if name in os.environ},
        "python": platform.python_version(),
        "versions": versions,
    }


def platform_key(record: dict | None = None) -> str:
    """12 hex digits naming a platform record (this process's by default)."""
    record = platform_record() if record is None else record
    text = json.dumps(record, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def node_name() -> str:
    """The host name of the machine this process runs on."""
    return socket.gethostname()


def describe(record: dict) -> str:
    """One line: CPU, SIMD level, kernel variables and the versions that matter most."""
    versions = record.get("versions", {})
    packages = ", ".join(f"{name} {versions[name]}" for name in ("numpy", "open3d", "trimesh",
                                                                 "python-fcl", "torch")
                         if versions.get(name))
    variables = " ".join(f"{k}={v}" for k, v in record.get("kernel_variables", {}).items())
    return (f"{record.get('cpu')} ({record.get('simd')}{', ' + variables if variables else ''}); "
            f"Python {record.get('python')}, {packages}")
