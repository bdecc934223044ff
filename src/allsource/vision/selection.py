"""Maturity-based selection of feature measurements (paper IV-C).

Per camera and per frame (one navigation state):
1. when at least `min_mature` of its features are stage 2 or 3 (a landmark
   variable or a fixed landmark), only those are used: optimised 3D points
   are worth more than unconstrained rays;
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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class SelectionParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    enabled: bool = True
    max_stage1: int = Field(100, ge=1, description="per-camera cap on stage-1 features per frame")
    min_mature: int = Field(40, ge=1, description="stage-2/3 features per frame that suffice alone")
    max_total: int | None = Field(None, ge=1, description="cap on all selected features per frame "
                                  "(default: max_stage1)")


@dataclass
class FrameSelection:
    available: int
    selected: int
    mature: int
    length_threshold: int | None  # None: no cap applied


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
    if mature.sum() >= params.min_mature:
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
    cap = params.max_total or params.max_stage1
    if keep.sum() > cap:
        # rank the kept ones: stage 3 before stage 2 before stage 1, longer first
        order = np.lexsort((-lengths, -stages))
        ranked = order[keep[order]]
        keep = np.zeros(n, bool)
        keep[ranked[:cap]] = True
    return keep, FrameSelection(n, int(keep.sum()), int(mature.sum()), thr)
