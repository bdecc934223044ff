"""Maturity-based selection of feature measurements (paper IV-C).

Per camera and per frame (one navigation state):
1. when at least `min_mature` of its features are stage 2 or 3 (a landmark
   variable or a fixed landmark), only those are used: optimised 3D points
   are worth more than unconstrained rays;
2. otherwise, when the stage-1 features exceed `max_stage1`, only the
   longest tracks are kept, with the length threshold read off the
   track-length distribution: the smallest length L such that at most
   `max_stage1` tracks are L frames long or longer.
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
    if mature.sum() >= params.min_mature:
        return mature, FrameSelection(n, int(mature.sum()), int(mature.sum()), None)
    keep = np.ones(n, bool)
    thr = None
    s1 = ~mature
    if s1.sum() > params.max_stage1:
        thr = length_threshold(lengths[s1], params.max_stage1)
        keep = mature | (lengths >= thr)
    return keep, FrameSelection(n, int(keep.sum()), int(mature.sum()), thr)
