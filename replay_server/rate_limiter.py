"""Paces sampling against insertion, like Reverb's SampleToInsertRatio.

A batch may be sampled once the buffer holds at least `min_steps` steps and
the steps sampled before it do not exceed `samples_per_insert` x (steps
received - min_steps). A learner therefore replays R steps per inserted step
however fast either side runs. Inserts are never blocked.
"""

from dataclasses import dataclass


@dataclass(frozen=True)
class RateLimiter:
    samples_per_insert: float = 0.0  # 0: no ratio
    min_steps: int = 0

    @property
    def enabled(self) -> bool:
        return self.samples_per_insert > 0 or self.min_steps > 0

    def blocked_reason(self, stored_steps: int, steps_received: int, steps_sampled: int) -> str | None:
        """Why a batch must wait now, or None if it may go."""
        if stored_steps < max(self.min_steps, 1):
            return f"buffer holds {stored_steps} steps, sampling needs {max(self.min_steps, 1)}"
        allowance = self.samples_per_insert * (steps_received - self.min_steps)
        if self.samples_per_insert > 0 and steps_sampled > allowance:
            return (f"{steps_sampled} steps sampled, {steps_received} received: samples per "
                    f"insert {self.samples_per_insert} allows {allowance:.0f}")
        return None
