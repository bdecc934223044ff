"""Maturity-based selection of feature measurements (paper IV-C).

Per camera and per frame (one navigation state):
1. when at least `min_mature` of its features are stage 2 or 3 (a landmark
   variable or a fixed landmark), only those are used: optimised 3D points
   are worth more than unconstrained rays. By default `min_mature` is the
   frame's budget (the cap of step 3): the mature ones alone suffice once
   they fill it. A lower figure drops rays the budget had room for, which
   costs accuracy and saves no time (60 s of the `cameras` scenario: RMS
   17 % above no selection with min_mature 40, 2 % below it with the
   budget, at the same update time);
2. otherwise, when the stage-1 features exceed `max_stage1`, only the
   longest tracks are kept, with the length threshold read off the
   track-length distribution: the smallest length L such that at most
   `max_stage1` tracks are L frames long or longer; the places left go to
   tracks of length L-1 (the first ones), so the cap is met, not undershot.
3. whatever was kept is capped at `max_total` per frame (the paper keeps the
   selected count of each camera "roughly under" its threshold, Fig. 8):
   fixed landmarks (stage 3, the cheapest) first, then the longest tracks.
   While the vehicle stands still the mature landmarks alone can exceed the
   cap frame after frame, and they are what the inference time is spent on.
Before these, a frame is used at all only if it is a keyframe (`is_keyframe`):
its features moved (median image motion of the tracks it shares with the
last used frame, 5 noise sigmas by default), or a second passed. Moving,
every frame is one; standing still, one a second is. A frame within the
budget is always used: skipping it saves little, and a camera that sees
little (a stop facing an empty corner, the side cameras at a stop) loses
what it has (180 s, seeds 11-13: RMS ratio 1.07 against 1.24 when such
frames were skipped, at about the same time ratio; CHANGELOG.md, measurement history).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class SelectionParams(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    enabled: bool = True
    max_stage1: int = Field(100, ge=1, description="per-camera cap on stage-1 features per frame")
    min_mature: int | None = Field(None, ge=1, description="stage-2/3 features per frame that suffice "
                                   "alone (None: the per-frame budget, max_total or else max_stage1)")
    max_total: int | None = Field(None, ge=1, description="cap on all selected features per frame "
                                  "(default: max_stage1)")
    # keyframes: a frame taken from where the last used one was adds no parallax, only another
    # pose tied to every landmark in view, and those poses make one dense clique that iSAM2
    # re-eliminates at every update of a stop
    keyframe_min_parallax_sigmas: float | None = Field(
        5.0, gt=0, description="a frame is used only if its features moved this much (median over the "
        "tracks it shares with the last used frame, in noise sigmas) or keyframe_max_interval_s "
        "passed, or it shares fewer than keyframe_min_common tracks (None: every frame)")
    keyframe_min_common: int = Field(10, ge=1)
    keyframe_min_features: int | None = Field(
        None, ge=0, description="a frame with at most this many features is always used: skipping it "
        "saves little, and it drops what little vision there is (None: the frame's budget, max_total "
        "or else max_stage1)")
    keyframe_max_interval_s: float = Field(1.0, gt=0)
    # a rate cap: at speed every frame has parallax, and each used frame costs a pose tied to
    # every landmark in view
    keyframe_min_interval_s: float | None = Field(
        None, gt=0, description="a frame closer than this to the last used frame of the camera is not "
        "used, whatever its parallax (None: no cap)")

    @property
    def budget(self) -> int:
        """Features a frame may use: max_total, else max_stage1."""
        return self.max_total or self.max_stage1


@dataclass
class FrameSelection:
    available: int
    selected: int
    mature: int
    length_threshold: int | None  # None: no cap applied


def is_keyframe(params: SelectionParams, t: float, uv: dict, last: tuple | None, sigma: float) -> bool:
    """uv: track -> image position (2,) of this frame's features; last: (t, uv)
    of the last used frame of this camera, or None; sigma: the feature noise.
    The median image motion of the shared tracks is the frame's parallax (with
    the rotation in it: a turn is worth a frame too); standing still it is
    the noise alone, about 1.7 sigma."""
    if not params.enabled or last is None:
        return True
    t0, uv0 = last
    if params.keyframe_min_interval_s is not None and t - t0 < params.keyframe_min_interval_s - 1e-9:
        return False
    if params.keyframe_min_parallax_sigmas is None:
        return True
    floor = params.keyframe_min_features
    if len(uv) <= (floor if floor is not None else params.budget):
        return True
    if t - t0 >= params.keyframe_max_interval_s - 1e-9:
        return True
    common = [k for k in uv if k in uv0]
    if len(common) < params.keyframe_min_common:
        return True
    moved = np.median(np.linalg.norm(np.array([uv[k] for k in common]) - np.array([uv0[k] for k in common]), axis=1))
    return bool(moved >= params.keyframe_min_parallax_sigmas * sigma)


def length_threshold(lengths, cap: int) -> int:
    """Smallest L with #(lengths >= L) <= cap (1 when all fit)."""
    lengths = np.asarray(lengths, int)
    if lengths.size <= cap:
        return 1
    # the (cap+1)-th longest length must be excluded: threshold just above it
    srt = np.sort(lengths)[::-1]
    return int(srt[cap]) + 1


def select(stages, lengths, params: SelectionParams) -> tuple[np.ndarray, FrameSelection]:
    """Boolean mask of the features of one frame to use.

    stages, lengths: per feature, its maturity stage (1, 2, 3) and track length
    (frames tracked so far, this one included)."""
    stages = np.asarray(stages, int)
    lengths = np.asarray(lengths, int)
    n = stages.size
    mature = stages >= 2
    if not params.enabled:
        return np.ones(n, bool), FrameSelection(n, n, int(mature.sum()), None)
    thr = None
    cap = params.budget
    if mature.sum() >= (params.min_mature or cap):
        keep = mature.copy()
    else:
        keep = np.ones(n, bool)
        s1 = ~mature
        if s1.sum() > params.max_stage1:
            thr = length_threshold(lengths[s1], params.max_stage1)
            keep = mature | (lengths >= thr)
            # ties just below the threshold fill the places left (the first ones): a frame of
            # equally long new tracks (the first frame, the end of a stop) still gets the cap
            left = params.max_stage1 - int((s1 & keep).sum())
            ties = np.flatnonzero(s1 & (lengths == thr - 1))[:left]
            keep[ties] = True
    if keep.sum() > cap:
        # rank the kept ones: stage 3 before stage 2 before stage 1, longer first
        order = np.lexsort((-lengths, -stages))
        ranked = order[keep[order]]
        keep = np.zeros(n, bool)
        keep[ranked[:cap]] = True
    return keep, FrameSelection(n, int(keep.sum()), int(mature.sum()), thr)
