"""Own-ship navigation state at any instant, from the recent fixes, velocities and attitudes.

The GNSS fixes locate the antenna; :class:`NavState` describes the body origin, so the
antenna's lever arm, rotated by the attitude at that instant, is taken off. Positions are
interpolated linearly in a local NED frame (which is also right across the antimeridian),
headings and courses on the circle, and a short extrapolation with SOG/COG covers the time
between the last fix and "now". The receiver's fix nearest in time rides along unchanged,
so outputs relay its quality, satellites and HDOP. Pushes may come from the event loop
while a worker thread asks for states, so both take a lock.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import numpy.typing as npt

from edge import geo
from edge.messages import Attitude, GnssFix, NavState, Velocity

NS = 1_000_000_000
TWO_PI = 2.0 * math.pi


class _Series:
    """Time-ordered samples (int64 ns, float64 columns, source message), bounded in time."""

    def __init__(self, ncols: int, horizon_ns: int, capacity: int = 256,
                 max_capacity: int = 1 << 16) -> None:
        self.t = np.empty(capacity, dtype=np.int64)
        self.v = np.empty((capacity, ncols), dtype=np.float64)
        self.msg = np.empty(capacity, dtype=object)
        self.n = 0
        self.horizon_ns = horizon_ns
        self.max_capacity = max_capacity

    def push(self, t_ns: int, values: tuple[float, ...], msg: object = None) -> None:
        n = self.n
        if n and t_ns <= self.t[n - 1]:
            i = int(np.searchsorted(self.t[:n], t_ns))
            if i < n and self.t[i] == t_ns:  # duplicate time: the newer message wins
                self.v[i] = values
                self.msg[i] = msg
                return
            if self.t[n - 1] - t_ns > self.horizon_ns:  # older than anything we keep
                return
        else:
            i = n
        if n == len(self.t):
            self._make_room(t_ns)
            n = self.n
            i = int(np.searchsorted(self.t[:n], t_ns))
        if i < n:  # out of order: shift the newer samples up by one
            self.t[i + 1:n + 1] = self.t[i:n]
            self.v[i + 1:n + 1] = self.v[i:n]
            self.msg[i + 1:n + 1] = self.msg[i:n]
        self.t[i] = t_ns
        self.v[i] = values
        self.msg[i] = msg
        self.n = n + 1

    def _make_room(self, t_new: int) -> None:
        newest = max(int(self.t[self.n - 1]), t_new)
        keep_from = int(np.searchsorted(self.t[:self.n], newest - self.horizon_ns))
        if keep_from == 0 and len(self.t) < self.max_capacity:
            cap = 2 * len(self.t)
            t = np.empty(cap, dtype=np.int64)
            v = np.empty((cap, self.v.shape[1]), dtype=np.float64)
            msg = np.empty(cap, dtype=object)
            t[:self.n], v[:self.n] = self.t[:self.n], self.v[:self.n]
            msg[:self.n] = self.msg[:self.n]
            self.t, self.v, self.msg = t, v, msg
            return
        keep_from = max(keep_from, 1)
        m = self.n - keep_from
        self.t[:m] = self.t[keep_from:self.n]
        self.v[:m] = self.v[keep_from:self.n]
        self.msg[:m] = self.msg[keep_from:self.n]
        self.msg[m:self.n] = None
        self.n = m

    def bracket(self, t_ns: int) -> tuple[int, int, float]:
        """Indices (i, j) around ``t_ns`` and the weight of j; clamped at both ends."""
        n = self.n
        j = int(np.searchsorted(self.t[:n], t_ns))
        if j <= 0:
            return 0, 0, 0.0
        if j >= n:
            return n - 1, n - 1, 0.0
        i = j - 1
        t0, t1 = int(self.t[i]), int(self.t[j])
        return i, j, (t_ns - t0) / (t1 - t0)


def _lerp_angle(a: float, b: float, w: float) -> float:
    """Interpolate two angles along the shorter arc; NaNs give way to the other value."""
    if math.isnan(a):
        return b
    if math.isnan(b) or w == 0.0:
        return a
    d = (b - a + math.pi) % TWO_PI - math.pi
    return (a + w * d) % TWO_PI


def _lerp(a: float, b: float, w: float) -> float:
    if math.isnan(a):
        return b
    if math.isnan(b) or w == 0.0:
        return a
    return a + w * (b - a)


class NavHistory:
    """Recent own-ship measurements, queried for the body origin's state at any time."""

    def __init__(self, antenna_body: npt.ArrayLike = (0.0, 0.0, 0.0), horizon_s: float = 30.0,
                 max_extrapolation_s: float = 1.0) -> None:
        self.antenna_body = np.asarray(antenna_body, dtype=np.float64).reshape(3)
        self.horizon_ns = int(horizon_s * NS)
        self.max_extrapolation_ns = int(max_extrapolation_s * NS)
        self._fix = _Series(3, self.horizon_ns)  # lat, lon, alt of the antenna
        self._vel = _Series(2, self.horizon_ns)  # sog, cog (NaN when the source gave none)
        self._att = _Series(3, self.horizon_ns)  # heading, roll, pitch (NaN when absent)
        self._lock = threading.Lock()

    def push(self, msg: GnssFix | Velocity | Attitude) -> bool:
        """Add one measurement; False when it was not one or held non-finite values."""
        with self._lock:
            if isinstance(msg, GnssFix):
                vals: tuple[float, ...] = (msg.lat_deg, msg.lon_deg, msg.alt_m)
                if not all(math.isfinite(v) for v in vals) or abs(msg.lat_deg) > 90:
                    return False
                self._fix.push(msg.t_ns, vals, msg)
            elif isinstance(msg, Velocity):
                if not math.isfinite(msg.sog_mps):
                    return False
                self._vel.push(msg.t_ns, (msg.sog_mps, msg.cog_rad % TWO_PI))
            elif isinstance(msg, Attitude):
                if not math.isfinite(msg.heading_rad):
                    return False
                roll = math.nan if msg.roll_rad is None else msg.roll_rad
                pitch = math.nan if msg.pitch_rad is None else msg.pitch_rad
                self._att.push(msg.t_ns, (msg.heading_rad % TWO_PI, roll, pitch))
            else:
                return False
            return True

    def latest(self) -> NavState | None:
        """The state at the time of the newest fix."""
        with self._lock:
            if self._fix.n == 0:
                return None
            t = int(self._fix.t[self._fix.n - 1])
        return self.at(t)

    def at(self, t_ns: int) -> NavState | None:
        """The body origin's state at ``t_ns``; None before any fix.

        ``valid`` is False when no fix lies within ``max_extrapolation_s`` of ``t_ns``: past
        the newest fix (the position is then extrapolated only that far), or in an outage.
        """
        with self._lock:
            if self._fix.n == 0:
                return None
            sog, cog = self._velocity_at(t_ns)
            heading, roll, pitch = self._attitude_at(t_ns, cog)
            ned, origin, valid = self._antenna_at(t_ns, sog, cog)
            fix = self._nearest_fix(t_ns)
        lever = geo.body_to_ned(self.antenna_body, heading, roll, pitch)[0]
        lat, lon, alt = geo.ned_to_geodetic(ned - lever, *origin)
        return NavState(t_ns=t_ns, lat_deg=float(lat[0]), lon_deg=float(lon[0]), alt_m=float(alt[0]),
                        heading_rad=heading, roll_rad=roll, pitch_rad=pitch, sog_mps=sog,
                        cog_rad=cog, valid=valid, fix=fix)

    def _nearest_fix(self, t_ns: int) -> GnssFix | None:
        """The receiver's fix nearest ``t_ns`` (the later one on a tie), as it came in."""
        f = self._fix
        i, j, w = f.bracket(t_ns)
        fix = f.msg[j if w >= 0.5 else i]
        return fix if isinstance(fix, GnssFix) else None

    def _antenna_at(self, t_ns: int, sog: float,
                    cog: float) -> tuple[np.ndarray, tuple[float, float, float], bool]:
        """Antenna position as NED about a nearby fix (the origin), and its validity."""
        f = self._fix
        i, j, w = f.bracket(t_ns)
        origin = tuple(float(x) for x in f.v[i])
        if i != j:  # between two fixes: valid while one of them is near enough (no outage)
            p1 = geo.geodetic_to_ned(*f.v[j], *origin)[0]
            near = min(t_ns - int(f.t[i]), int(f.t[j]) - t_ns) <= self.max_extrapolation_ns
            return w * p1, origin, near  # type: ignore[return-value]
        dt = t_ns - int(f.t[i])  # beyond the newest (dt > 0) or before the oldest (dt < 0)
        valid = abs(dt) <= self.max_extrapolation_ns
        dt = max(-self.max_extrapolation_ns, min(self.max_extrapolation_ns, dt))
        step = sog * dt / NS
        ned = np.array([step * math.cos(cog), step * math.sin(cog), 0.0])
        return ned, origin, valid  # type: ignore[return-value]

    def _velocity_at(self, t_ns: int) -> tuple[float, float]:
        v = self._vel
        if v.n:
            i, j, w = v.bracket(t_ns)
            sog = _lerp(v.v[i, 0], v.v[j, 0], w)
            cog = _lerp_angle(v.v[i, 1], v.v[j, 1], w)
            return float(sog), 0.0 if math.isnan(cog) else float(cog)
        f = self._fix  # no velocity source: difference the two fixes nearest t_ns
        if f.n < 2:
            return 0.0, 0.0
        i, j, _ = f.bracket(t_ns)
        if i == j:
            i, j = (0, 1) if i == 0 else (i - 1, i)
        dt = (int(f.t[j]) - int(f.t[i])) / NS
        d = geo.geodetic_to_ned(*f.v[j], *f.v[i])[0]
        return math.hypot(d[0], d[1]) / dt, math.atan2(d[1], d[0]) % TWO_PI

    def _attitude_at(self, t_ns: int, cog: float) -> tuple[float, float, float]:
        """Heading, roll, pitch; without an attitude source the heading is the COG."""
        a = self._att
        if a.n == 0:
            return cog, 0.0, 0.0
        i, j, w = a.bracket(t_ns)
        heading = _lerp_angle(a.v[i, 0], a.v[j, 0], w)
        roll = _lerp(a.v[i, 1], a.v[j, 1], w)
        pitch = _lerp(a.v[i, 2], a.v[j, 2], w)
        return (float(heading), 0.0 if math.isnan(roll) else float(roll),
                0.0 if math.isnan(pitch) else float(pitch))
