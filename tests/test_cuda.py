"""Bounds on CUDA tensors agree with the CPU (runs only where a GPU exists)."""

import pytest
import torch

import reachopt as ro
from reachopt.workflows.reach_problems import REACH_PROBLEMS

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


@pytest.mark.parametrize("method", ["ibp", "crown", "alpha-crown"])
def test_reach_on_cuda_matches_cpu(method):
    loop, x0 = REACH_PROBLEMS["unicycle"].build(seed=0, dtype=torch.float64)
    cpu = ro.reach(loop, x0, 4, method=method)
    gpu = ro.reach(loop.to("cuda"), x0.to(device="cuda"), 4, method=method)
    for a, b in zip(cpu, gpu, strict=True):
        assert b.lower.device.type == "cuda"
        assert torch.allclose(a.lower, b.lower.cpu(), atol=1e-9) and torch.allclose(a.upper, b.upper.cpu(), atol=1e-9)
