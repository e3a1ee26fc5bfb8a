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
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from cell.bus import keys
from cell.bus.client import RawReply, unpack
from cell.bus.codec import BusError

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


LostHook = Callable[[str, str, str], None]  # (worker that lost it, why, worker it went to)


class _Replies:
    """The replies of one get as its callback hands them over, and whether it has ended.

    A callback (not a channel) so that the reply can wake the one who waits for it: the
    controller ticks its tree when a reply comes, not at its next tick (half a tick, 10 ms,
    of every motion, gripper and perception request).
    """

    def __init__(self, wake: threading.Event | None) -> None:
        self.items: deque[zenoh.Reply] = deque()
        self.ended = False
        self._wake = wake

    def put(self, reply: zenoh.Reply) -> None:
        self.items.append(reply)
        if self._wake is not None:
            self._wake.set()

    def end(self) -> None:
        self.ended = True
        if self._wake is not None:
            self._wake.set()


class PooledGet:
    """One query in flight, polled without blocking: the controller's and the bench's.

    A perception query goes to the pool's next worker when a pool with live workers is
    given, else (any other key, or no worker known) to the shared key where Zenoh picks.
    A worker that loses it (its token goes, it times out, nobody is there) hands it on
    to a worker not yet tried, `on_lost` told; when none is left, `poll` raises.
    """

    def __init__(self, session: zenoh.Session, cell_id: str, suffix: str,
                 payload: bytes | None = None, attachment: bytes | None = None,
                 timeout: float = 10.0, pool: WorkerPool | None = None,
                 worker_timeout: float | None = None, on_lost: LostHook | None = None,
                 wake: threading.Event | None = None) -> None:
        self.session, self.cell_id, self.suffix = session, cell_id, suffix
        self.wake = wake  # set when a reply comes or the query ends
        self.payload, self.attachment = payload, attachment
        self.timeout, self.worker_timeout = timeout, worker_timeout
        self.pool = pool if suffix.startswith("perception/") else None
        self.on_lost = on_lost
        self.tried: list[str] = []
        self.worker: str | None = None  # the worker it is with now
        self.answered_by: str | None = None
        self.deadline = 0.0
        self._replies: _Replies | None = None
        if not self._send():
            raise BusError("no_reply", f"{suffix}: no perception worker left to ask")

    def _send(self) -> bool:
        key, timeout = keys.key(self.cell_id, self.suffix), self.timeout
        self.worker = None
        if self.pool is not None and self.pool.alive():
            worker = self.pool.choose(exclude=self.tried)
            if worker is None:
                return False
            self.worker = worker
            self.tried.append(worker)
            key = worker_key(self.cell_id, worker, self.suffix)
            if self.worker_timeout is not None and len(self.pool.alive()) > 1:
                timeout = min(timeout, self.worker_timeout)  # another could answer sooner
        kwargs: dict[str, Any] = {"timeout": timeout}
        if self.payload is not None:
            kwargs["payload"] = self.payload
        if self.attachment is not None:
            kwargs["attachment"] = self.attachment
        # a fresh box per send: a rerouted query's late replies go to the old one
        self._replies = replies = _Replies(self.wake)
        self.session.get(key, zenoh.handlers.Callback(replies.put, drop=replies.end), **kwargs)
        self.deadline = time.monotonic() + timeout + 1.0
        return True

    def _reroute(self, why: str) -> bool:
        lost = self.worker
        if lost is None or self.pool is None:
            return False
        self.pool.done(lost, answered=False)
        if not self._send():
            return False
        if self.on_lost is not None:
            self.on_lost(lost, why, self.worker or "?")
        return True

    def _release(self) -> None:
        if self.worker is not None and self.pool is not None:
            self.pool.done(self.worker, answered=True)
        self.answered_by, self.worker = self.worker, None

    def poll(self) -> RawReply | None:
        """The reply once it is here; None while waiting; BusError when it cannot come.

        The error codes: `no_reply` (nobody serves the key), `timeout`, `reply_error`.
        """
        replies = self._replies
        if replies is None:  # cancelled
            return None
        reply = replies.items.popleft() if replies.items else None
        # ended, and nothing came before it ended (a reply may have come since the look above)
        if reply is None and replies.ended and not replies.items:
            if self._reroute("nobody answered"):
                return None
            self._release()
            raise BusError("no_reply", f"nobody answered {self.suffix}")
        if reply is None:
            gone = self.worker is not None and self.pool is not None and \
                not self.pool.is_alive(self.worker)
            late = time.monotonic() > self.deadline
            if (gone or late) and self._reroute("its token went" if gone else "it timed out"):
                return None
            if late:
                self._release()
                raise BusError("timeout", f"{self.suffix} timed out")
            return None
        try:
            raw = unpack(reply, self.suffix)
        except BusError as exc:
            if exc.code == "timeout" and self._reroute("it timed out"):
                return None
            self._release()
            raise
        self._release()
        return raw

    def cancel(self) -> None:
        """Forget it (a late reply is dropped); its worker is not to blame."""
        self._release()
        self._replies = None

    def wait(self) -> RawReply:
        """Block until the reply (for tools and benchmarks); BusError as `poll`."""
        while (raw := self.poll()) is None:
            time.sleep(0.0005)
        return raw
