"""The one count of everything refused: readings, and factors the window or a
failed update lost, keyed by (sensor id, reason).

The intake owns the ledger and hands it to the stages that refuse (the
assembly, the innovation gate, the solver, the plugins' hooks). A reason is a
category (the values go into the detail), so a stream of bad readings makes a
few counters, not one per reading; the first few of each keep their full
message as examples.
"""

from __future__ import annotations

import logging
import math
import re
from collections import Counter
from typing import Callable

from ..measurement import Measurement
from .input_gate import is_time

log = logging.getLogger(__name__)

EXAMPLES_PER_REASON = 3   # readings kept as examples of each (sensor, reason)
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def category(reason: str) -> str:
    """A reason without the values in it."""
    return _NUMBER.sub("#", reason)


def sensor_key(sensor_id) -> str:
    """The id a rejection is counted under (a malformed id must not break the count)."""
    return sensor_id if isinstance(sensor_id, str) else "<invalid sensor id>"


class Ledger:
    def __init__(self):
        self.counts: Counter[tuple[str, str]] = Counter()
        # (sensor, reason) -> the first readings rejected for it, as (t_valid, full message)
        self.examples: dict[tuple[str, str], list[tuple[float, str]]] = {}
        # called with (reading, reason, detail) for each refused reading: the live
        # protocol answers each one with its input line. It must not raise
        self.listener: Callable[[Measurement, str, str], None] | None = None

    def reject(self, m: Measurement, reason: str, detail: str = "") -> None:
        self.count(sensor_key(m.sensor_id), reason, m.t_valid, detail)
        if self.listener is not None:
            self.listener(m, reason, detail)

    def count(self, sensor: str, reason: str, t=math.nan, detail: str = "") -> None:
        """One refused reading (or factor) of `sensor`, counted under its reason (a
        category: the values go into `detail`); the first few keep their full message."""
        k = (sensor, reason)
        self.counts[k] += 1
        if self.counts[k] <= EXAMPLES_PER_REASON:
            t = float(t) if is_time(t) else math.nan
            # a detail that is the reason with its values (category()) stands alone
            msg = reason if not detail else detail if category(detail) == reason else f"{reason}: {detail}"
            self.examples.setdefault(k, []).append((t, msg))
            log.warning("rejected %s reading at t=%.3f: %s", sensor, t, msg)
