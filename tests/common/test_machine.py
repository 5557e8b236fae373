"""The CPU line every benchmark header prints."""

from services.common.machine import describe_cpu

ZEN1 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC   Processor
flags\t\t: fpu sse sse2 avx avx2 fma
processor\t: 1
model name\t: AMD EPYC   Processor
flags\t\t: fpu sse sse2 avx avx2 fma
"""

SAPPHIRE = """processor\t: 0
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: avx avx2 fma avx512f avx512_bf16 amx_bf16 amx_tile amx_int8
"""


def test_names_the_processor_and_the_matmul_extensions_it_has():
    line = describe_cpu(ZEN1)
    assert line.startswith("AMD EPYC Processor, ")
    assert line.endswith("avx2 fma")
    assert "avx512" not in line


def test_a_cpu_with_amx_lists_it_after_avx512():
    assert describe_cpu(SAPPHIRE).endswith("avx2 fma avx512f avx512_bf16 amx_bf16 amx_tile")


def test_an_unreadable_cpuinfo_still_gives_a_line():
    assert describe_cpu("").startswith("unknown CPU, ")
    assert describe_cpu("").endswith("no AVX2")


def test_this_machine_is_described():
    assert "CPUs" in describe_cpu()
