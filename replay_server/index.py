"""What the server knows of each stored episode, without touching its file."""

import base64
from dataclasses import dataclass, field

import numpy as np


@dataclass(eq=False)
class Entry:
    id: int              # arrival order of admitted episodes; never reused
    steps: int           # T
    metadata: dict[str, str]
    score: float         # Episode.score, for uncertainty sampling
    ret: float           # sum of the reward field, for reward sampling
    key: float = 0.0     # the admission rule's number: reservoir key, coverage priority
    embedding: np.ndarray | None = field(default=None, repr=False)  # coverage only
    provisional: bool = False  # coverage: key compared with too few episodes, to be recomputed

    def metadata_bytes(self) -> int:
        return sum(len(k.encode()) + len(v.encode()) for k, v in self.metadata.items())

    def to_json(self) -> dict:
        data = {"id": self.id, "steps": self.steps, "metadata": self.metadata,
                "score": self.score, "ret": self.ret, "key": self.key}
        if self.embedding is not None:
            data["embedding"] = base64.b64encode(self.embedding.astype("<f4").tobytes()).decode()
        if self.provisional:
            data["provisional"] = True
        return data

    @classmethod
    def from_json(cls, data: dict) -> "Entry":
        embedding = data.get("embedding")
        if embedding is not None:
            embedding = np.frombuffer(base64.b64decode(embedding), "<f4").astype(np.float32)
        return cls(data["id"], data["steps"], data["metadata"], data["score"], data["ret"],
                   data["key"], embedding, data.get("provisional", False))


class UndoPoint:
    """The changes an `Index` made since `Index.undo_point`, newest last."""

    def __init__(self):
        # ("add", entry, _), ("remove", entry, _) or ("score", entry, the score before)
        self.changes: list[tuple[str, Entry, float]] = []


class Index:
    """Stored entries in arrival (= ascending id) order, with their total steps."""

    def __init__(self):
        self.entries: dict[int, Entry] = {}
        self.num_steps = 0
        self.metadata_bytes = 0  # keys and values, UTF-8
        self.version = 0  # bumped on every change, so samplers can cache derived arrays
        self._undo: UndoPoint | None = None

    def __len__(self) -> int:
        return len(self.entries)

    def add(self, entry: Entry) -> None:
        self.entries[entry.id] = entry
        self._count(entry, +1)
        if self._undo is not None:
            self._undo.changes.append(("add", entry, 0.0))

    def remove(self, episode_id: int) -> Entry:
        entry = self.entries.pop(episode_id)
        self._count(entry, -1)
        if self._undo is not None:
            self._undo.changes.append(("remove", entry, 0.0))
        return entry

    def set_score(self, episode_id: int, score: float) -> None:
        entry = self.entries[episode_id]
        if self._undo is not None:
            self._undo.changes.append(("score", entry, entry.score))
        entry.score = score
        self.version += 1

    def _count(self, entry: Entry, sign: int) -> None:
        self.num_steps += sign * entry.steps
        self.metadata_bytes += sign * entry.metadata_bytes()
        self.version += 1

    def undo_point(self) -> UndoPoint:
        """Starts recording changes so that `rollback` can undo them; O(1).

        Only the latest undo point can be rolled back to; the recorded changes (the
        entries removed since, with their embeddings) are held until the next one.
        """
        self._undo = UndoPoint()
        return self._undo

    def rollback(self, point: UndoPoint) -> None:
        """Puts the entries, their order, scores and num_steps back as they were at `point`; O(N).

        The version still moves forward: an array cached for a version reached
        after `point` must not be taken for the restored entries.
        """
        if point is not self._undo:
            raise ValueError("not the latest undo point")
        reinserted = False
        for change, entry, score in reversed(point.changes):
            if change == "score":
                entry.score = score
            elif change == "add":
                del self.entries[entry.id]
                self._count(entry, -1)
            else:
                self.entries[entry.id] = entry
                self._count(entry, +1)
                reinserted = True
        if reinserted:  # put back at the end: restore ascending id order
            ordered = sorted(self.entries.items())
            self.entries.clear()
            self.entries.update(ordered)
        point.changes.clear()
        self.version += 1
