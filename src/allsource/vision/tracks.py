"""Feature-track bookkeeping for one camera.

Each reading is one feature of one frame: (track id, image coordinates) at
the frame's time. Observations are grouped into frames (all features of a
frame share t_valid); a frame is *decided* once it is complete (its time is
behind the update horizon): the selection then marks which of its
observations are used. Only continuously tracked features count (paper
III-B.5): a track id missing from a decided frame ends its track, and the
same id seen again later starts a new track.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..api import StateKeys


@dataclass(eq=False)
class Observation:
    state: StateKeys
    z: np.ndarray              # (u, v) mono or (uL, uR, v) stereo
    used: bool | None = None   # None until its frame is decided
    in_graph: bool = False     # a stage-2/3 factor holds it (stage 1: the smart factor does)
    consumed: bool = False     # its factor went into the fixed-lag marginal or was dropped: never used again
    handle: object | None = None   # FactorHandle of its stage-2 projection factor
    host: StateKeys | None = None  # state whose pose its factor is on, once re-anchored (else `state`)
    rel: object | None = None      # re-anchored: gtsam.Pose3 of the observing body in the host's body


@dataclass(eq=False)
class Track:
    uid: int                   # unique per camera (ids may be reused by the front end)
    track_id: int              # id given by the front end
    obs: list[Observation] = field(default_factory=list)
    stage: int = 1
    landmark: int | None = None   # key of the landmark variable (stage 2)
    point: np.ndarray | None = None  # fixed landmark (stage 3)
    anchor: StateKeys | None = None  # state whose pose holds the landmark's prior
    prior: object | None = None      # FactorHandle of that prior
    smart: object | None = None     # FactorHandle of the stage-1 smart factor
    smart_size: int = 0             # used observations the smart factor holds
    smart_obs: list = field(default_factory=list)   # the observations it holds
    reanchored: list = field(default_factory=list)  # observations whose factor moved to a staying state
    purged: int = 0                 # observations dropped once their state left the window
    decided: int = 0                # observations whose frame was decided (used or not), purged included
    decided_seen: int = 0           # `decided` when stage 1 was last looked at
    ended: bool = False
    next_check: int = 0             # in-graph observations at which to test stage 3 again
    graph_t: float = -np.inf        # time of its newest observation with a landmark factor

    @property
    def length(self) -> int:
        """Number of frames tracked so far (used or not)."""
        return self.purged + len(self.obs)

    def drop_before(self, t: float) -> None:
        """Forget the observations whose state left the window (their factors are
        in the marginal or were never made)."""
        k = 0
        while k < len(self.obs) and self.obs[k].state.t < t and self.obs[k].used is not None:
            k += 1
        if k:
            del self.obs[:k]
            self.purged += k

    def used(self) -> list[Observation]:
        return [o for o in self.obs if o.used]


@dataclass
class Frame:
    t: float
    state: StateKeys
    tracks: list[Track] = field(default_factory=list)
    ids: set = field(default_factory=set)   # front-end track ids seen in it


class TrackStore:
    """Tracks of one camera. Frames are decided in time order."""

    def __init__(self):
        self.alive: dict = {}                 # front-end id -> live track
        self.frames: dict[float, Frame] = {}  # undecided frames by time
        self.last_decided_t: float = -np.inf
        self._next_uid = 0
        self.stats = {"tracks": 0, "observations": 0}

    def check(self, track_id: int, t: float) -> str | None:
        """Reason to reject a reading, or None."""
        if t <= self.last_decided_t:
            return "frame older than one already decided"
        f = self.frames.get(t)
        if f is not None and track_id in f.ids:
            return "track id twice in one frame"
        return None

    def add(self, track_id: int, state: StateKeys, z: np.ndarray) -> None:
        t = state.t
        f = self.frames.get(t)
        if f is None:
            f = self.frames[t] = Frame(t, state)
        tr = self.alive.get(track_id)
        if tr is not None:
            earlier = [ft for ft in self.frames if ft < t] + [self.last_decided_t]
            if tr.obs[-1].state.t < max(earlier):  # skipped a frame: a new track with a reused id
                self.alive[("gap", tr.uid)] = tr   # still ended by the decision of the frame it missed
                tr = None
        if tr is None:
            tr = self.alive[track_id] = Track(self._next_uid, track_id)
            self._next_uid += 1
            self.stats["tracks"] += 1
        f.tracks.append(tr)
        f.ids.add(track_id)
        tr.obs.append(Observation(state, np.asarray(z, float)))
        self.stats["observations"] += 1

    def decide_until(self, horizon: float):
        """Pop the complete frames (t <= horizon) in time order. Yields
        (frame, ended): the tracks that frame ended (alive before, absent now)."""
        for t in sorted(t for t in self.frames if t <= horizon):
            f = self.frames.pop(t)
            present = {id(tr) for tr in f.tracks}
            ended = []
            for tid, tr in list(self.alive.items()):
                # a track whose latest observation is older than this frame and absent from it ended
                if id(tr) not in present and tr.obs[-1].state.t < t:
                    tr.ended = True
                    ended.append(tr)
                    del self.alive[tid]
            self.last_decided_t = t
            yield f, ended

    def purge(self, t: float) -> None:
        """Live tracks forget the observations whose state left the window; one
        left with none (no frame came for a whole window) is over."""
        for tid, tr in list(self.alive.items()):
            tr.drop_before(t)
            if not tr.obs:
                tr.ended = True
                del self.alive[tid]

    def end_all(self) -> list[Track]:
        out = list(self.alive.values())
        for tr in out:
            tr.ended = True
        self.alive.clear()
        return out
