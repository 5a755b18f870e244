"""Admission rules: which whole episodes stay when the buffer is over its step capacity.

Each rule sees one offered episode at a time (`offer`): it gives the entry its
key, adds it to the index, and evicts until the stored steps fit, possibly the
offered episode itself. Its state besides the index (`state`) is its random
generator and, for coverage, the priorities it revised after their entries were
recorded; anything else (heaps, id lists) is rebuilt from the entries, so a
restored buffer continues exactly as an uninterrupted one.

A commit that fails after its offers goes back with `Index.rollback` and then
`Admission.rollback`: later offers then behave as if it never happened.
"""

import heapq
from collections import deque

import numpy as np

from replay_server.embedding import median_distance
from replay_server.index import Entry, Index


class Admission:
    name: str

    def __init__(self, capacity_steps: int, seed: int):
        self.capacity_steps = capacity_steps
        self.rng = np.random.default_rng(seed)

    def offer(self, entry: Entry, index: Index) -> list[int]:
        """Admits `entry`, then evicts until the stored steps fit; returns the evicted ids."""
        self._admit(entry, index)
        evicted = []
        while self._must_evict(index):
            evicted.append(self._victim(entry, index))
            index.remove(evicted[-1])
        return evicted

    def _admit(self, entry: Entry, index: Index) -> None:
        index.add(entry)

    def _must_evict(self, index: Index) -> bool:
        return index.num_steps > self.capacity_steps

    def _victim(self, entry: Entry, index: Index) -> int:
        """The next stored episode to evict, already dropped from the rule's own structures."""
        raise NotImplementedError

    def rebuild(self, index: Index) -> None:
        """Recomputes derived structures from the stored entries (after `load_state`, and after
        episodes left the index other than by eviction)."""

    def state(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]

    def undo_point(self, index: Index) -> dict:
        """A token for `rollback`, taken with `index.undo_point()`; O(1) in the N stored."""
        return self.state()

    def rollback(self, token: dict, index: Index) -> None:
        """Back to `token`, after `index.rollback` to the undo point taken with it; O(N)."""
        self.load_state(token)
        self.rebuild(index)


class RankedIds:
    """Ids in arrival order with O(log n) append and pop(rank).

    A Fenwick tree counts the live ids in each range of arrival slots; the
    slots of popped ids are dropped in one O(n) pass whenever they outnumber
    the live ones, which keeps that cost O(1) per pop on average.
    """

    def __init__(self, ids: list[int]):
        self._build(ids)

    def _build(self, ids: list[int]) -> None:
        self._slots: list[int | None] = ids
        self._live = len(ids)
        self._tree = [0] + [1] * len(ids)  # _tree[s] counts live slots in (s - lowbit(s), s]
        for slot in range(1, len(ids) + 1):
            parent = slot + (slot & -slot)
            if parent <= len(ids):
                self._tree[parent] += self._tree[slot]

    def __len__(self) -> int:
        return self._live

    def append(self, episode_id: int) -> None:
        self._slots.append(episode_id)
        slot, count = len(self._slots), 1
        child, stop = slot - 1, slot - (slot & -slot)
        while child > stop:  # the children of `slot` cover (stop, slot - 1]
            count += self._tree[child]
            child -= child & -child
        self._tree.append(count)
        self._live += 1

    def pop(self, rank: int) -> int:
        """Removes and returns the id with `rank` live ids before it."""
        slot, step = 0, 1 << (len(self._slots).bit_length() - 1)
        while step:  # descend to the last slot with at most `rank` live ids up to it
            if slot + step <= len(self._slots) and self._tree[slot + step] <= rank:
                slot += step
                rank -= self._tree[slot]
            step >>= 1
        slot += 1
        episode_id, self._slots[slot - 1] = self._slots[slot - 1], None
        while slot <= len(self._slots):
            self._tree[slot] -= 1
            slot += slot & -slot
        self._live -= 1
        if 2 * self._live < len(self._slots):
            self._build([i for i in self._slots if i is not None])
        return episode_id


class _ByArrival(Admission):
    """Evicts from the stored ids in arrival order, held in `_arrivals` (of type `_order`)."""

    _order: type

    def __init__(self, capacity_steps, seed):
        super().__init__(capacity_steps, seed)
        self._arrivals = self._order([])

    def _admit(self, entry, index):
        super()._admit(entry, index)
        self._arrivals.append(entry.id)

    def rebuild(self, index):
        self._arrivals = self._order(list(index.entries))


class Fifo(_ByArrival):
    """The oldest episode goes first."""

    name = "fifo"
    # Not next(iter(index.entries)): that skips the slots of every id evicted before
    # the dict's next resize, O(N) per victim.
    _order = deque

    def _victim(self, entry, index):
        return self._arrivals.popleft()


class RandomEvict(_ByArrival):
    """What the paper's code did: always admit, evict uniformly random older episodes.

    The victim is the stored episode at a uniform random rank among all but the
    offered one, in arrival order, found in O(log N).
    """

    name = "random-evict"
    _order = RankedIds

    def _victim(self, entry, index):
        # The offered episode is the newest, so the ranks below len - 1 are the older ones.
        return self._arrivals.pop(int(self.rng.integers(len(self._arrivals) - 1)))


class _LowestKeyFirst(Admission):
    """Evicts the stored episode with the lowest key (ties: the older one)."""

    def __init__(self, capacity_steps, seed):
        super().__init__(capacity_steps, seed)
        self._heap: list[tuple[float, int]] = []

    def _admit(self, entry, index):
        self._set_key(entry, index)
        heapq.heappush(self._heap, (entry.key, entry.id))
        super()._admit(entry, index)

    def _victim(self, entry, index):
        return heapq.heappop(self._heap)[1]

    def _set_key(self, entry: Entry, index: Index) -> None:
        """Gives the offered entry its key, before it joins `index`."""
        raise NotImplementedError

    def rebuild(self, index):
        self._heap = [(e.key, e.id) for e in index.entries.values()]
        heapq.heapify(self._heap)


class Reservoir(_LowestKeyFirst):
    """Vitter's reservoir with a step budget: a uniform key per episode, keep the largest.

    Keeping the largest keys that fit would favour short episodes: the episode
    straddling the capacity is more often a long one, and evicting it costs each
    episode about T / capacity of its chance. So the lowest-key episode v stays
    while the steps with higher keys plus the share 1 - key_v of its own fit:

        stored steps - key_v * T_v <= capacity_steps

    The steps with higher keys are about 1 - key_v of all other offered steps, so
    the left side is about 1 - key_v of all offered steps whatever T_v: with many
    episodes this keeps those with a key above one threshold, whatever their
    length, and the test only tightens as episodes with higher keys arrive. The
    capacity is soft: stored steps exceed it by less than key_v * T_v < T_v.

    Measured over 2000-10000 seeds, 10-step episodes and longer ones offering
    equal steps in random order: with long ones of 10 % of the capacity (20000,
    5 % of steps kept) or 15 % (1000, 10 % and 25 % kept) the kept fractions
    differ by at most 0.07 percentage points, under 1 standard error (keeping
    the largest keys that fit: 0.6, 1.9 and 3.8 points); with long ones of half
    the capacity by 0.2-0.5 points, 2 standard errors (before: 6.6-13). Stored
    steps exceed the capacity by 2-3 % on average, 6-10 % with the half-capacity
    episodes. A new task's long episodes still evict several short episodes of
    older tasks each, as Continual-Dreamer notes, but a task keeps the share of
    the stored steps that it offered, not more.
    """

    name = "reservoir"

    def _set_key(self, entry, index):
        entry.key = float(self.rng.random())

    def _must_evict(self, index):
        if index.num_steps <= self.capacity_steps:
            return False
        lowest = index.entries[self._heap[0][1]]
        return index.num_steps - lowest.key * lowest.steps > self.capacity_steps


class Coverage(_LowestKeyFirst):
    """Coverage maximisation (Isele & Cosgun 2018): keep the episodes far from the rest.

    Priority: the median L2 distance of the episode's embedding to those of up
    to `sample_size` randomly chosen other stored episodes, computed on arrival.
    One computed against fewer than `settled_after` others is provisional and is
    recomputed on every later offer until it has been compared with that many,
    so the first episodes (the very first has nothing to compare with) are
    ranked like the others instead of keeping a priority near 0. Since only an
    episode arriving while fewer than `settled_after` others are stored starts
    provisional, at most that many stored entries are revised after their
    record was written; `state()` carries their current priorities.
    """

    name = "coverage"
    sample_size = 1000
    settled_after = 10

    def __init__(self, capacity_steps, seed):
        super().__init__(capacity_steps, seed)
        self._revisable: dict[int, Entry] = {}  # stored entries that arrived provisional
        self._loaded_revisions: list[list] | None = None  # [id, key, provisional] until `rebuild`

    def _set_key(self, entry, index):
        entry.key, entry.provisional = self._priority(entry, index)

    def _admit(self, entry, index):
        super()._admit(entry, index)
        revised = [e for e in self._revisable.values() if e.provisional]
        for revisable in revised:
            revisable.key, revisable.provisional = self._priority(revisable, index)
        if entry.provisional:
            self._revisable[entry.id] = entry
        if revised:  # only while few episodes are stored, so rebuilding the heap is cheap
            super().rebuild(index)

    def _priority(self, entry: Entry, index: Index) -> tuple[float, bool]:
        """(priority, provisional) of `entry` against the other stored episodes."""
        ids = [i for i in index.entries if i != entry.id]
        provisional = len(ids) < self.settled_after
        if len(ids) > self.sample_size:
            chosen = self.rng.choice(len(ids), self.sample_size, replace=False)
            ids = [ids[i] for i in np.sort(chosen)]
        others = np.stack([index.entries[i].embedding for i in ids]) if ids else np.zeros((0, 1))
        return median_distance(entry.embedding, others), provisional

    def _victim(self, entry, index):
        victim = super()._victim(entry, index)
        self._revisable.pop(victim, None)
        return victim

    def state(self):
        revisions = [[e.id, e.key, e.provisional] for e in self._revisable.values()]
        return {**super().state(), "revisable": revisions}

    def load_state(self, state):
        super().load_state(state)
        self._loaded_revisions = state.get("revisable", [])

    def rebuild(self, index):
        if self._loaded_revisions is not None:
            self._revisable = {}
            for episode_id, key, provisional in self._loaded_revisions:
                if episode_id in index.entries:
                    entry = self._revisable[episode_id] = index.entries[episode_id]
                    entry.key, entry.provisional = key, provisional
            self._loaded_revisions = None
        self._revisable = {i: e for i, e in self._revisable.items() if i in index.entries}
        super().rebuild(index)


ADMISSIONS = {rule.name: rule for rule in (Fifo, Reservoir, Coverage, RandomEvict)}
