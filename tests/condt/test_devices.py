"""Which device a run trains on and why (`condt.devices`): the whole table, with CUDA facts as
a GPU node, a CPU node and a node whose declared GPU torch cannot use would give them."""

from __future__ import annotations

import logging

import pytest
import torch

from condt.devices import CudaFacts, DeviceUnavailable, choose_device

GPU = CudaFacts(True, 1, "2.13.0", "12.8", "0")
CPU_BUILD = CudaFacts(False, 0, "2.13.0+cpu", None, "0")  # Ray named a GPU; this torch cannot use it
HIDDEN = CudaFacts(False, 0, "2.13.0", "12.8", "")  # a trial that reserved none: shown none


def test_what_torch_says_here_is_what_the_choice_reads():
    here = CudaFacts.probe()
    assert here.available == torch.cuda.is_available() and here.built_with == torch.version.cuda
    assert choose_device("auto").device == ("cuda" if here.available else "cpu")


def test_auto_by_hand_takes_cuda_where_torch_sees_it_else_the_cpu_saying_why():
    assert choose_device("auto", cuda=GPU).device == "cuda"
    cpu = choose_device("auto", cuda=CPU_BUILD)
    assert cpu.device == "cpu" and "CPU-only build" in cpu.reason and cpu.gpus_reserved is None
    assert "gpus_reserved" not in cpu.facts() and cpu.facts()["device_reason"] == cpu.reason


def test_auto_under_a_scheduler_follows_the_reservation():
    half = choose_device("auto", 0.5, cuda=GPU)
    assert (half.device, half.gpus_reserved) == ("cuda", 0.5)
    assert half.reason == "auto: the trial reserved 0.5 GPU; torch sees it (CUDA_VISIBLE_DEVICES '0')"
    assert half.facts() == {"device": "cuda", "device_reason": half.reason, "gpus_reserved": 0.5}
    none = choose_device("auto", 0, cuda=HIDDEN)
    assert none.device == "cpu" and "reserved no GPU" in none.reason
    assert none.reason.endswith("(CUDA_VISIBLE_DEVICES '')")


def test_auto_with_a_reserved_gpu_torch_cannot_use_falls_back_to_the_cpu_and_says_so(caplog):
    with caplog.at_level(logging.WARNING, logger="condt.devices"):
        choice = choose_device("auto", 0.5, cuda=CPU_BUILD)
    assert choice.device == "cpu"
    for words in ("reserved 0.5 GPU", "CPU-only build", "the GPU stays idle", "install a CUDA build"):
        assert words in choice.reason, words
    assert "the GPU stays idle" in caplog.text


def test_cuda_by_name_is_an_error_that_says_what_is_missing_where_there_is_none():
    assert choose_device("cuda:0", 1, cuda=GPU).device == "cuda:0"
    with pytest.raises(DeviceUnavailable, match="CPU-only build.*set device to 'auto' or 'cpu'"):
        choose_device("cuda", 1, cuda=CPU_BUILD)
    with pytest.raises(DeviceUnavailable, match="CUDA_VISIBLE_DEVICES is empty"):
        choose_device("cuda", cuda=HIDDEN)
    assert choose_device("cpu", 0.25, cuda=GPU).device == "cpu"  # asked for: kept
