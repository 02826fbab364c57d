"""Monte-Carlo inner bounds, and the base class of verifiers that give inner bounds.

An inner bound is the box hull of states that true trajectories really reach: every point found is
reached, so the true reachable box contains it -- the opposite of a proof (``capabilities.sound`` is
``False``). Inner bounds are meaningful only along true trajectories from ``X_0``, so these verifiers
follow their own trajectories across the steps of one [`reachopt.reach`][reachopt.reach.tube] call: the stepper
remembers the start set and continues from it while it is handed back the box it returned last.
A box from elsewhere (a first step, a new problem) starts a new search from that box.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import torch

from ..errors import InvalidSetError
from ..reach.interface import AbstractVerifier, Capabilities, StepResult
from ..reach.tube import ReachTube
from ..sets import Box

__all__ = ["AbstractInnerVerifier", "InnerSearch", "Sampling", "loop_dtype"]

INNER_STATUS = "inner bound (not a proof)"


def loop_dtype(loop, default: torch.dtype) -> torch.dtype:
    """Floating dtype of the loop's parameters/buffers (``default`` when it has none)."""
    for t in list(loop.parameters()) + list(loop.buffers()):
        if t.is_floating_point():
            return t.dtype
    return default


def run_search(search: InnerSearch, box: Box, horizon: int, name: str) -> ReachTube:
    """Advance an inner search ``horizon`` steps from ``box``; the tube of boxes it reached."""
    boxes, times, statuses = [box], [], []
    for _ in range(int(horizon)):
        res = search.advance()
        boxes.append(res.box)
        times.append(res.time)
        statuses.append(res.status)
    return ReachTube(boxes, None, name, times, statuses)


class InnerSearch:
    """One search from a start set: [`advance`][reachopt.verifiers.sampling.InnerSearch.advance] returns the inner box
    of the next step."""

    def advance(self) -> StepResult:  # pragma: no cover - abstract
        """Move one step forward along true trajectories; the inner box of that step."""
        raise NotImplementedError


class AbstractInnerVerifier(AbstractVerifier):
    """Base of inner-bound verifiers: subclasses implement
    [`search`][reachopt.verifiers.sampling.AbstractInnerVerifier.search] (one
    [`InnerSearch`][reachopt.verifiers.sampling.InnerSearch])."""

    capabilities: ClassVar[Capabilities] = Capabilities(sound=False)

    def search(self, loop, box: Box) -> InnerSearch:  # pragma: no cover - abstract
        """A new search from the single box ``box``."""
        raise NotImplementedError

    def tube(self, loop, box: Box, horizon: int) -> ReachTube:
        """Inner boxes ``R_0 = box, ..., R_T`` along true trajectories from ``box``."""
        self.check(loop, box)
        if box.lower.dim() != 1:
            raise InvalidSetError("tube() needs a single start box, not a batch")
        return run_search(self.search(loop, box), box, horizon, self.name)

    def _bounds(self, loop, box: Box) -> StepResult:
        return self.stepper(loop, box.dtype, box.device)(box)

    def stepper(self, loop, dtype: torch.dtype, device: torch.device):
        """A one-step function that follows its own trajectories while handed back its last box."""
        self.check(loop, None)
        state: dict[str, Any] = {"last": None, "searches": None}

        def step(box: Box) -> StepResult:
            start = time.perf_counter()
            if box is not state["last"] or state["searches"] is None:
                cells = [box] if box.lower.dim() == 1 else [box[i] for i in range(box.lower.shape[0])]
                state["searches"] = [self.search(loop, c) for c in cells]
            results = [s.advance() for s in state["searches"]]
            if box.lower.dim() == 1:
                out = results[0].box
            else:
                out = Box(torch.stack([r.box.lower for r in results]), torch.stack([r.box.upper for r in results]),
                          validate=False)
            state["last"] = out
            info = {"inner": True, "cells": [r.info for r in results]}
            status = results[0].status if len(results) == 1 else INNER_STATUS
            return StepResult(out, time.perf_counter() - start, status, False, info)

        return step


class _SampleSearch(InnerSearch):
    def __init__(self, loop, box: Box, samples: int, generator: torch.Generator, corners: bool) -> None:
        self.loop = loop
        self.out_dtype = box.dtype
        dtype = loop_dtype(loop, box.dtype)
        pts = box.detach().to(torch.float64).sample(samples, generator=generator)
        if corners:
            pts = torch.cat([pts, box.detach().to(torch.float64).corners()])
        self.points = pts.to(dtype=dtype, device=box.device)

    def advance(self) -> StepResult:
        start = time.perf_counter()
        with torch.no_grad():
            self.points = self.loop(self.points)
        lo, up = self.points.min(0).values, self.points.max(0).values
        box = Box(lo.to(self.out_dtype), up.to(self.out_dtype), validate=False)
        return StepResult(box, time.perf_counter() - start, INNER_STATUS, False,
                          {"inner": True, "points": int(self.points.shape[0])})


class Sampling(AbstractInnerVerifier):
    """Monte-Carlo inner bounds: the hull of ``samples`` true trajectories (plus the corners of ``X_0``).

    Args:
        samples: uniform start states per box.
        seed: seed of the sampler (reproducible results).
        corners: also start from every corner of the box (skipped above ``max_corner_dim`` dimensions).
        max_corner_dim: the largest dimension for which the ``2**n`` corners are added.
    """

    name = "sampling"
    capabilities = Capabilities(sound=False)

    def __init__(self, samples: int = 10_000, seed: int = 0, corners: bool = True, max_corner_dim: int = 12) -> None:
        if int(samples) < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self.samples = int(samples)
        self.seed = int(seed)
        self.corners = bool(corners)
        self.max_corner_dim = int(max_corner_dim)

    def search(self, loop, box: Box) -> InnerSearch:
        """Sample the start states of a new search."""
        corners = self.corners and box.dim <= self.max_corner_dim
        return _SampleSearch(loop, box, self.samples, torch.Generator().manual_seed(self.seed), corners)

    def __repr__(self) -> str:
        return f"Sampling(samples={self.samples}, seed={self.seed}, corners={self.corners})"
