"""Hypothesis strategies for bus payloads, shared by the parser and the live-queryable fuzz tests.

`FUZZ_EXAMPLES` in the environment raises the live tests' count for a long run (the
figures in BENCHMARKS.md); CI runs the default.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from typing import Any

from hypothesis import strategies as st

from cell.bus.codec import BusError, decode_object

LIVE_EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "150"))

scalars = (st.none() | st.booleans() | st.integers(-10**20, 10**20)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12))
json_values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=8) | st.dictionaries(st.text(max_size=8), inner,
                                                                 max_size=8),
    max_leaves=40,
)


def as_json(value: Any) -> bytes:
    """JSON bytes, NaN and Infinity as their bare (invalid) tokens."""
    return json.dumps(value).encode()


def mutated(valid: dict[str, Any]) -> st.SearchStrategy[bytes]:
    """A valid body with one field (or an unknown one) replaced by any JSON value."""
    return st.tuples(st.sampled_from([*valid, "unknown"]), json_values).map(
        lambda kv: as_json({**valid, kv[0]: kv[1]}))


def bodies(valid: dict[str, Any]) -> st.SearchStrategy[bytes]:
    """Random bytes, random JSON, a mutated valid body, or a truncated one."""
    raw = as_json(valid)
    return st.one_of(
        st.binary(max_size=2048),
        json_values.map(as_json),
        mutated(valid),
        st.integers(0, len(raw) - 1).map(lambda n: raw[:n]),
    )


def numbers(value: Any) -> list[float]:
    """Every number in a plain JSON-like value."""
    if isinstance(value, bool):
        return []
    if isinstance(value, int | float):
        return [float(value)]
    if isinstance(value, dict):
        return [x for v in value.values() for x in numbers(v)]
    if isinstance(value, list | tuple):
        return [x for v in value for x in numbers(v)]
    return []


def all_finite(value: Any) -> bool:
    """No NaN or Inf anywhere in a JSON-like value."""
    return all(math.isfinite(x) for x in numbers(value))


class Tally:
    """Replies per key and error code over a fuzz run (printed with `pytest -s`)."""

    def __init__(self, rss_before: int) -> None:
        self.codes: Counter[tuple[str, str]] = Counter()
        self.rss_before = rss_before  # KiB of the fuzzed process when the fuzz began

    def reply(self, key: str, payload: bytes, codes: set[str]) -> dict[str, Any]:
        """The reply JSON object; an error's code must be one of `codes`."""
        try:
            body = decode_object(payload)
        except BusError as exc:
            raise AssertionError(f"{key}: reply is not a JSON object ({exc})") from exc
        if body.get("ok") is False:
            err = body["error"]
            assert err["code"] in codes and err["message"], (key, err)
            self.codes[(key, err["code"])] += 1
        else:
            self.codes[(key, "ok")] += 1
        return body

    def summary(self) -> str:
        keys = sorted({k for k, _ in self.codes})
        return "\n".join(
            f"{k}: {sum(n for (kk, _), n in self.codes.items() if kk == k)} requests, "
            + ", ".join(f"{c} {n}" for (kk, c), n in sorted(self.codes.items()) if kk == k)
            for k in keys)


def rss_kib(pid: int) -> int:
    """Resident memory of a process (KiB), from /proc."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")
