"""The ``[train]`` table of a problem file: the new controller's architecture and the training settings.

```toml
[train]                        # every key optional; these are the defaults
hidden = [32, 32]              # hidden layer sizes of the new controller (train; repair keeps the problem's)
activation = "relu"            # "relu" | "tanh" | "sigmoid"
init = "auto"                  # "imitate" the problem's controller first, "random", or auto: imitate if there is one
output_limits = [[-1], [1]]    # optional clipping of the controls (per control, or one number each)
epochs = 500                   # at most this many epochs (one tube and one optimiser step each)
time_limit = 1800              # seconds of training at most (verification checks included)
lr = 0.001
partition = [1, 1]             # cells of X_0 per coordinate, bounded together in each epoch
margin = 0.05                  # room asked of each clause, as a share of its box's width
volume = 0.0                   # weight of the volume term
grow = 0.1                     # weight of the volume term while the tube is shorter than the horizon (curriculum)
trajectories = 1.0             # weight of the same clause losses on simulated trajectories (0: sets only)
trajectory_samples = 64        # random starts per epoch (uniform in X_0), beside X_0's corners and the last check's
                               # 16 starts closest to violating the property
closeness = 1.0                # repair: weight of mean |u - u_orig|^2 on reachable states of the original loop
verify_every = 20              # epochs between checks once simulation passes (sooner when the training sets pass)
verify_time = 60               # seconds per verification check
polish = 0                     # epochs to go on after the first verified controller; keep the fastest to verify
imitation_steps = 1000         # full-batch Adam steps of each imitation of the problem's controller
imitation_rounds = 2           # DAgger rounds at most while the imitation's simulated trajectories violate the
                               # property: its visited states, labelled by the problem's controller, join the data
samples = 256                  # starts in X_0 simulated for the imitation data (and the states' scale)
```

Reading a problem checks the table (an unknown key names the closest valid one), so a typo fails at load time, not
after an hour of training.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from ...errors import ConfigError
from ...names import unknown_name

__all__ = ["TRAIN_KEYS", "TrainTable"]


@dataclass
class TrainTable:
    """The ``[train]`` table (module docstring), with its defaults."""

    hidden: list[int] = field(default_factory=lambda: [32, 32])
    activation: str = "relu"
    init: str = "auto"
    output_limits: list[Any] | None = None
    epochs: int = 500
    time_limit: float = 1800.0
    lr: float = 1e-3
    partition: int | list[int] | None = None
    margin: float = 0.05
    volume: float = 0.0
    grow: float = 0.1
    trajectories: float = 1.0
    trajectory_samples: int = 64
    closeness: float = 1.0
    verify_every: int = 20
    verify_time: float = 60.0
    polish: int = 0
    grad_clip: float = 10.0
    imitation_steps: int = 1000
    imitation_rounds: int = 2
    samples: int = 256

    @classmethod
    def from_table(cls, table: Any) -> TrainTable:
        """Read and check a ``[train]`` table (``None``: the defaults).

        Raises:
            ConfigError: an unknown key (naming the closest) or a value of the wrong kind (naming the key).
        """
        if table is None:
            return cls()
        if not isinstance(table, dict):
            raise ConfigError("[train] must be a table")
        for key in sorted(set(table) - set(TRAIN_KEYS)):
            raise ConfigError(str(unknown_name("key [train]", key, TRAIN_KEYS)))
        out = cls(**table)
        out.check()
        return out

    def check(self) -> None:
        """One-line ConfigError for the first bad value."""
        if not (isinstance(self.hidden, list) and all(_int(h) and h >= 1 for h in self.hidden)):
            raise ConfigError(f"[train] hidden must be a list of positive layer sizes, got {self.hidden!r}")
        choices = {"activation": ("relu", "tanh", "sigmoid"), "init": ("auto", "imitate", "random")}
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise ConfigError(f"[train] {key} must be one of {list(allowed)}, got {getattr(self, key)!r}")
        for key in ("epochs", "verify_every", "samples", "trajectory_samples"):
            if not (_int(getattr(self, key)) and getattr(self, key) >= 1):
                raise ConfigError(f"[train] {key} must be a positive integer, got {getattr(self, key)!r}")
        for key in ("imitation_steps", "imitation_rounds", "polish"):
            if not (_int(getattr(self, key)) and getattr(self, key) >= 0):
                raise ConfigError(f"[train] {key} must be an integer >= 0, got {getattr(self, key)!r}")
        for key in ("time_limit", "lr", "verify_time", "grad_clip"):
            if not (_num(getattr(self, key)) and getattr(self, key) > 0):
                raise ConfigError(f"[train] {key} must be a positive number, got {getattr(self, key)!r}")
        for key in ("margin", "volume", "closeness", "trajectories", "grow"):
            if not (_num(getattr(self, key)) and getattr(self, key) >= 0):
                raise ConfigError(f"[train] {key} must be a number >= 0, got {getattr(self, key)!r}")
        self._check_partition()
        self._check_limits()

    def _check_partition(self) -> None:
        p = self.partition
        if p is None or (_int(p) and p >= 1):
            return
        if not (isinstance(p, list) and p and all(_int(c) and c >= 1 for c in p)):
            raise ConfigError(f"[train] partition must be a positive integer or a list of them, got {p!r}")

    def _check_limits(self) -> None:
        lim = self.output_limits
        if lim is None:
            return
        ok = isinstance(lim, list) and len(lim) == 2
        sides = [s if isinstance(s, list) else [s] for s in lim] if ok else []
        ok = ok and all(all(_num(v) or (isinstance(v, float) and math.isinf(v)) for v in s) for s in sides)
        if not ok or len(sides[0]) != len(sides[1]) or any(a > b for a, b in zip(*sides, strict=True)):
            raise ConfigError(f"[train] output_limits must be [lower, upper] (numbers or lists of one per control, "
                              f"lower <= upper), got {lim!r}")

    def with_overrides(self, **values: Any) -> TrainTable:
        """A copy with the given keys replaced (``None`` values ignored), checked."""
        out = dataclasses.replace(self, **{k: v for k, v in values.items() if v is not None})
        out.check()
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (round-trips through ``from_table``)."""
        return dataclasses.asdict(self)


TRAIN_KEYS = tuple(f.name for f in dataclasses.fields(TrainTable))
"""The keys of a ``[train]`` table."""


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
