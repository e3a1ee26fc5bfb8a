"""Which perception worker gets the next request: the pool of workers alive on the bus.

Every worker serves its own keys (`perception/worker/<name>/<service>`) beside the shared
ones. Zenoh would send a query on a shared key to one matching queryable, always the
same one where several tie, so the load would not spread and a stalled worker would
keep getting the work. The requester chooses instead: the live worker with the fewest
requests of its own in flight, in turn among equals. A worker that let a request time
out is passed over for a while (it may be stalled, or its link down) and tried again
after; a worker whose token goes is dropped at once. Perception answers are pure
functions of the frame, so a request that is sent again to another worker does nothing
twice.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable

from cell.bus import keys

SUSPECT_S = 30.0  # how long a worker that let a request time out is passed over


def worker_name(component: str) -> str | None:
    """The worker of an `alive/` component name (`perception/<w>` -> `w`), else None."""
    prefix = "perception/"
    name = component[len(prefix):] if component.startswith(prefix) else ""
    return name if name and "/" not in name else None


class WorkerPool:
    """The live perception workers of one cell and their requests in flight."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._alive: list[str] = []  # in the order they came
        self._in_flight: dict[str, int] = {}
        self._suspect_until: dict[str, float] = {}
        self._turn = 0

    def seen(self, component: str, present: bool) -> None:
        """A liveliness change of an `alive/` component; only workers count."""
        name = worker_name(component)
        if name is None:
            return
        with self._lock:
            if present and name not in self._alive:
                self._alive.append(name)
                self._suspect_until.pop(name, None)  # it came back: a fresh start
            elif not present and name in self._alive:
                self._alive.remove(name)
                self._in_flight.pop(name, None)

    def alive(self) -> list[str]:
        """The workers holding a token now."""
        with self._lock:
            return list(self._alive)

    def is_alive(self, name: str) -> bool:
        """Whether `name` still holds its token."""
        with self._lock:
            return name in self._alive

    def choose(self, exclude: Iterable[str] = ()) -> str | None:
        """The worker for the next request, or None when no live worker is left to try.

        Fewest in flight first; among equals, the next in turn. Workers passed over
        (suspect) are chosen only when no other is left.
        """
        skip = set(exclude)
        with self._lock:
            now = self._clock()
            candidates = [w for w in self._alive if w not in skip]
            if not candidates:
                return None
            trusted = [w for w in candidates if self._suspect_until.get(w, 0.0) <= now]
            pool = trusted or candidates
            n = len(self._alive)
            order = {w: (self._alive.index(w) - self._turn) % n for w in pool}
            best = min(pool, key=lambda w: (self._in_flight.get(w, 0), order[w]))
            self._turn = (self._alive.index(best) + 1) % n
            self._in_flight[best] = self._in_flight.get(best, 0) + 1
            return best

    def done(self, name: str, answered: bool) -> None:
        """A request to `name` ended: answered, or lost (timed out, worker gone)."""
        with self._lock:
            if name in self._in_flight:
                self._in_flight[name] = max(0, self._in_flight[name] - 1)
            if answered:
                self._suspect_until.pop(name, None)
            else:
                self._suspect_until[name] = self._clock() + SUSPECT_S


def worker_key(cell_id: str, worker: str, service: str) -> str:
    """The key of one worker's own `service` (`perception/detect` -> `.../worker/<w>/detect`)."""
    return keys.key(cell_id, f"{keys.PERCEPTION_WORKER}/{worker}/{service.split('/', 1)[1]}")
