"""The data dir: one file per episode, a write-ahead journal, and snapshots.

    DIR/LOCK                held (flock) by the one server using the dir
    DIR/config.json         the settings the stored state depends on (checked on restart)
    DIR/snapshot.json       the full index at some point, naming the first journal after it
    DIR/journal-NNNNNN.log  one framed record per committed insert, replayed after the snapshot
    DIR/episodes/ID.ep      an episode: header, then each field's [T, ...] bytes, then a trailer
    DIR/incoming/           episodes of streams not yet committed (cleared on start)

An episode is durable once its file is renamed into episodes/ and the journal
record naming it is synced. Anything on disk that the snapshot plus journal do
not name (a half-written file, an uncommitted stream, an evicted episode whose
deletion a crash interrupted) is deleted when the dir is opened, never loaded.
"""

import contextlib
import errno
import fcntl
import functools
import json
import logging
import os
import struct
import zlib
from collections.abc import Callable
from concurrent import futures
from pathlib import Path

import numpy as np

from replay_server.tensors import FieldSpec, Signature, raw_bytes, wire_dtype

EPISODE_MAGIC = b"CDEPIS01"
EPISODE_TRAILER = b"CDEPEND1"
ALIGN = 64
FRAME = struct.Struct("<II")  # payload length, crc32 of the payload
log = logging.getLogger("replay_server")
_IOV_MAX = os.sysconf("SC_IOV_MAX")  # buffers one writev takes


def _align(n: int, to: int = ALIGN) -> int:
    return -(-n // to) * to


def signature_json(signature: Signature) -> dict:
    return {name: {"dtype": s.dtype, "shape": list(s.shape)} for name, s in signature.items()}


def signature_from_json(data: dict) -> Signature:
    return {name: FieldSpec(s["dtype"], tuple(s["shape"])) for name, s in data.items()}


class EpisodeLayout:
    """Byte offsets of each field in an episode file; a function of signature and T only."""

    def __init__(self, signature: Signature, steps: int):
        self.header = json.dumps({"steps": steps, "signature": signature_json(signature)}).encode()
        offset = _align(len(EPISODE_MAGIC) + 4 + len(self.header))
        self.offsets = {}
        self.row_bytes = {name: spec.row_bytes() for name, spec in signature.items()}
        for name in signature:
            self.offsets[name] = offset
            offset = _align(offset + steps * self.row_bytes[name])
        self.trailer_offset = offset
        self.size = offset + len(EPISODE_TRAILER)


def write_episode(path: Path, fields: dict[str, np.ndarray], signature: Signature,
                  layout: EpisodeLayout, sync: Callable[[int], futures.Future] | None
                  ) -> futures.Future | None:
    """One writev of header, fields and trailer. With `sync` (FileSyncer.sync_and_close) the
    open file is handed to it and its future returned, else the file is closed here. On an
    error here the file is removed (best effort: an unreferenced file is deleted on the next
    start)."""
    head = EPISODE_MAGIC + struct.pack("<I", len(layout.header)) + layout.header
    parts, pos = [head], len(head)
    for name, spec in signature.items():
        data = raw_bytes(np.ascontiguousarray(fields[name], wire_dtype(spec.dtype)))
        parts += [bytes(layout.offsets[name] - pos), data]
        pos = layout.offsets[name] + len(data)
    parts += [bytes(layout.trailer_offset - pos), EPISODE_TRAILER]
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        try:
            _write_all(fd, parts, layout.size)
        except BaseException:
            with contextlib.suppress(OSError):
                os.close(fd)
            raise
        if sync is not None:
            return sync(fd)  # it closes fd, also when it raises
        os.close(fd)
        return None
    except BaseException:
        remove_quietly(path)
        raise


def _write_all(fd: int, parts: list, size: int) -> None:
    """writev until every byte is written (a short write is retried, an error raised)."""
    views = [memoryview(p).cast("B") for p in parts if len(p)]
    written = 0
    while views:
        n = os.writev(fd, views[:_IOV_MAX])
        written += n
        while views and n >= len(views[0]):
            n -= len(views[0])
            views.pop(0)
        if views:
            views[0] = views[0][n:]
    if written != size:
        raise OSError(errno.EIO, f"wrote {written} of {size} bytes")


def remove_quietly(path: Path) -> bool:
    try:
        os.unlink(path)
        return True
    except FileNotFoundError:
        return True
    except OSError as e:
        log.warning("could not remove %s (%s); it is deleted on the next start", path, e)
        return False


@functools.lru_cache(maxsize=4096)
def _layout(signature_items: tuple, steps: int) -> EpisodeLayout:
    return EpisodeLayout(dict(signature_items), steps)


def episode_layout(signature: Signature, steps: int) -> EpisodeLayout:
    return _layout(tuple(signature.items()), steps)


def episode_file_ok(path: Path, layout: EpisodeLayout) -> bool:
    """Cheap completeness check: size, magic and trailer (no full read of tens of GB)."""
    try:
        if path.stat().st_size != layout.size:
            return False
        with open(path, "rb") as f:
            head = f.read(len(EPISODE_MAGIC))
            f.seek(layout.trailer_offset)
            return head == EPISODE_MAGIC and f.read() == EPISODE_TRAILER
    except OSError:
        return False


def read_rows(fd: int, layout: EpisodeLayout, start: int, out: dict[str, np.ndarray]) -> None:
    """Reads steps [start, start + len(out[name])) of each field in `out` straight into it."""
    for name in out:
        view = raw_bytes(out[name])
        offset = layout.offsets[name] + start * layout.row_bytes[name]
        if os.preadv(fd, [view], offset) != len(view):
            raise OSError(f"short read of field {name!r}")


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: Path, data: dict) -> None:
    """Write to a temporary file, sync, rename over `path`, sync the dir; on failure the old
    file is untouched and the temporary one removed."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    payload = json.dumps(data).encode()
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            _write_all(fd, [payload], len(payload))
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError:
        remove_quietly(tmp)
        raise
    fsync_dir(path.parent)


def good_size_path(journal: Path) -> Path:
    return journal.with_suffix(".good")


class JournalBroken(Exception):
    """A failed append could not be undone: the journal's tail is unknown, stop writing."""


class Journal:
    """Append-only records, each framed by its length and crc32; a torn tail is cut off.

    An append either lands whole or, on any error, is truncated away again, so the file
    never holds a partial record followed by later good ones."""

    def __init__(self, path: Path):
        """Opens for appending after the intact records; a new file's dir entry is synced."""
        self.path = path
        existed = path.exists()
        records, good_bytes = self.read(path)
        self.num_records = len(records)
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.ftruncate(self._fd, good_bytes)
            if not existed:
                fsync_dir(path.parent)
            if (marker := good_size_path(path)).exists():
                os.fsync(self._fd)  # the cut is durable before the marker goes
                os.unlink(marker)
        except OSError:
            os.close(self._fd)
            if not existed:
                remove_quietly(path)
            raise
        self.size = good_bytes

    @staticmethod
    def read(path: Path) -> tuple[list[dict], int]:
        """The intact records and the byte length they span."""
        if not path.exists():
            return [], 0
        data = path.read_bytes()
        if (marker := good_size_path(path)).exists():
            data = data[:json.loads(marker.read_text())["bytes"]]
        records, pos = [], 0
        while pos + FRAME.size <= len(data):
            length, crc = FRAME.unpack_from(data, pos)
            payload = data[pos + FRAME.size: pos + FRAME.size + length]
            if len(payload) != length or zlib.crc32(payload) != crc:
                break
            records.append(json.loads(payload))
            pos += FRAME.size + length
        return records, pos

    def append(self, record: dict, fsync: bool) -> None:
        """Raises OSError with the file as before, or JournalBroken if it cannot be restored."""
        payload = json.dumps(record).encode()
        frame = FRAME.pack(len(payload), zlib.crc32(payload)) + payload
        try:
            _write_all(self._fd, [frame], len(frame))
            if fsync:
                os.fdatasync(self._fd)
        except OSError as error:
            try:
                os.ftruncate(self._fd, self.size)
                if fsync:
                    os.fdatasync(self._fd)
            except OSError as undo:
                raise JournalBroken(f"journal {self.path.name}: an append failed ({error}) and "
                                    f"truncating it back failed too ({undo}); "
                                    + self._mark_good_size()) from error
            raise
        self.size += len(frame)
        self.num_records += 1

    def _mark_good_size(self) -> str:
        """Records, beside the journal, where its good records end, so a restart cuts off the
        record of the failed append even if it reached the disk."""
        try:
            write_json_atomic(good_size_path(self.path), {"bytes": self.size})
            return "a restart ignores the failed record"
        except OSError as e:
            return f"recording its good length failed as well ({e})"

    def close(self) -> None:
        """Idempotent; the fd is forgotten before closing, so even a failed close never
        leaves a number that a later open could reuse."""
        fd, self._fd = self._fd, -1
        if fd >= 0:
            os.close(fd)


class DataDir:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.episodes = self.root / "episodes"
        self._episodes = str(self.episodes)
        self.incoming = self.root / "incoming"
        self.config_path = self.root / "config.json"
        self.snapshot_path = self.root / "snapshot.json"
        for d in (self.root, self.episodes, self.incoming):
            try:
                d.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise ValueError(f"data_dir: cannot create {d} ({e.strerror or e})") from None
        self._lock = open(self.root / "LOCK", "w")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"data_dir: {self.root} is in use by another replay server") from None
        for stale in self.incoming.iterdir():
            remove_quietly(stale)

    def episode_path(self, episode_id: int) -> Path:
        return self.episodes / f"{episode_id:012d}.ep"

    def episode_file(self, episode_id: int) -> str:
        """episode_path as a string, without pathlib's cost (sampling opens many per batch)."""
        return f"{self._episodes}/{episode_id:012d}.ep"

    def journal_path(self, seq: int) -> Path:
        return self.root / f"journal-{seq:06d}.log"

    def journal_seqs(self) -> list[int]:
        return sorted(int(p.stem.split("-")[1]) for p in self.root.glob("journal-*.log"))

    def load(self) -> tuple[dict | None, list[dict], int]:
        """(snapshot or None, journal records after it in order, the seq to append to)."""
        snapshot = json.loads(self.snapshot_path.read_text()) if self.snapshot_path.exists() else None
        first = snapshot["journal_seq"] if snapshot else 0
        records = []
        seqs = [s for s in self.journal_seqs() if s >= first]
        for seq in seqs:
            records += Journal.read(self.journal_path(seq))[0]
        return snapshot, records, (seqs[-1] if seqs else first)

    def drop_unreferenced(self, keep: set[int]) -> None:
        for path in self.episodes.iterdir():
            if not (path.suffix == ".ep" and path.stem.isdigit() and int(path.stem) in keep):
                remove_quietly(path)

    def drop_journals_before(self, seq: int) -> None:
        """Journals a snapshot covers; one left behind by a failed unlink is never read."""
        for old in self.journal_seqs():
            if old < seq:
                remove_quietly(self.journal_path(old))
