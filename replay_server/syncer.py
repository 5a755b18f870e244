"""FileSyncer: fdatasyncs and closes staged episode files on its own threads.

A durable stream hands each episode file to it right after writing it, so the stream's next
episode is received and written while the disk flushes the last one; the commit waits for
every file's future before renaming and journaling. One syncer serves all of a server's tables:
at most `max_pending` files wait (a caller blocks for a slot), which bounds the open fds and,
with `threads`, the threads. A file whose stream was discarded meanwhile is closed unsynced
(its pages die with it), so a dead stream's files do not hold up the others' commits.
"""

import errno
import os
import queue
import threading
from collections.abc import Callable
from concurrent import futures

MAX_PENDING_SYNCS = 64  # files open until their fdatasync, per server
SYNC_THREADS = 2


class FileSyncer:
    def __init__(self, threads: int = SYNC_THREADS, max_pending: int = MAX_PENDING_SYNCS):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._slots = threading.BoundedSemaphore(max_pending)
        self._lock = threading.Lock()
        self._wanted, self._threads = threads, []
        self._closed = False

    def sync_and_close(self, fd: int, discarded: Callable[[], bool]) -> futures.Future:
        """Takes `fd` (closed here whatever happens); the future fails with the OSError of
        the fdatasync or close. OSError(ESHUTDOWN) once `close` was called."""
        self._slots.acquire()
        try:
            with self._lock:
                if self._closed:
                    raise OSError(errno.ESHUTDOWN, "the server is closing its tables")
                self._start_threads()
                future = futures.Future()
                self._queue.put((fd, discarded, future))
                return future
        except BaseException:
            self._slots.release()
            os.close(fd)
            raise

    def _start_threads(self) -> None:
        while len(self._threads) < self._wanted:
            thread = threading.Thread(target=self._run, name=f"fsync-{len(self._threads)}",
                                      daemon=True)
            thread.start()
            self._threads.append(thread)

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            fd, discarded, future = item
            try:
                try:
                    if not discarded():
                        os.fdatasync(fd)
                finally:
                    os.close(fd)
            except OSError as e:
                future.set_exception(e)
            else:
                future.set_result(None)
            finally:
                self._slots.release()

    def close(self) -> None:
        """Refuses new files; waits until the pending ones are synced and the threads end."""
        with self._lock:
            self._closed = True
            threads = list(self._threads)
        for _ in threads:
            self._queue.put(None)
        for thread in threads:
            thread.join()
