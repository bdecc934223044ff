"""Live views of a run: Foxglove (a WebSocket server that Foxglove's app
connects to, and/or an MCAP file it opens later) and Rerun (a .rrd recording).
Both are optional extras (`pip install 'allsource[foxglove]'`,
`'allsource[rerun]'`); a sink is fed each solution as the estimator makes it.

Topics (Foxglove) / entities (Rerun), in the rig's ENU frame `enu`:
- /allsource/pose: the newest solved pose (PoseInFrame);
- /allsource/path: the online solutions of the last PATH_POSES updates (PosesInFrame; a whole
  history in every message would grow a long run's file quadratically);
- /allsource/fix: the solution as latitude/longitude/height with its ENU
  position covariance (LocationFix; when the rig has an origin);
- /allsource/update: the update's CPU and wall time, CustomFactor callbacks (JSON).
Log times are the solutions' times (s on the rig's clock, as nanoseconds).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


PATH_POSES = 600


class SinkError(RuntimeError):
    """A viewer that cannot be used (its extra is not installed, a port is taken)."""


class FoxgloveSink:
    def __init__(self, rig, mcap: str | Path | None = None, port: int | None = None):
        try:
            import foxglove
            from foxglove import messages as fm
        except ImportError:
            raise SinkError("Foxglove output needs foxglove-sdk: pip install 'allsource[foxglove]'") from None
        self._fg, self._m = foxglove, fm
        self.origin = rig.origin
        self._writer = self._server = None
        if mcap is not None:
            self._writer = foxglove.open_mcap(str(mcap), allow_overwrite=True)
        if port is not None:
            try:
                self._server = foxglove.start_server(name="allsource", port=port)
            except Exception as e:  # noqa: BLE001 - the SDK's own error type: named in ours
                raise SinkError(f"cannot serve Foxglove on port {port}: {e}") from e
        self._path: list = []

    @property
    def port(self) -> int | None:
        return None if self._server is None else self._server.port

    def _pose(self, pose):
        m = self._m
        q = Rotation.from_matrix(pose.rotation().matrix()).as_quat()
        p = pose.translation()
        return m.Pose(position=m.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                      orientation=m.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))

    def solution(self, s) -> None:
        fg, m = self._fg, self._m
        ns = int(round(s.t * 1e9))
        stamp = m.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)
        pose = self._pose(s.pose)
        self._path = (self._path + [pose])[-PATH_POSES:]
        fg.log("/allsource/pose", m.PoseInFrame(timestamp=stamp, frame_id="enu", pose=pose), log_time=ns)
        fg.log("/allsource/path", m.PosesInFrame(timestamp=stamp, frame_id="enu", poses=list(self._path)),
               log_time=ns)
        if self.origin is not None:
            import pymap3d
            o = self.origin
            lat, lon, h = pymap3d.enu2geodetic(*s.pose.translation(), o.lat_deg, o.lon_deg, o.alt_m)
            fg.log("/allsource/fix", m.LocationFix(
                timestamp=stamp, frame_id="enu", latitude=float(lat), longitude=float(lon), altitude=float(h),
                position_covariance=[float(x) for x in np.asarray(s.position_cov).reshape(-1)],
                position_covariance_type=m.LocationFixPositionCovarianceType.Known), log_time=ns)
        fg.log("/allsource/update", {"t": s.t, "t_update": s.t_update, "cpu_ms": 1e3 * s.cpu_s,
                                     "wall_ms": 1e3 * s.wall_s, "callbacks": s.callbacks}, log_time=ns)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._server is not None:
            self._server.stop()
            self._server = None


class RerunSink:
    def __init__(self, rig, rrd: str | Path):
        try:
            import rerun as rr
        except ImportError:
            raise SinkError("Rerun output needs rerun-sdk: pip install 'allsource[rerun]'") from None
        self._rr = rr
        rr.init("allsource", spawn=False)
        rr.save(str(rrd))
        self._path: list = []

    def solution(self, s) -> None:
        rr = self._rr
        rr.set_time("t", duration=float(s.t))
        p = s.pose.translation()
        self._path = (self._path + [[float(x) for x in p]])[-PATH_POSES:]
        q = Rotation.from_matrix(s.pose.rotation().matrix()).as_quat()
        rr.log("enu/pose", rr.Transform3D(translation=p, quaternion=rr.Quaternion(xyzw=q)))
        rr.log("enu/path", rr.LineStrips3D([self._path]))
        sig = np.sqrt(np.maximum(np.diag(np.asarray(s.position_cov)), 0.0))
        rr.log("enu/sigma3", rr.Ellipsoids3D(centers=[p], half_sizes=[3 * sig]))
        rr.log("update/cpu_ms", rr.Scalars(1e3 * s.cpu_s))

    def close(self) -> None:
        self._rr.disconnect()


def make_sinks(rig, mcap=None, foxglove_port=None, rerun=None) -> list:
    sinks = []
    if mcap is not None or foxglove_port is not None:
        sinks.append(FoxgloveSink(rig, mcap, foxglove_port))
    if rerun is not None:
        sinks.append(RerunSink(rig, rerun))
    return sinks


__all__ = ["FoxgloveSink", "RerunSink", "SinkError", "make_sinks"]
