"""The 3-stage representation of a tracked feature (paper III-B.5).

Stage 1: no landmark variable. The used observations of the track form one
  GTSAM smart factor (SmartProjectionPoseFactorCal3_S2 with the camera's
  body_P_sensor; for stereo, of the left camera: see smart_factor), which
  triangulates internally and constrains only the poses.
  A smart factor cannot be changed once iSAM2 holds it, so when the track
  grows the old one is removed and a new one with all used observations is
  added (at most once per periodic update).
Stage 2: once the track is well triangulated (enough observations, parallax,
  small reprojection error, sensible depth), the smart factor is removed, a
  landmark variable is created at the triangulated point (with a loose
  bearing-and-range prior from the first pose that saw it: relative, so it
  adds no information on where the rig is, and it keeps the landmark
  determined when a bad step puts it behind the cameras, whose projection
  factors then have no Jacobian) and every used
  observation becomes a GenericProjectionFactorCal3_S2 (GenericStereoFactor3D
  for stereo). Later observations are single projection factors.
Stage 3: once the landmark's uncertainty (largest standard deviation; by
  default given the current poses, optionally iSAM2's marginal) is small, later observations use the point as a fixed quantity:
  a projection factor on the pose alone (factors/fixed_projection.py), so
  they add no landmark fill-in. The landmark variable and its earlier
  factors stay as they were.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..factors.fixed_projection import fixed_projection_factor, fixed_stereo_factor
from .tracks import Track


class MaturityParams(BaseModel):
    """Thresholds of the stage changes (rig: sensor `params.maturity`)."""
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    stage2_min_observations: int = Field(4, ge=2, description="used observations before triangulating")
    stage2_min_parallax_deg: float = Field(2.0, ge=0, description="largest angle between the rays")
    stage2_max_reprojection: float = Field(2.0, gt=0, description="RMS reprojection error, in noise sigmas")
    max_distance_m: float = Field(80.0, gt=0, description="farther landmarks stay stage 1")
    min_depth_m: float = Field(0.2, gt=0)
    promote_with_parallax_pair: bool = Field(
        True, description="on promotion also use the track's first and last observations if the "
        "selection skipped them (they carry the parallax)")
    # relative on purpose: an absolute prior on the point says "it is where today's poses put
    # it", which the data never said; each is weak, but thousands summed to an absolute position
    # fix (50 m, IMU + front camera, 150 s: NEES 37 instead of 3). A range from the pose that
    # first saw it keeps the point's depth determined and says nothing about where the rig is
    landmark_prior_sigma_m: float = Field(50.0, gt=0, description="sigma of the loose bearing-range prior from the "
                                          "first observing pose that keeps a new landmark determined")
    stage3_max_sigma_m: float = Field(0.05, gt=0, description="largest marginal std for a fixed landmark")
    stage3_min_observations: int = Field(6, ge=2)
    stage3_checks_per_update: int = Field(5, ge=0, description="marginal-covariance checks per camera and "
                                          "update at most (each costs a partial Bayes-tree solve)")
    stage3_uncertainty: Literal["relative", "marginal"] = Field(
        "marginal", description="relative: covariance of the point given the current poses (its own "
        "triangulation quality); marginal: iSAM2's marginal, which also carries the drift of the poses")
    smart_linearization: Literal["HESSIAN", "JACOBIAN_SVD", "JACOBIAN_Q"] = Field(
        "JACOBIAN_SVD", description="JACOBIAN_*: QR elimination cannot take rank-deficient Hessian blocks")
    smart_degeneracy: Literal["ZERO_ON_DEGENERACY", "HANDLE_INFINITY"] = Field(
        "HANDLE_INFINITY", description="HANDLE_INFINITY: a track without parallax (standing still, "
        "pure rotation) still constrains the rotation, as a point at infinity")
    outlier_sigmas: float | None = Field(
        10.0, gt=0, description="smart-factor outlier rejection, in sigmas (None: off; a poor initial "
        "guess, e.g. an unknown gyro bias, makes every track look like an outlier)")
    stages: int = Field(3, ge=1, le=3, description="highest stage used (1: smart factors only)")
    # a landmark variable ties every state that sees it: the window's cost grows with their number
    # (Scenario 1, 3 cameras, 10 s window: 800 landmarks, 5,600 factors, 300 ms an update)
    max_landmarks: int | None = Field(None, ge=0, description="landmark variables of this camera observed "
                                      "within the fixed-lag window (lag_s, whatever the backend) at most; a "
                                      "track that matures beyond it stays stage 1 (None: no limit)")
    # iSAM2's fixed-lag smoother never relinearizes a variable of a marginal factor again: a
    # landmark that stays while its leaving observations join the marginal is frozen where it
    # was first triangulated, and IMU + cameras ran away (docs/cameras.md, "Under the fixed lag")
    leaving_observations: Literal["reanchor", "drop", "marginal"] = Field(
        "marginal", description="fixed lag: what becomes of a leaving state's observation of a landmark "
        "that stays. reanchor: it moves onto the landmark's earliest staying observer, the two bodies "
        "held at their estimated relative pose; drop: it is lost; marginal: it joins the marginal "
        "(the landmark is frozen)")


@dataclass
class CameraModel:
    """Intrinsics, extrinsic and noise of one (mono or stereo) camera."""
    K: gtsam.Cal3_S2
    body_P_cam: gtsam.Pose3
    sigma: float                       # measurement noise, in the measurement's units
    baseline: float | None = None      # stereo: right camera along the left camera's x axis
    robust: object | None = None       # callable(base noise) -> noise, the rig's robust loss
    _noise: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def stereo(self) -> bool:
        return self.baseline is not None

    @property
    def k5(self) -> np.ndarray:
        return np.asarray(self.K.vector(), float)  # fx, fy, s, cx, cy

    def noise(self, dim: int):
        # one model per dimension, shared by every factor: a camera makes thousands of factors
        # an update, and GTSAM's factors only read their noise model
        n = self._noise.get(dim)
        if n is None:
            base = gtsam.noiseModel.Isotropic.Sigma(dim, self.sigma)
            n = self._noise[dim] = self.robust(base) if self.robust is not None else base
        return n

    def camera_poses(self, body: gtsam.Pose3) -> list[gtsam.Pose3]:
        left = body.compose(self.body_P_cam)
        if not self.stereo:
            return [left]
        return [left, left.compose(gtsam.Pose3(gtsam.Rot3(), np.array([self.baseline, 0.0, 0.0])))]

    def split(self, z: np.ndarray) -> list[np.ndarray]:
        """Per physical camera (u, v) of one observation."""
        if not self.stereo:
            return [np.asarray(z[:2], float)]
        return [np.array([z[0], z[2]]), np.array([z[1], z[2]])]


class MaturityEngine:
    """Turns the used observations of the tracks of one camera into factors
    and moves tracks through the stages."""

    def __init__(self, cam: CameraModel, params: MaturityParams):
        self.cam = cam
        self.p = params
        sp = gtsam.SmartProjectionParams(getattr(gtsam.LinearizationMode, params.smart_linearization),
                                         getattr(gtsam.DegeneracyMode, params.smart_degeneracy))
        sp.setLandmarkDistanceThreshold(params.max_distance_m)
        if params.outlier_sigmas is not None:
            sp.setDynamicOutlierRejectionThreshold(params.outlier_sigmas * cam.sigma)
        self._smart_params = sp
        if cam.stereo:
            self._Ks = gtsam.Cal3_S2Stereo(*cam.k5, cam.baseline)
        self.stage_counts = {1: 0, 2: 0, 3: 0}  # transitions into each stage
        self.rejected_triangulations = 0
        self.restarts = 0    # tracks that outlived their landmark and started again
        self.dropped_observations = 0   # from states that left: trimmed smart factors, dropped landmark rays
        self.reanchored_observations = 0   # moved onto a staying state (_window_edge)
        self._held: dict[int, tuple] = {}   # state index -> (state, tracks with a projection factor on it)
        self._K = cam.K.K()
        self._K_inv = np.linalg.inv(self._K)
        self._frames: dict[int, list] = {}
        self._tried: dict[int, np.ndarray | None] = {}   # uid -> triangulate(), of this update's stage-1 tracks
        self._smart: dict[int, Track] = {}   # tracks with a smart factor (uid -> track)
        self._landmarks: dict[int, Track] = {}   # tracks with a landmark observed in the window (uid -> track)

    @property
    def landmarks_in_window(self) -> int:
        """Landmarks counted against max_landmarks (as of the last update)."""
        return len(self._landmarks)

    # ------------------------------------------------------------------ factors
    def smart_factor(self, track: Track, obs=None):
        # stereo: the left camera's rays only. GTSAM's stereo-capable smart factor (the rig
        # variant) accepts only HESSIAN linearization, which QR elimination cannot take, and a
        # stereo track is promoted to stage 2 as soon as its disparity triangulates it anyway
        f = gtsam.SmartProjectionPoseFactorCal3_S2(gtsam.noiseModel.Isotropic.Sigma(2, self.cam.sigma),
                                                   self.cam.K, self.cam.body_P_cam, self._smart_params)
        for o in (track.used() if obs is None else obs):
            f.add(self.cam.split(o.z)[0], o.state.pose)
        return f

    def projection_factor(self, o, landmark_key: int):
        """On the pose of the observation's host (its own state unless re-anchored)."""
        c = self.cam
        host = o.host or o.state
        body_P_cam = c.body_P_cam if o.rel is None else o.rel.compose(c.body_P_cam)
        if c.stereo:
            return gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(*o.z[:3]), c.noise(3), host.pose,
                                               landmark_key, self._Ks, False, False, body_P_cam)
        return gtsam.GenericProjectionFactorCal3_S2(o.z[:2], c.noise(2), host.pose, landmark_key,
                                                    c.K, False, False, body_P_cam)

    def fixed_factor(self, o, point):
        c = self.cam
        if c.stereo:
            return fixed_stereo_factor(o.state.pose, point, o.z[:3], c.k5, c.baseline, c.body_P_cam, c.noise(3))
        return fixed_projection_factor(o.state.pose, point, o.z[:2], c.k5, c.body_P_cam, c.noise(2))

    # ------------------------------------------------------------------ triangulation
    def triangulate(self, track: Track, ctx) -> np.ndarray | None:
        """The landmark if the track is well triangulated, else None. All the
        track's observations count (used or not): triangulating adds nothing to
        the graph, and a track whose observations the selection skipped must
        still be able to mature."""
        return self.triangulate_many([track], ctx)[0]

    def triangulate_many(self, tracks: list[Track], ctx) -> list[np.ndarray | None]:
        """triangulate() of each track. The rays, the parallax test and the
        reprojection check of all tracks are computed together: per track, a
        dozen small numpy calls cost more than the arithmetic (most tries end
        before triangulating). The products whose rounding depends on how the rows
        are batched (the rays' dot with the first, the mean squared error) are
        still taken per track, so each decision and point is the per-track one."""
        p = self.p
        out: list[np.ndarray | None] = [None] * len(tracks)
        frames, zs, spans = [], [], []   # per ray: (rotation, centre, pose), (u, v); per track: its rows
        for i, tr in enumerate(tracks):
            # decided frames only, whose state is still in the window and whose ray no marginal
            # holds already: the landmark's own factors must carry the parallax that placed it
            used = [o for o in tr.obs if o.used is not None and not o.consumed and ctx.in_window(o.state)]
            if len(used) < p.stage2_min_observations:
                continue
            start = len(frames)
            for o in used:
                cams = self._camera_frames(o.state, ctx)
                if cams is None:
                    del frames[start:], zs[start:]
                    break
                frames.extend(cams)
                zs.extend(self.cam.split(o.z))
            else:
                spans.append((i, start, len(frames)))
        if not spans:
            return out
        R = np.array([f[0] for f in frames])
        Z = np.array(zs)
        # bearing rays in the navigation frame: parallax from the widest pair with the first
        uv1 = np.column_stack([Z, np.ones(len(Z))]) @ self._K_inv.T
        rays = np.einsum("nij,nj->ni", R, uv1)
        rays /= np.linalg.norm(rays, axis=1)[:, None]
        min_cos = np.array([(rays[a:b] @ rays[a]).min() for _, a, b in spans])
        wide = np.degrees(np.arccos(np.clip(min_cos, -1.0, 1.0))) >= p.stage2_min_parallax_deg
        points, rows = [], []
        for (i, a, b), w in zip(spans, wide):
            if not (w or self.cam.stereo):
                continue
            try:
                pt = np.asarray(gtsam.triangulatePoint3([f[2] for f in frames[a:b]], self.cam.K, zs[a:b],
                                                        1e-9, True), float)
            except RuntimeError:
                self.rejected_triangulations += 1
                continue
            if not np.all(np.isfinite(pt)):   # a degenerate set of rays: NaN would pass every check
                self.rejected_triangulations += 1
                continue
            points.append((i, pt))
            rows.append(np.arange(a, b))
        if not points:
            return out
        sizes = [len(r) for r in rows]
        rows = np.concatenate(rows)
        C = np.array([frames[k][1] for k in rows])
        fits = self._fits(np.repeat([pt for _, pt in points], sizes, axis=0), R[rows], C, Z[rows], sizes)
        for (i, pt), ok in zip(points, fits):
            if ok:
                out[i] = pt
            else:
                self.rejected_triangulations += 1
        return out

    def _fits(self, pts: np.ndarray, R: np.ndarray, C: np.ndarray, Z: np.ndarray, sizes: list[int]) -> list[bool]:
        """Per point (its rays `sizes` rows each): in front of every camera within
        range, reprojecting to within stage2_max_reprojection sigmas (RMS)."""
        p = self.p
        pc = np.matmul((pts - C)[:, None, :], R)[:, 0]   # R^T (p - c): the point in each camera
        bad = (pc[:, 2] < p.min_depth_m) | (np.linalg.norm(pc, axis=1) > p.max_distance_m)
        with np.errstate(divide="ignore", invalid="ignore"):   # a point behind a camera is bad already
            uv = (pc / pc[:, 2:3]) @ self._K.T
        err2 = np.sum(np.square(uv[:, :2] - Z), axis=1)
        starts = np.cumsum(sizes) - sizes
        thr = p.stage2_max_reprojection * self.cam.sigma
        # the mean per point: a segmented sum adds in another order than np.mean does
        return [not b and bool(np.sqrt(np.mean(err2[a:a + n])) <= thr)
                for a, n, b in zip(starts, sizes, np.logical_or.reduceat(bad, starts))]

    def _camera_frames(self, state, ctx):
        """(navigation-frame rotation, centre, pose) of each physical camera at a state (cached per update)."""
        F = self._frames.get(state.index)
        if F is None:
            est = ctx.estimate(state)
            if est is None:
                return None
            F = self._frames[state.index] = [(P.rotation().matrix(), np.asarray(P.translation(), float), P)
                                                for P in self.cam.camera_poses(est[0])]
        return F

    def _stage3_ready(self, tr: Track, ctx) -> bool:
        thr2 = self.p.stage3_max_sigma_m ** 2
        rel = self.relative_covariance(tr, ctx)
        # given the poses the point is known at least as well as its marginal: a cheap pre-check
        if rel is None or np.max(np.linalg.eigvalsh(rel)) >= thr2:
            return False
        if self.p.stage3_uncertainty == "relative":
            return True
        if self._checks_left <= 0:
            tr.next_check = 0  # not checked: try again at the next update
            return False
        self._checks_left -= 1
        cov = ctx.marginal_covariance(tr.landmark)
        return cov is not None and np.max(np.linalg.eigvalsh(cov)) < thr2

    def relative_covariance(self, tr: Track, ctx) -> np.ndarray | None:
        """Covariance of the landmark from its in-graph observations with the
        poses held at their estimates (the triangulation's own uncertainty)."""
        pt = ctx.value(tr.landmark)
        if pt is None:
            return None
        pt = np.asarray(pt, float)
        fx, fy, sk = self.cam.k5[:3]
        info = np.zeros((3, 3))
        est = ctx.estimate(tr.anchor)
        if est is not None:  # the anchor prior: range along the ray, bearing across it
            u = pt - est[0].translation()
            rng = max(np.linalg.norm(u), 1e-3)
            u /= rng
            across = rng * self._prior_bearing_sigma(rng)
            info += np.outer(u, u) / self.p.landmark_prior_sigma_m ** 2 + (np.eye(3) - np.outer(u, u)) / across ** 2
        for o in tr.obs:
            if not o.in_graph or not ctx.in_window(o.state):   # out of the window: in the marginal
                continue
            est = ctx.estimate(o.state)
            if est is None:
                return None
            for P in self.cam.camera_poses(est[0]):
                Rc = P.rotation().matrix()
                x, y, z = Rc.T @ (pt - P.translation())
                if z <= 0:
                    return None
                d = np.array([[fx / z, sk / z, -(fx * x + sk * y) / z ** 2], [0, fy / z, -fy * y / z ** 2]])
                J = d @ Rc.T
                info += J.T @ J / self.cam.sigma ** 2
        try:
            return np.linalg.inv(info)
        except np.linalg.LinAlgError:
            return None

    # ------------------------------------------------------------------ per update
    def update(self, tracks: list[Track], ctx, since: float = -np.inf) -> None:
        """Bring the graph up to date with the tracks' used observations.
        `since`: the start of the window (a landmark last observed before it
        no longer counts against max_landmarks)."""
        ctx = _CachedEstimates(ctx)  # tracks share states: one estimate lookup per state and update
        self._frames: dict[int, list] = {}
        self._checks_left = self.p.stage3_checks_per_update
        self._tried = {}
        for uid, tr in list(self._landmarks.items()):
            # observed last before the window's start: under the fixed lag it has left with it
            if tr.landmark is None or tr.graph_t < since:
                del self._landmarks[uid]
        # the stage-1 bookkeeping of every track first, so that their tries can be computed together
        due = {tr.uid for tr in tracks if tr.stage == 1 and self._stage1_due(tr, ctx)}
        if self.p.max_landmarks is None:   # under a budget, whether a track is tried depends on those before it
            cand = [tr for tr in tracks if tr.uid in due and self._may_promote(tr)]
            self._tried = dict(zip((tr.uid for tr in cand), self.triangulate_many(cand, ctx)))
        for tr in tracks:
            if tr.stage == 1:
                if tr.uid in due:
                    self._stage1(tr, ctx)
            elif tr.stage == 2:
                self._stage2(tr, ctx)
            else:
                self._stage3(tr, ctx)
        self._window_edge(ctx)
        self._trim_smart(ctx)

    def _trim_smart(self, ctx) -> None:
        """Before the oldest states leave the window: a smart factor that also
        sees states that stay loses the leaving states' observations (rebuilt
        without them). Marginalized whole, it would tie every state that stays
        and saw the track into the marginal, and iSAM2 never relinearizes a
        variable of a marginal factor again: all poses of the window frozen
        where they were (the cameras scenario, seed 16: diverged at 136 s). The
        leaving observation of each such track is lost."""
        for uid, tr in list(self._smart.items()):
            if tr.stage != 1 or tr.smart is None or not ctx.live(tr.smart):
                del self._smart[uid]
                continue
            if not ctx.leaving(tr.smart_obs[0].state):   # in time order: the oldest leaves first
                continue
            leave = [o for o in tr.smart_obs if ctx.leaving(o.state)]
            if len(leave) == len(tr.smart_obs):
                continue
            ctx.remove_factor(tr.smart)
            for o in leave:
                o.consumed = True
                self.dropped_observations += 1
            keep = [o for o in tr.smart_obs if not o.consumed]
            tr.smart = ctx.add_factor(self.smart_factor(tr, keep)) if len(keep) >= 2 or self.cam.stereo else None
            tr.smart_size, tr.smart_obs = (len(keep), keep) if tr.smart is not None else (0, [])

    def _window_edge(self, ctx) -> None:
        """Before the oldest states leave the window: a landmark that stays
        keeps no factor on them (`leaving_observations`), and its anchor prior
        moves to its earliest observer that stays. Marginalized, those
        observations would join the landmark and every later state that saw it
        in one dense marginal factor, and iSAM2 would hold the landmark where
        it was first triangulated while the later frames still observe it.

        reanchor: each such observation becomes a projection factor from the
        landmark's earliest staying observer, through that body's estimated
        pose relative to the leaving one (what the marginal would keep, given
        that relative pose; the IMU between them is marginalized as usual), so
        the landmark stays free and no new pair of variables is tied. drop:
        OKVIS's choice (Leutenegger et al., IJRR 2015); what they held is lost."""
        if self.p.leaving_observations == "marginal":
            return
        live, leaving = ctx.live, ctx.leaving
        tracks: dict[int, Track] = {}
        for idx, (state, trs) in list(self._held.items()):
            if leaving(state) or not ctx.in_window(state):
                del self._held[idx]
                if ctx.in_window(state):
                    tracks.update((tr.uid, tr) for tr in trs)
        for tr in sorted(tracks.values(), key=lambda tr: tr.uid):
            if tr.landmark is None:
                continue
            held = [o for o in (*tr.reanchored, *tr.obs) if live(o.handle)]
            leave = [o for o in held if leaving(o.host or o.state)]
            prior_leaves = live(tr.prior) and leaving(tr.anchor)
            if not (leave or prior_leaves) or len(leave) == len(held):
                continue   # nothing leaves, or the landmark goes with them
            stay = min((o.host or o.state for o in held if not leaving(o.host or o.state)), key=lambda s: s.t)
            stay_est = ctx.estimate(stay)
            for o in leave:
                ctx.remove_factor(o.handle)
                o.handle = None
                if self.p.leaving_observations == "drop" or stay_est is None:
                    o.consumed = True
                    self.dropped_observations += 1
                    continue
                self._reanchor(tr, o, stay, stay_est[0], ctx)
            if prior_leaves:
                pt = ctx.value(tr.landmark)
                if stay_est is not None and pt is not None:
                    ctx.remove_factor(tr.prior)
                    tr.prior = ctx.add_factor(self._anchor_prior(stay, tr.landmark, stay_est[0],
                                                                 np.asarray(pt, float)))
                    tr.anchor = stay
                    self._held.setdefault(stay.index, (stay, set()))[1].add(tr)

    def _reanchor(self, tr: Track, o, stay, stay_pose: gtsam.Pose3, ctx) -> None:
        """Move a leaving observation's factor onto the staying state `stay`."""
        host = o.host or o.state
        est = ctx.estimate(host)
        if est is None:
            o.consumed = True
            self.dropped_observations += 1
            return
        rel = stay_pose.between(est[0])
        o.rel = rel if o.rel is None else rel.compose(o.rel)
        o.host = stay
        o.handle = ctx.add_factor(self.projection_factor(o, tr.landmark))
        if o not in tr.reanchored:
            tr.reanchored.append(o)
        self._held.setdefault(stay.index, (stay, set()))[1].add(tr)
        self.reanchored_observations += 1

    def _stage1_due(self, tr: Track, ctx) -> bool:
        """Whether a frame was decided since stage 1 last looked at the track;
        if so, first forget a smart factor the window marginalized."""
        if tr.decided == tr.decided_seen:
            return False
        tr.decided_seen = tr.decided
        if tr.smart is not None and not ctx.live(tr.smart):
            # the fixed-lag window marginalized it (its oldest pose left): what it held is in
            # the marginal now, so its observations must not count again in a new one
            for o in tr.smart_obs:
                o.consumed = True
            tr.smart, tr.smart_size, tr.smart_obs = None, 0, []
        return True

    def _may_promote(self, tr: Track) -> bool:
        # only a track the selection uses now may become a landmark: an unselected feature
        # must cost nothing, and a landmark variable is what the inference time is spent on
        return self.p.stages >= 2 and any(o.used and not o.in_graph for o in tr.obs)

    def _stage1(self, tr: Track, ctx) -> None:
        """A due track (_stage1_due): promoted if it triangulates, else its smart factor renewed."""
        if self._room() and self._may_promote(tr):
            # tried with the others at the start of the update, unless it came back to stage 1 since
            pt = self._tried.pop(tr.uid) if tr.uid in self._tried else self.triangulate(tr, ctx)
            if pt is not None:
                self._promote(tr, pt, ctx)
                return
        usable = [o for o in tr.obs if o.used and not o.consumed and ctx.in_window(o.state)]
        n_used = len(usable)
        if n_used == tr.smart_size:
            return
        if n_used < 2 and not self.cam.stereo:
            return  # one ray says nothing about the poses
        if tr.smart is not None:
            ctx.remove_factor(tr.smart)
        tr.smart = ctx.add_factor(self.smart_factor(tr, usable))
        tr.smart_size, tr.smart_obs = n_used, usable
        self._smart[tr.uid] = tr

    def _room(self) -> bool:
        return self.p.max_landmarks is None or len(self._landmarks) < self.p.max_landmarks

    def _anchor_prior(self, anchor, key: int, body: gtsam.Pose3, pt: np.ndarray):
        rng = float(np.linalg.norm(pt - body.translation()))
        sb = self._prior_bearing_sigma(rng)
        return gtsam.BearingRangeFactor3D(anchor.pose, key, body.bearing(gtsam.Point3(pt)), rng,
                                          gtsam.noiseModel.Diagonal.Sigmas(
                                              np.array([sb, sb, self.p.landmark_prior_sigma_m])))

    def _prior_bearing_sigma(self, rng: float) -> float:
        """Bearing sigma of the anchor prior: about landmark_prior_sigma_m across, at most 1 rad."""
        return min(self.p.landmark_prior_sigma_m / max(rng, 1e-3), 1.0)

    def _promote(self, tr: Track, pt: np.ndarray, ctx) -> None:
        if tr.smart is not None:
            ctx.remove_factor(tr.smart)
            tr.smart = None
        key = ctx.new_key(gauge="point")
        ctx.insert_value(key, gtsam.Point3(pt))
        anchor = next(o for o in tr.obs if o.used is not None and ctx.in_window(o.state)).state
        body, _ = ctx.estimate(anchor)
        tr.landmark = key
        self._landmarks[tr.uid] = tr
        tr.prior = ctx.add_factor(self._anchor_prior(anchor, key, body, pt))
        tr.anchor = anchor
        if self.p.leaving_observations != "marginal":   # what _window_edge looks at
            self._held.setdefault(anchor.index, (anchor, set()))[1].add(tr)
        tr.stage = 2
        self.stage_counts[2] += 1
        # the used observations, plus the first and last decided ones even if the selection
        # skipped them: they carry the parallax that triangulated the point, so the new
        # landmark is determined by its own factors
        fresh = [o for o in tr.obs if o.used is not None and not o.consumed and ctx.in_window(o.state)]
        if self.p.promote_with_parallax_pair and fresh:
            for o in (fresh[0], fresh[-1]):
                o.used = True
        for o in fresh:
            if o.used:
                self._project(tr, o, ctx)

    def _project(self, tr: Track, o, ctx) -> None:
        o.handle = ctx.add_factor(self.projection_factor(o, tr.landmark))
        o.in_graph = True
        tr.graph_t = max(tr.graph_t, o.state.t)
        if self.p.leaving_observations != "marginal":   # what _window_edge looks at
            self._held.setdefault(o.state.index, (o.state, set()))[1].add(tr)

    def _new_used(self, tr: Track):
        return [o for o in tr.obs if o.used and not o.in_graph and not o.consumed]

    def _stage2(self, tr: Track, ctx) -> None:
        new = self._new_used(tr)
        if not new:
            return
        if ctx.value(tr.landmark) is None:   # the landmark left the fixed-lag window
            self._restart(tr)
            if self._stage1_due(tr, ctx):
                self._stage1(tr, ctx)
            return
        n_in = sum(o.in_graph for o in tr.obs)
        if self.p.stages >= 3 and n_in >= self.p.stage3_min_observations and n_in >= tr.next_check:
            tr.next_check = 2 * n_in  # the check is not free: back off while it fails
            if self._stage3_ready(tr, ctx):
                tr.point = np.asarray(ctx.value(tr.landmark), float)
                tr.stage = 3
                self.stage_counts[3] += 1
                self._stage3(tr, ctx)
                return
        for o in new:
            self._project(tr, o, ctx)

    def _restart(self, tr: Track) -> None:
        """A track that outlived its landmark (which left the window with the
        first state that saw it) goes on as a new stage-1 track: what the old
        factors held is in the marginal, so their observations do not count again."""
        for o in tr.obs:
            if o.in_graph:
                o.consumed = True
        tr.stage, tr.landmark, tr.anchor, tr.prior, tr.reanchored = 1, None, None, None, []
        tr.smart, tr.smart_size, tr.smart_obs = None, 0, []
        tr.decided_seen, tr.next_check = 0, 0
        self.restarts += 1

    def _stage3(self, tr: Track, ctx) -> None:
        for o in self._new_used(tr):
            ctx.add_factor(self.fixed_factor(o, tr.point))
            o.in_graph = True


class _CachedEstimates:
    """A FactorContext whose estimate() is looked up once per state."""

    def __init__(self, ctx):
        self._ctx = ctx
        self._cache: dict[int, object] = {}

    def estimate(self, state):
        e = self._cache.get(state.index)
        if e is None:
            e = self._cache[state.index] = self._ctx.estimate(state)
        return e

    def __getattr__(self, name):
        attr = getattr(self._ctx, name)
        if callable(attr):   # a method: later calls skip __getattr__ (thousands an update)
            setattr(self, name, attr)
        return attr
