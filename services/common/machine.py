"""What CPU a benchmark ran on, in one line.

Machines of the same kind differ by several times in float32 matmul speed (an AVX2 core with
128-bit FPUs against one with AVX-512 and AMX), so every benchmark header names the processor and
the vector extensions torch can use, beside the peak it measures.
"""

from __future__ import annotations

import os
from pathlib import Path

# the extensions that decide float32 / bfloat16 matmul speed, in the order they are printed
_VECTOR_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def describe_cpu(cpuinfo: str | None = None) -> str:
    """``"<model name>, <n> CPUs, <flags>"`` from ``/proc/cpuinfo`` (or the text given).

    Off Linux, or where the file is unreadable, the model name is ``unknown CPU``.
    """
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    name, flags = "unknown CPU", set()
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        key = key.strip()
        if key == "model name" and name == "unknown CPU":
            name = " ".join(value.split())
        elif key == "flags" and not flags:
            flags = set(value.split())
    vector = [f for f in _VECTOR_FLAGS if f in flags]
    return f"{name}, {os.cpu_count()} CPUs, {' '.join(vector) if vector else 'no AVX2'}"
