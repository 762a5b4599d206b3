"""The machine line every report, table and results file records (``rpt_torchrl.machine``)."""

from __future__ import annotations

import importlib.metadata
import os

import pytest

from rpt_torchrl.machine import cpu_description, machine_description

EPYC = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse2 avx avx2 fma\n\nprocessor\t: 1\nmodel name\t: other\n"


@pytest.mark.parametrize(("flags", "expected"), [
    ("sse2 avx avx2", "AVX2"),
    ("avx2 avx512f avx512bw", "AVX-512"),
    ("avx2 avx512f amx_tile amx_bf16", "AVX-512, AMX"),
    ("sse2 sse4_2", "no AVX2"),
])
def test_the_cpu_is_named_with_the_vector_extensions_that_change_its_numerics(flags, expected):
    assert cpu_description(f"model name : Some CPU\nflags : {flags}\n") == f"Some CPU ({expected})"


def test_the_first_processors_entry_names_the_cpu():
    assert cpu_description(EPYC) == "AMD EPYC (AVX2)"


def test_the_machine_line_names_cores_and_the_simulators_release():
    line = machine_description()
    assert f"{os.cpu_count()} CPU cores" in line
    assert f"mujoco {importlib.metadata.version('mujoco')}" in line
    assert f"dm-control {importlib.metadata.version('dm-control')}" in line
    assert cpu_description() in line


def test_a_cuda_that_cannot_name_its_device_does_not_fail_the_record(monkeypatch):
    import torch

    from rpt_torchrl.machine import accelerator_description

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # as tests that fake CUDA generators do

    def unnamed(device=None):
        raise RuntimeError("no CUDA driver")

    monkeypatch.setattr(torch.cuda, "get_device_name", unnamed)
    assert accelerator_description() == "an unnamed CUDA device"
    assert "an unnamed CUDA device" in machine_description()
