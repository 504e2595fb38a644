"""Linear schedules over PPO iterations: less exploration noise and a stricter contact rule as training goes on.

PPO's state-independent Gaussian noise breaks the suite's grasps (``benchmarks/action_noise.py``): at the
recipe's std 0.135 no frame-0 training episode of the training tasks survives the 1 cm missing-contact rule,
so late demo phases are learned only from mid-demo starts, and a policy is tested deterministically on
states its training rarely reached. An :class:`Anneal` moves two knobs linearly between iterations
``start`` and ``end`` (constant before and after):

- the ceiling on the policy's log std (:attr:`PPOHyperParams.max_log_std`), from the largest initial log std
  (or the run's ``max_log_std``) to ``final_max_log_std``: late iterations sample close to the mean the
  test runs;
- the training env's missing-contact margin, from its own to ``final_contact_margin_m``: a loose rule while
  the noise is large, the suite's 1 cm at the end.

The values are functions of the iteration count alone, so a resumed run continues exactly.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Anneal:
    start: int = 0  # iterations completed when the knobs start to move
    end: int = 0  # ... and when they reach their final values (0 = no schedule)
    final_max_log_std: float | None = None
    final_contact_margin_m: float | None = None

    def __post_init__(self) -> None:
        if self.end == 0 and (self.final_max_log_std is not None or self.final_contact_margin_m is not None):
            raise ValueError("Anneal: final values need an iteration window (end > start)")
        if self.end and not 0 <= self.start < self.end:
            raise ValueError(f"Anneal: expected 0 ≤ start < end, got start {self.start}, end {self.end}")
        if self.final_contact_margin_m is not None and self.final_contact_margin_m < 0:
            raise ValueError(f"Anneal.final_contact_margin_m must be ≥ 0 m, got {self.final_contact_margin_m}")

    @property
    def active(self) -> bool:
        return self.end > 0

    def fraction(self, iteration: int) -> float:
        """0 up to ``start`` iterations completed, 1 from ``end`` on, linear between."""
        if not self.active:
            return 0.0
        return min(1.0, max(0.0, (iteration - self.start) / (self.end - self.start)))

    def value(self, initial: float, final: float | None, iteration: int) -> float:
        """``initial`` moved linearly to ``final`` (``initial`` when there is no final value)."""
        if final is None:
            return initial
        f = self.fraction(iteration)
        return (1.0 - f) * initial + f * final  # exactly initial at 0, final at 1
