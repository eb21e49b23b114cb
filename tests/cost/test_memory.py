"""Peak memory: the profiler tensor peak on known-answer workloads, weight bytes, the measured step."""

from __future__ import annotations

import pytest
import torch

from tokenbench.cost.memory import measure_peak_memory, peak_tensor_bytes, weight_bytes

MIB = 2**20


def test_peak_of_known_allocations_is_exact() -> None:
    def workload() -> None:
        a = torch.empty(16 * MIB, dtype=torch.uint8)  # 16 MiB live
        b = torch.empty(8 * MIB // 4, dtype=torch.float32)  # + 8 MiB -> peak 24 MiB
        del a
        c = torch.empty(4 * MIB, dtype=torch.uint8)  # 12 MiB live, below the peak
        del b, c

    assert peak_tensor_bytes(workload) == 24 * MIB
    assert peak_tensor_bytes(workload) == 24 * MIB  # deterministic


def test_peak_counts_transients_not_just_what_survives() -> None:
    kept = []

    def workload() -> None:
        big = torch.zeros(10 * MIB, dtype=torch.uint8)
        kept.append(big[:MIB].clone())  # 1 MiB survives; the 10 MiB buffer is freed
        del big

    assert peak_tensor_bytes(workload) == 11 * MIB


def test_weight_bytes_counts_parameters_and_buffers_once() -> None:
    net = torch.nn.Sequential(torch.nn.Linear(10, 20), torch.nn.BatchNorm1d(20))
    expected = (10 * 20 + 20 + 20 + 20) * 4 + (20 + 20) * 4 + 8  # weights, biases, BN affine + stats + count
    assert weight_bytes(net) == expected
    tied = torch.nn.Sequential(torch.nn.Embedding(7, 3), torch.nn.Linear(3, 7, bias=False))
    tied[1].weight = tied[0].weight
    assert weight_bytes(tied) == 7 * 3 * 4


def test_measure_peak_memory_adds_the_weights() -> None:
    net = torch.nn.Linear(256, 512, bias=False)
    x = torch.zeros(64, 256)

    def forward() -> None:
        with torch.inference_mode():
            net(x)

    peak = measure_peak_memory(forward, net)
    assert peak.device == "cpu" and "profiler" in peak.method
    assert peak.weights == 256 * 512 * 4
    assert peak.activations == 64 * 512 * 4  # the output is the one allocation of this forward


def test_meta_module_is_refused() -> None:
    with torch.device("meta"):
        net = torch.nn.Linear(4, 4)
    with pytest.raises(ValueError, match="meta"):
        measure_peak_memory(lambda: None, net)
