"""Structured logs: JSON lines on stderr, written by a side thread.

The control loop only calls :meth:`JsonLog.emit` (a ``SimpleQueue.put`` of a small dict); the
formatting and the write happen in the logger thread, so no file I/O runs inside a cycle.
"""

from __future__ import annotations

import json
import queue
import sys
import threading
import time
from typing import Any, TextIO

LEVELS = {"debug": 10, "info": 20, "warning": 30, "error": 40}


class JsonLog:
    """JSON-lines log written by its own daemon thread.

    Args:
        level: the lowest level written, a LEVELS key.
        stream: default sys.stderr.
        name: the records' ``logger`` field.
    """

    def __init__(self, level: str = "info", stream: TextIO | None = None,
                 name: str = "truck-hil-controller") -> None:
        self.threshold = LEVELS[level]
        self.stream = stream if stream is not None else sys.stderr
        self.name = name
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="json-log", daemon=True)
        self._thread.start()

    @property
    def native_id(self) -> int | None:
        """The logger thread's native thread id (for its scheduling policy), None if unknown."""
        return self._thread.native_id

    def emit(self, level: str, event: str, **fields: Any) -> None:
        """Queue one record (cheap; safe inside the cycle).

        Args:
            level: a LEVELS key (below the threshold: dropped).
            event: the record's ``event`` field.
            fields: more fields (JSON, anything else as str()).
        """
        if LEVELS[level] >= self.threshold:
            self._q.put((time.time(), level, event, fields))

    def _run(self) -> None:
        """The logger thread: format and write records until the None of :meth:`close`."""
        while True:
            item = self._q.get()
            if item is None:
                return
            t, level, event, fields = item
            rec = {"ts": round(t, 6), "level": level, "logger": self.name, "event": event}
            rec.update(fields)
            try:
                self.stream.write(json.dumps(rec, default=str) + "\n")
                self.stream.flush()
            except (OSError, ValueError):
                pass

    def close(self, timeout: float = 2.0) -> None:
        """Flush everything queued and stop the thread (waiting at most ``timeout`` s)."""
        self._q.put(None)
        self._thread.join(timeout)
