"""The :class:`System` interface: discrete-time dynamics ``x_next = step(x, u)`` written once in torch."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

__all__ = ["FunctionSystem", "System"]


class System(nn.Module):
    """Discrete-time dynamics on batches: ``step(x [B, n], u [B, m]) -> x_next [B, n]``.

    The step is plain torch code; every bound method and verifier derives from one capture of it.
    Subclasses set ``state_dim`` and ``control_dim`` and implement :meth:`step`.
    """

    state_dim: int
    control_dim: int
    #: names of the state coordinates (for tables and plots)
    state_names: tuple[str, ...] = ()
    #: indices of the positional coordinates (used by volume and overlap losses, xy plots)
    positional_dims: tuple[int, ...] = (0, 1)

    def __init__(self, state_dim: int, control_dim: int) -> None:
        super().__init__()
        if state_dim < 1 or control_dim < 1:
            raise ValueError(f"state_dim and control_dim must be >= 1, got {state_dim}, {control_dim}")
        self.state_dim = int(state_dim)
        self.control_dim = int(control_dim)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Next states of a batch."""
        raise NotImplementedError(f"{type(self).__name__} must implement step(x, u)")

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`step`."""
        return self.step(x, u)

    @classmethod
    def from_function(
        cls,
        step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        *,
        state_dim: int,
        control_dim: int,
        name: str | None = None,
        positional_dims: tuple[int, ...] | None = None,
    ) -> FunctionSystem:
        """Wrap a plain torch function ``step(x, u) -> x_next`` (batched) as a system."""
        return FunctionSystem(step, state_dim, control_dim, name=name, positional_dims=positional_dims)

    def extra_repr(self) -> str:
        return f"state_dim={self.state_dim}, control_dim={self.control_dim}"


class FunctionSystem(System):
    """A system defined by a user's step function (see :meth:`System.from_function`)."""

    def __init__(self, step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], state_dim: int,
                 control_dim: int, name: str | None = None, positional_dims: tuple[int, ...] | None = None) -> None:
        super().__init__(state_dim, control_dim)
        if not callable(step):
            raise TypeError("step must be callable: step(x, u) -> x_next")
        self._step_fn = step
        self.name = name or getattr(step, "__name__", "system")
        if positional_dims is not None:
            self.positional_dims = tuple(positional_dims)
        elif state_dim < 2:
            self.positional_dims = (0,)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self._step_fn(x, u)
