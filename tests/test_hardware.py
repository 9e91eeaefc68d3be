"""`mvd.hardware.describe_cpu`: CPUs a cloud names alike are told apart by family and units."""

from __future__ import annotations

from mvd.hardware import cpu_model, describe_cpu


def block(name: str, family: str, flags: str) -> list[str]:
    return [
        "processor\t: 0\n",
        f"cpu family\t: {family}\n",
        f"model name\t: {name}\n",
        f"flags\t\t: fpu sse2 {flags}\n",
        "\n",
    ]


def test_two_cpus_named_alike_are_told_apart() -> None:
    zen3 = block("AMD EPYC", "25", "fma avx avx2")
    zen5 = block("AMD EPYC", "26", "avx2 avx512f avx512bw avx512_bf16 avx_vnni")
    xeon = block("Intel(R) Xeon(R) Platinum 8481C", "6", "avx2 avx512f avx512_bf16 amx_bf16")
    assert describe_cpu(zen3) == "AMD EPYC (family 25; AVX2)"
    assert describe_cpu(zen5) == "AMD EPYC (family 26; AVX512-BF16, AVX-512, AVX2)"
    assert describe_cpu(xeon).endswith("(family 6; AMX-BF16, AVX512-BF16, AVX-512, AVX2)")
    # the first processor's block names the machine; a later one is not read
    assert describe_cpu(zen3 + block("Other", "1", "")) == describe_cpu(zen3)


def test_a_block_without_flags_or_family_is_the_name_alone() -> None:
    assert describe_cpu(["model name : Some CPU\n"]) == "Some CPU"
    assert describe_cpu([]) != ""  # platform.processor() or "unknown CPU"
    assert cpu_model()
