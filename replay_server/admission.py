"""Admission rules: which whole episodes stay when the buffer is over its step capacity.

Each rule sees one offered episode at a time (`offer`): it gives the entry its
key, adds it to the index, and evicts until the stored steps fit, possibly the
offered episode itself. Its only state besides the index is its random
generator; anything else (heaps) is rebuilt from the entries' keys, so a
restored buffer continues exactly as an uninterrupted one.
"""

import heapq

import numpy as np

from replay_server.embedding import median_distance
from replay_server.index import Entry, Index


class Admission:
    name: str

    def __init__(self, capacity_steps: int, seed: int):
        self.capacity_steps = capacity_steps
        self.rng = np.random.default_rng(seed)

    def offer(self, entry: Entry, index: Index) -> list[int]:
        index.add(entry)
        evicted = []
        while index.num_steps > self.capacity_steps:
            victim = self._victim(entry, index)
            index.remove(victim)
            evicted.append(victim)
        return evicted

    def _victim(self, entry: Entry, index: Index) -> int:
        raise NotImplementedError

    def rebuild(self, index: Index) -> None:
        """Recomputes derived structures from the stored entries' keys."""

    def state(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]


class Fifo(Admission):
    """The oldest episode goes first."""

    name = "fifo"

    def _victim(self, entry, index):
        return next(iter(index.entries))


class RandomEvict(Admission):
    """What the paper's code did: always admit, evict uniformly random older episodes."""

    name = "random-evict"

    def _victim(self, entry, index):
        older = [i for i in index.entries if i != entry.id]
        return older[self.rng.integers(len(older))]


class _LowestKeyFirst(Admission):
    """Evicts the stored episode with the lowest key (ties: the older one)."""

    def __init__(self, capacity_steps, seed):
        super().__init__(capacity_steps, seed)
        self._heap: list[tuple[float, int]] = []

    def offer(self, entry, index):
        entry.key = self._key(entry, index)
        heapq.heappush(self._heap, (entry.key, entry.id))
        return super().offer(entry, index)

    def _victim(self, entry, index):
        return heapq.heappop(self._heap)[1]

    def _key(self, entry: Entry, index: Index) -> float:
        raise NotImplementedError

    def rebuild(self, index):
        self._heap = [(e.key, e.id) for e in index.entries.values()]
        heapq.heapify(self._heap)


class Reservoir(_LowestKeyFirst):
    """Vitter's reservoir with a step budget: a uniform key per episode, keep the largest.

    Every offered episode (whenever it arrived) ends up stored with the same
    probability, and since the key ignores length, so does every transition.
    """

    name = "reservoir"

    def _key(self, entry, index):
        return float(self.rng.random())


class Coverage(_LowestKeyFirst):
    """Coverage maximisation (Isele & Cosgun 2018): keep the episodes far from the rest.

    Priority, computed once on arrival: the median L2 distance of the episode's
    embedding to those of up to `sample_size` randomly chosen stored episodes.
    """

    name = "coverage"
    sample_size = 1000

    def _key(self, entry, index):
        ids = list(index.entries)
        if len(ids) > self.sample_size:
            chosen = self.rng.choice(len(ids), self.sample_size, replace=False)
            ids = [ids[i] for i in np.sort(chosen)]
        others = np.stack([index.entries[i].embedding for i in ids]) if ids else np.zeros((0, 1))
        return median_distance(entry.embedding, others)


ADMISSIONS = {rule.name: rule for rule in (Fifo, Reservoir, Coverage, RandomEvict)}
