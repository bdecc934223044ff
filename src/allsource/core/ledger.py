"""The one count of everything refused: readings, and factors the window or a
failed update lost, keyed by (sensor id, reason).

The intake owns the ledger and hands it to the stages that refuse (the
assembly, the innovation gate, the solver, the plugins' hooks). A reason is a
category (the values go into the detail), so a stream of bad readings makes a
few counters, not one per reading; the first few of each keep their full
message as examples. Unknown sensor ids are counted by name up to
UNKNOWN_IDS_NAMED of them, the others together: a stream of junk ids keeps
the ledger bounded.
"""

from __future__ import annotations

import logging
import math
import re
from collections import Counter
from typing import Callable

from ..measurement import Measurement
from .input_gate import UNKNOWN_SENSOR, finite_time

log = logging.getLogger(__name__)

EXAMPLES_PER_REASON = 3   # readings kept as examples of each (sensor, reason)
UNKNOWN_IDS_NAMED = 20    # unknown sensor ids counted by name; the others under OTHER_IDS
ID_CHARS = 80             # a longer unknown id is counted under OTHER_IDS too
OTHER_IDS = "<other unknown sensor ids>"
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
        self._unknown: set[str] = set()   # the unknown sensor ids counted by name
        self.substituted: Counter[tuple[str, str]] = Counter()   # (sensor, what): readings taken amended
        # called with (reading, reason, detail) for each refused reading: the live
        # protocol answers each one with its input line. It must not raise
        self.listener: Callable[[Measurement, str, str], None] | None = None

    def substitute(self, m: Measurement, what: str) -> None:
        """A reading taken with a part of it replaced (not a rejection)."""
        self.substituted[(sensor_key(m.sensor_id), what)] += 1

    def reject(self, m: Measurement, reason: str, detail: str = "") -> None:
        sensor = sensor_key(m.sensor_id)
        if reason == UNKNOWN_SENSOR and sensor not in self._unknown:
            # junk ids must not grow the count without bound: the first few by name, the others together
            if len(self._unknown) < UNKNOWN_IDS_NAMED and len(sensor) <= ID_CHARS:
                self._unknown.add(sensor)
            else:
                sensor = OTHER_IDS
        self.count(sensor, reason, m.t_valid, detail)
        if self.listener is not None:
            self.listener(m, reason, detail)

    def counted_as(self, sensor_id) -> str:
        """The id the rejections of a sensor not in the rig are counted under."""
        sensor = sensor_key(sensor_id)
        return sensor if sensor in self._unknown or sensor == "<invalid sensor id>" else OTHER_IDS

    def count(self, sensor: str, reason: str, t=math.nan, detail: str = "") -> None:
        """One refused reading (or factor) of `sensor`, counted under its reason (a
        category: the values go into `detail`); the first few keep their full message."""
        k = (sensor, reason)
        self.counts[k] += 1
        if self.counts[k] <= EXAMPLES_PER_REASON:
            t = finite_time(t)
            t = math.nan if t is None else t
            # a detail that is the reason with its values (category()) stands alone
            msg = reason if not detail else detail if category(detail) == reason else f"{reason}: {detail}"
            self.examples.setdefault(k, []).append((t, msg))
            log.warning("rejected %s reading at t=%.3f: %s", sensor, t, msg)
