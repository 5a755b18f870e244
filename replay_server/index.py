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

    def to_json(self) -> dict:
        data = {"id": self.id, "steps": self.steps, "metadata": self.metadata,
                "score": self.score, "ret": self.ret, "key": self.key}
        if self.embedding is not None:
            data["embedding"] = base64.b64encode(self.embedding.astype("<f4").tobytes()).decode()
        return data

    @classmethod
    def from_json(cls, data: dict) -> "Entry":
        embedding = data.get("embedding")
        if embedding is not None:
            embedding = np.frombuffer(base64.b64decode(embedding), "<f4").astype(np.float32)
        return cls(data["id"], data["steps"], data["metadata"], data["score"], data["ret"],
                   data["key"], embedding)


class Index:
    """Stored entries in arrival order, with their total steps."""

    def __init__(self):
        self.entries: dict[int, Entry] = {}
        self.num_steps = 0
        self.version = 0  # bumped on every change, so samplers can cache derived arrays

    def __len__(self) -> int:
        return len(self.entries)

    def add(self, entry: Entry) -> None:
        self.entries[entry.id] = entry
        self.num_steps += entry.steps
        self.version += 1

    def remove(self, episode_id: int) -> Entry:
        entry = self.entries.pop(episode_id)
        self.num_steps -= entry.steps
        self.version += 1
        return entry
