"""The order journal: what the rover accepted and how each order ended, on disk.

One JSON object per line in `<state directory>/orders.jsonl`, appended and fsync'ed before
the order reaches the autopilot, so after a crash or `kill -9` the restarted daemon knows
which order was under way (`unfinished()`), reports it ended and holds the vehicle instead
of leaving it to drive on unsupervised. The file is rewritten (atomically) with only its
last entries once it grows past `max_lines`. Reading goes through `planning.inputs`.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from planning.errors import SightlinkError
from planning.inputs import read_text

log = logging.getLogger(__name__)


class OrderJournal:
    """Append-only order log in a directory (None: kept in memory only)."""

    def __init__(self, directory: str | os.PathLike | None, max_lines: int = 1000) -> None:
        self.path = Path(directory) / "orders.jsonl" if directory is not None else None
        self.max_lines = max_lines
        self._entries: list[dict] = []
        if self.path is not None and self.path.exists():
            text = read_text(self.path, what="order journal", max_bytes=16 << 20)
            for n, line in enumerate(text.splitlines(), 1):
                try:
                    entry = json.loads(line)
                except ValueError:
                    log.warning("order journal %s: line %d is not JSON (a write cut short); skipped", self.path, n)
                    continue
                if isinstance(entry, dict) and isinstance(entry.get("order_id"), int):
                    self._entries.append(entry)

    @property
    def entries(self) -> list[dict]:
        return list(self._entries)

    def record(self, event: str, order_id: int, **fields) -> None:
        entry = {"event": event, "order_id": order_id, **fields}
        self._entries.append(entry)
        if self.path is None:
            return
        try:
            if len(self._entries) > self.max_lines:
                self._entries = self._entries[-self.max_lines // 2:]
                tmp = self.path.with_name(self.path.name + ".tmp")
                with open(tmp, "w") as f:
                    f.writelines(json.dumps(e) + "\n" for e in self._entries)
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, self.path)
                return
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
            with os.fdopen(fd, "a") as f:
                f.write(json.dumps(entry) + "\n")
                f.flush()
                os.fsync(f.fileno())
        except OSError as exc:
            raise SightlinkError(f"order journal {self.path}: {exc.strerror}") from None

    def unfinished(self) -> dict | None:
        """The last accepted order if no end was recorded for it."""
        ended: set[int] = set()
        for entry in reversed(self._entries):
            if entry.get("event") == "ended":
                ended.add(entry["order_id"])
            elif entry.get("event") == "accepted":
                return None if entry["order_id"] in ended else entry
        return None
