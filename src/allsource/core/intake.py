"""The first stage: which readings are let in, and when.

The intake keeps the arrival clock, runs the checks of a reading on its own
(input_gate.py and the plugin's `check`), and holds a reading that arrives
far ahead of the clock until its time is confirmed (one reading must not
move the clock far ahead of the others: a wrong stamp would make every other
sensor's readings "going backwards"). It owns the ledger, where every stage
counts what it refuses. A refused reading does not move the clock: neither
one the checks here refuse nor one a later stage would (`screen`: a
duplicate, one before the window), so it makes no update due either.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable, Iterable, Iterator

import numpy as np

from ..api import Reject
from ..measurement import Measurement
from .input_gate import (UNKNOWN_SENSOR, Repeats, check_age, check_arrival, check_reading, common_form, finite_time,
                         passes, unknown_covariance)
from .ledger import Ledger, category
from .plugins import Plugins

AHEAD = "arrival time ahead of the other readings' (a wrong clock?)"
RIG_NOISE = "covariance with a NaN or a zero variance: the rig's noise used"


def _short(x) -> str:
    """A value for a message (a 400-digit int is not one to print)."""
    r = repr(x)
    return r if len(r) <= 40 else f"{r[:20]}...({len(r)} characters)"


class Intake:
    """`screen(m)`: the refusal (a Reject, or None) a later stage would make of
    m once it arrived, asked before m moves the clock (default: none)."""

    def __init__(self, cfg, t0: float, sensors: Plugins,
                 screen: Callable[[Measurement], Reject | None] = lambda m: None):
        self.cfg = cfg
        self.screen = screen
        self.clock = t0
        self.ledger = Ledger()
        self.sensors = sensors
        self.repeats = Repeats()
        self._clock_by: str | None = None   # the sensor whose reading set the clock (None: advance, the start)
        self._held: list[Measurement] = []   # readings far ahead of the clock, until confirmed
        self._contradicted = 0   # readings since that arrived well before them

    def admit(self, m: Measurement) -> Iterable[Measurement]:
        """The readings whose arrival time is confirmed by m, in arrival order
        (held ones, then m itself unless it is held or refused); the clock
        moves to each as it is handed on."""
        m = self._checked(m)
        if m is None:
            return ()
        if self._held:
            return self._with_held(m)
        if self._ahead(m):
            if not self._refused(m):
                self._held.append(m)   # until another sensor, or advance(), confirms its time
            return ()
        return () if self._refused(m) else (self._pass(m),)

    def on_time(self, m: Measurement, plugin) -> bool:
        """True when admit(m) would hand m on at once as it is, short of its values
        and its plugin's check: an active sensor's reading of the common form (no
        covariance, float times on the clock), none held, m not ahead, and no
        check of repeats to make. False says nothing."""
        return (not self._held and not plugin.one_reading_per_time and m.sensor_id in self.sensors.active
                and common_form(m, plugin, self.clock, self.cfg) and not self._ahead(m))

    def moved_to(self, m: Measurement) -> None:
        """m taken without admit (on_time, and its values checked): the clock moves as admit's would."""
        self._pass(m)

    def _checked(self, m: Measurement) -> Measurement | None:
        """m as taken (float times, the rig's noise for an unknown covariance) once
        the checks of it on its own passed; None when refused (counted)."""
        sid = m.sensor_id
        plugin = self.sensors.plugins.get(sid) if type(sid) is str else None
        try:
            if plugin is None or sid not in self.sensors.active or not passes(m, plugin, self.clock, self.cfg):
                if type(sid) is str and plugin is None:
                    self.ledger.reject(m, UNKNOWN_SENSOR)   # whatever its time: cheap, as junk ids come in floods
                    return None
                m = self._checked_in_full(m)
                plugin = self.sensors.plugins.get(m.sensor_id)
            reason = plugin.check(m)
            if reason:   # a plugin's reason may carry the values: count it by kind
                raise Reject(category(reason), reason)
            if plugin.one_reading_per_time:
                self.repeats.check(m)
        except Reject as r:
            self.ledger.reject(m, *r.args)
            return None
        except Exception as e:  # a value numpy cannot read, say
            self.ledger.reject(m, f"unreadable reading ({type(e).__name__})", str(e))
            return None
        return m

    def _checked_in_full(self, m: Measurement) -> Measurement:
        """input_gate.py's checks one by one, each refusal with its reason."""
        check_arrival(m, self.clock, self.cfg)
        if type(m.t_valid) is not float or type(m.t_arrival) is not float:   # an int, a Fraction
            m = replace(m, t_valid=float(m.t_valid), t_arrival=float(m.t_arrival))
        plugin = self.sensors.plugins.get(m.sensor_id)
        if unknown_covariance(m):
            m = replace(m, covariance=None)
            self.ledger.substitute(m, RIG_NOISE)
        check_reading(m, plugin, m.sensor_id in self.sensors.active)
        check_age(m, self.clock, self.cfg)
        return m

    def _with_held(self, m: Measurement) -> Iterator[Measurement]:
        if self._refused(m):   # a refused reading confirms no held one
            return
        yield from self._release(m)
        if self._ahead(m):
            if not self._refused(m):
                self._held.append(m)
            return
        if not self._refused(m):
            yield self._pass(m)

    def _ahead(self, m: Measurement) -> bool:
        """Far enough ahead of the clock to wait for a confirmation: clock_confirm_s, or
        sensor_step_s past a clock another sensor set (a step in this sensor's clock,
        while the others go on; a sensor left alone sets the clock itself)."""
        lead = m.t_arrival - self.clock + 1e-9
        return lead > self.cfg.clock_confirm_s or (lead > self.cfg.sensor_step_s
                                                   and self._clock_by not in (None, m.sensor_id))

    def advance(self, t: float) -> Iterator[Measurement]:
        """Move the clock to t without a reading; yields the held readings t confirms."""
        x = finite_time(t)
        if x is None:
            raise ValueError(f"advance({_short(t)}): the time must be a finite number of seconds")
        t = x
        if t > self.clock + self.cfg.max_clock_jump_s:
            raise ValueError(
                f"advance({t:.6g}) is {t - self.clock:.6g} s past the clock ({self.clock:.6g} s), "
                f"more than max_clock_jump_s ({self.cfg.max_clock_jump_s:g} s): a Unix or millisecond "
                "time among times since start? Advance in steps across a real gap that long")
        yield from self._release(None, t)
        if t > self.clock:
            self.clock, self._clock_by = t, None

    def end(self) -> Iterator[Measurement]:
        """No more readings will come. The held readings within clock_confirm_s of the
        clock that no reading contradicted are let in (a late sensor's last readings
        come after the others' end); nothing can confirm the others' time."""
        held, self._held = self._held, []
        for x in held:
            if self._contradicted or x.t_arrival > self.clock + self.cfg.clock_confirm_s - 1e-9:
                self.ledger.reject(x, AHEAD)
            elif not self._refused(x):
                yield self._pass(x)

    def _refused(self, m: Measurement) -> bool:
        r = self.screen(m)
        if r is not None:
            self.ledger.reject(m, *r.args)
        return r is not None

    def _pass(self, m: Measurement) -> Measurement:
        if m.t_arrival > self.clock:
            self.clock, self._clock_by = m.t_arrival, m.sensor_id
        return m

    def _release(self, m: Measurement | None, t: float | None = None) -> Iterator[Measurement]:
        """The readings held ahead of the clock (in arrival order) are let in once
        their time is confirmed: by a reading of another sensor that arrives at
        about their time, by advance(t), by the held sensor itself when it is
        the only active one, or by three of its readings in a row at its own
        rate (a sensor that resumed alone after a gap). They are refused once
        two readings arrived well before them, nearer the clock than them (the
        other sensors' clock goes on where it was)."""
        h = self._held
        if not h:
            return
        first = h[0]
        tol = self.cfg.clock_confirm_s
        if m is None:   # advance(t)
            ok = t >= first.t_arrival - tol
        elif m.t_arrival < first.t_arrival - min(tol, 0.5 * (first.t_arrival - self.clock)):
            # nearer the clock than the held reading (one held just clock_confirm_s ahead
            # is not confirmed by the next reading on the clock)
            self._contradicted += 1
            if self._contradicted >= 2:
                for x in h:
                    self.ledger.reject(x, AHEAD)
                self._held, self._contradicted = [], 0
            return
        elif m.sensor_id != first.sensor_id and all(x.sensor_id == first.sensor_id for x in h):
            ok = True
        elif self.sensors.active == {first.sensor_id} and m.t_valid > first.t_valid:
            ok = True
        else:
            ok = self._steady(h + [m])
        if not ok:
            return
        self._held, self._contradicted = [], 0
        for x in h:
            if not self._refused(x):
                yield self._pass(x)

    def _steady(self, ms: list[Measurement]) -> bool:
        """Three or more readings of one sensor at about its rate, in order."""
        plugins = self.sensors.plugins
        if len(ms) < 3 or len({x.sensor_id for x in ms}) != 1 or ms[0].sensor_id not in plugins:
            return False
        period = 1.0 / plugins[ms[0].sensor_id].config.rate_hz
        gaps = np.diff([x.t_valid for x in ms])
        return bool(np.all(gaps > 0.5 * period) and np.all(gaps < 1.5 * period))
