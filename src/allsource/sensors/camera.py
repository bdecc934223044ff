"""Mono and stereo cameras that deliver feature tracks (paper III-B.5, IV-C).

Each tracked feature of a frame is one Measurement; all features of a frame
share t_valid. Values:
  camera         [track_id, u, v]
  stereo_camera  [track_id, uL, uR, v]   (rectified pair, right camera
                                           `baseline_m` along the left x axis)
Coordinates are pixels or normalised image coordinates (params.units); the
camera frame has z along the optical axis, x right, y down, and the rig's
`extrinsic` is the pose of the (left) camera in the body frame.

A reading only records the observation (factors() returns nothing); at each
periodic update, before the commit, `before_update` decides the complete
frames (measurement selection, vision/selection.py) and brings the factors
up to date (3-stage maturity, vision/maturity.py). See docs/cameras.md.
Simulated: feature tracks of landmarks on the route's facades (camera_sim.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..noise.robust import apply_robust
from ..vision.maturity import CameraModel, MaturityEngine, MaturityParams
from ..vision.selection import FrameSelection, SelectionParams, is_keyframe, select
from ..vision.tracks import TrackStore
from ..api import NoiseParams, SensorInfo, SensorPlugin
from . import camera_sim


class CameraNoise(NoiseParams):
    sigma: float = Field(1.0, gt=0, description="feature position noise, in params.units (px or normalised)")


class Intrinsics(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float = 0.0
    cy: float = 0.0
    s: float = 0.0


class CameraParams(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    units: Literal["pixels", "normalized"] = "pixels"
    intrinsics: Intrinsics | None = Field(None, description="required for pixels; identity for normalized")
    image_size: tuple[int, int] | None = Field(None, description="(width, height) px; readings outside are rejected")
    baseline_m: float | None = Field(None, gt=0, description="stereo only")
    maturity: MaturityParams = Field(default_factory=MaturityParams)
    selection: SelectionParams = Field(default_factory=SelectionParams)


@dataclass
class FrameRecord:
    """What the selection did with one frame (for Fig. 8)."""
    t: float
    available: int
    selected: int
    stage1: int
    mature: int
    length_threshold: int | None
    keyframe: bool = True      # False: too little image motion since the last used frame; none used


class CameraSensor(SensorPlugin):
    noise_mixture = False
    noise_mixture_note = "its features become smart factors and landmarks per update, not a factor per reading"
    refresh_frozen = True   # a landmark outlives the states that first saw it
    type_name = "camera"
    info = SensorInfo("extrinsic", "differential", ("pose",), 6)
    Noise = CameraNoise
    value_size = 3
    template_rate_hz = 4.0
    _stereo = False

    def __init__(self, config, rig):
        super().__init__(config, rig)
        try:
            self.params = CameraParams.model_validate(config.params or {})
        except ValidationError as e:
            raise ValueError(f"camera {config.id!r}: invalid params: {e}") from None
        p = self.params
        if p.units == "pixels" and p.intrinsics is None:
            raise ValueError(f"camera {config.id!r}: pixel units need params.intrinsics")
        if self._stereo and p.baseline_m is None:
            raise ValueError(f"stereo camera {config.id!r}: params.baseline_m is required")
        k = p.intrinsics if p.units == "pixels" else Intrinsics(fx=1.0, fy=1.0)
        robust = None
        if config.robust is not None:
            robust = lambda base: apply_robust(base, config.robust)  # noqa: E731
        self.model = CameraModel(gtsam.Cal3_S2(k.fx, k.fy, k.s, k.cx, k.cy), config.extrinsic.pose3(),
                                 self.noise.sigma, p.baseline_m if self._stereo else None, robust)
        self.engine = MaturityEngine(self.model, p.maturity)
        self.tracks = TrackStore()
        self.frame_log: list[FrameRecord] = []
        self._last_keyframe: tuple | None = None   # (t, {track: uv}) of the last used frame

    @classmethod
    def validate_noise(cls, noise):
        return cls.Noise.model_validate(noise or {})

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        params = CameraParams.model_validate(cfg.params or {})
        return camera_sim.simulate(truth, cfg, sim, rng, params, cls.validate_noise(cfg.noise), cls._stereo)

    # ------------------------------------------------------------------ readings
    def check(self, m):
        v = m.value.tolist()   # plain floats: this runs for every feature of every frame
        if v[0] != round(v[0]) or v[0] < 0:
            return "track id must be a non-negative integer"
        if self.params.image_size is not None and self.params.units == "pixels":
            w, h = self.params.image_size
            us = v[1:3] if self._stereo else v[1:2]
            vv = v[3] if self._stereo else v[2]
            tol = 5 * self.noise.sigma  # noise may push a feature at the border just outside
            if min(us) < -tol or max(us) > w + tol or vv < -tol or vv > h + tol:
                return "feature outside the image"
        return self.tracks.check(int(v[0]), m.t_valid)

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        self.tracks.add(int(m.value[0]), s, m.value[1:])
        return []

    # ------------------------------------------------------------------ per update
    def before_update(self, ctx, horizon: float) -> None:
        """Decide the complete frames, then update the factors of the tracks."""
        touched: dict[int, object] = {}
        for frame, ended in self.tracks.decide_until(horizon):
            for tr in ended:
                touched[id(tr)] = tr
            trs = frame.tracks
            obs = [self._obs_at(tr, frame.t) for tr in trs]
            uv = {tr.uid: self._image_point(o.z) for tr, o in zip(trs, obs)}
            key = is_keyframe(self.params.selection, frame.t, uv, self._last_keyframe, self.model.sigma)
            if key:
                self._last_keyframe = (frame.t, uv)
                keep, fs = select([tr.stage for tr in trs], [tr.length for tr in trs], self.params.selection)
            else:   # not a keyframe: nothing of it is used, so there is nothing to select
                keep = [False] * len(trs)
                fs = FrameSelection(len(trs), 0, sum(tr.stage >= 2 for tr in trs), None)
            for tr, o, k in zip(trs, obs, keep):
                o.used = bool(k)
                tr.decided += 1
                touched[id(tr)] = tr
            self.frame_log.append(FrameRecord(frame.t, fs.available, fs.selected,
                                              fs.available - fs.mature, fs.mature, fs.length_threshold, key))
        self.engine.update(list(touched.values()), ctx, horizon - self.rig.estimator.lag_s)

    def purge(self, t: float) -> None:
        """Live tracks forget the observations whose state left the window."""
        self.tracks.purge(t)

    def _image_point(self, z) -> np.ndarray:
        """(u, v) of the (left) camera: the keyframe rule's image position."""
        return np.array([z[0], z[2]]) if self._stereo else np.asarray(z[:2], float)

    @staticmethod
    def _obs_at(tr, t):
        """The track's observation in the frame at t (searched from the newest)."""
        for o in reversed(tr.obs):
            if o.state.t == t:
                return o
        raise KeyError(t)


class StereoCameraSensor(CameraSensor):
    type_name = "stereo_camera"
    value_size = 4
    _stereo = True
