"""Fixed-length unrolls for the IMPALA learner: each environment's steps cut into pieces of
length + 1 steps, each starting with the last step of the one before (its bootstrap
observation), never across an episode's end: an episode's last piece is shorter and the
learner's batch pads it (`valid`). Transitions: length per piece, so the steps a table
receives minus its items are the env steps, as for whole episodes."""

from collections import defaultdict

import numpy as np


class Unrolls:
    def __init__(self, num_envs: int, length: int):
        if length < 1:
            raise ValueError(f"length: an unroll needs at least 1 transition, got {length}")
        self.length = length
        self.open = [defaultdict(list) for _ in range(num_envs)]

    def add(self, env: int, step: dict) -> list[dict[str, np.ndarray]]:
        """Adds env's next step (its episode's last ends the piece); returns the pieces it
        completed (none or one)."""
        piece = self.open[env]
        for key, value in step.items():
            piece[key].append(value)
        steps = len(piece["is_first"])
        if step["is_last"]:
            self.open[env] = defaultdict(list)
            return [_stack(piece)] if steps > 1 else []
        if steps == self.length + 1:
            self.open[env] = defaultdict(list, {k: [v[-1]] for k, v in piece.items()})
            return [_stack(piece)]
        return []


def _stack(piece: dict[str, list]) -> dict[str, np.ndarray]:
    return {key: np.stack(values) for key, values in piece.items()}
