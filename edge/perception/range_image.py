"""The range image of one spinning-LiDAR frame: rows are beams, columns azimuth bins.

A spinning LiDAR fires its beams column by column, so its points already sit on a grid
where neighbours are adjacent pixels: a filter or a clustering step that looks only at
adjacent pixels is O(N), with no tree and no sort (``edge.perception.clustering``'s
``range_image`` method works on it). The image is built from the frame's sensor-frame
points, whatever the driver:

- **row** = the point's ``channel``, with the channels ordered by their mean elevation
  (top first), so a sensor whose laser numbering interleaves still gets vertical
  neighbours that are neighbours in space;
- **column** = the azimuth bin of ``atan2(y, x)`` in the sensor frame (FRD: clockwise from
  the sensor's forward), from -180 deg. Binning the measured direction, not the firing
  order, gives the *destaggered* image: an Ouster's beams fire a few degrees apart in
  azimuth at one time, but land in the columns of the directions they looked.
- the column count is passed in or found from the data (:func:`estimate_columns`: the
  azimuth steps between successive returns of one beam are whole multiples of the firing
  step; the smallest plausible count that explains them).

One point per pixel: where two points fall in one pixel (dual returns, a beam whose
direction jitters across a bin edge), the image holds the first return, and of two first
returns the earlier point. The others are the image's *extras*; the clustering gives each
the label of its pixel's point when their ranges agree within the join distance, and drops
it (noise) otherwise. On the recorded OS-2-128 frame no two points share a pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from edge.messages import F32, F64, I64, U8, U16

# Column counts of the spinning LiDARs this appliance reads (Ouster 512/1024/2048; Hesai
# XT32 1000/2000/4000 at 20/10/5 Hz); others round to the nearest integer.
PLAUSIBLE_COLUMNS = (512, 1000, 1024, 2000, 2048, 4000, 4096)
MAX_ROWS = 512  # more "channels" than this is not a spinning LiDAR's beams
MAX_COLUMNS = 8192
_TWO_PI = 2.0 * np.pi
_STEP_DIFFS = 4096  # azimuth steps enough to tell the column count


@dataclass(frozen=True)
class RangeImage:
    """Where every point of one frame sits in its range image.

    ``pixel`` is ``row * cols + col`` per point (int64), ``row_of_channel`` the row of every
    channel number. ``xyz`` (sensor frame) and ``range`` are what the clustering's angle
    criterion measures with: the depth discontinuities are seen from the sensor's origin.
    """

    rows: int
    cols: int
    pixel: I64  # (N,) row * cols + col
    xyz: F32  # (N, 3) sensor frame
    range: F32  # (N,) metres from the sensor origin
    return_id: U8  # (N,) 0 first return, 1 second
    row_of_channel: I64  # (channels,) the row of each channel
    row_elevation: F64  # (rows,) mean elevation of each row's beam, radians, descending
    buffer: npt.NDArray[np.int64] | None = None  # (rows, cols) reused by index()

    def __len__(self) -> int:
        return int(self.pixel.shape[0])

    @property
    def row(self) -> I64:
        out: I64 = self.pixel // self.cols
        return out

    @property
    def col(self) -> I64:
        out: I64 = self.pixel % self.cols
        return out

    def index(self, mask: npt.NDArray[np.bool_] | None = None,
              out: npt.NDArray[np.int64] | None = None) -> I64:
        """The (rows, cols) image of point indices, -1 where empty; with ``mask``, only the
        points it keeps are placed (a removed point leaves its pixel empty, or to another
        kept point of that pixel). ``out`` (else the imager's ``buffer``, else a new array):
        where it is written; a reused buffer is overwritten by the next call."""
        img = out if out is not None else self.buffer
        if img is None:
            img = np.empty((self.rows, self.cols), np.int64)
        flat = img.reshape(-1)
        flat.fill(-1)
        n = len(self)
        pts = np.arange(n, dtype=np.int64) if mask is None else np.flatnonzero(mask)
        # A repeated index takes the last value written: second returns first, then first
        # returns in reverse point order, so the earliest first return wins its pixel.
        second = self.return_id[pts] != 0
        if second.any():
            later = pts[second]
            flat[self.pixel[later[::-1]]] = later[::-1]
            pts = pts[~second]
        flat[self.pixel[pts[::-1]]] = pts[::-1]
        return img

    def extras(self, index: I64, mask: npt.NDArray[np.bool_] | None = None) -> I64:
        """The (kept) points that ``index`` does not hold: they share a pixel with another."""
        n = len(self)
        pts = np.arange(n, dtype=np.int64) if mask is None else np.flatnonzero(mask)
        out: I64 = pts[index.reshape(-1)[self.pixel[pts]] != pts]
        return out


def estimate_columns(azimuth: npt.NDArray[np.floating], channel: U16,
                     plausible: tuple[int, ...] = PLAUSIBLE_COLUMNS) -> int | None:
    """The column count of a frame from the azimuth steps between successive returns of
    the same beam (points in firing order).

    Every step is a whole number of firing steps (missing returns skip columns), so the
    count is the smallest plausible one (then the count of the smallest steps) whose step
    explains them to within 1 % of a step on average: 1000 and 1024 differ by 2.4 % per
    step. None when there are too few steps to tell (under 32) or nothing fits. Only the
    busiest beams are looked at (enough for about 4096 steps): O(N).
    """
    n_ch = int(channel.max()) + 1 if channel.size else 0
    if n_ch == 0:
        return None
    counts = np.bincount(channel, minlength=n_ch)
    busiest = np.argsort(counts)[::-1]
    take = busiest[: max(1, int(np.searchsorted(np.cumsum(counts[busiest]), _STEP_DIFFS)) + 1)]
    pick = np.zeros(n_ch, bool)
    pick[take] = True
    sel = np.flatnonzero(pick[channel])
    sel = sel[np.argsort(channel[sel], kind="stable")]  # by beam, firing order kept
    same = channel[sel][1:] == channel[sel][:-1]
    steps = np.mod(np.diff(azimuth[sel].astype(np.float64))[same], _TWO_PI)
    steps = steps[(steps > 1e-6) & (steps < np.pi)]
    if steps.size < 32:
        return None
    smallest = int(np.rint(_TWO_PI / np.percentile(steps, 5)))
    for cols in (*sorted(plausible), smallest):
        k = steps * (cols / _TWO_PI)
        if 0 < cols <= MAX_COLUMNS and float(np.mean(np.abs(k - np.rint(k)))) <= 0.01:
            return int(cols)
    return None


class RangeImager:
    """Builds :class:`RangeImage` s and keeps what frames of one sensor share: the column
    count once found (``columns`` fixes it), the index buffer of the last shape (every image
    it builds writes its :meth:`RangeImage.index` there)."""

    def __init__(self, columns: int | None = None) -> None:
        self.columns = columns
        self._found: int | None = None
        self._buffer: npt.NDArray[np.int64] | None = None

    def build(self, xyz: F32, channel: U16, return_id: U8 | None = None
              ) -> RangeImage | None:
        """The frame's range image, or None when it does not look like one spinning
        LiDAR's frame (no points, too many channels, no column count fits)."""
        n = xyz.shape[0]
        if n == 0 or channel.shape != (n,):
            return None
        n_ch = int(channel.max()) + 1
        if n_ch > MAX_ROWS:
            return None
        x, y, z = (xyz[:, i].astype(np.float32) for i in range(3))
        azimuth = np.arctan2(y, x)
        cols = self.columns or self._found or estimate_columns(azimuth, channel)
        if cols is None or not 0 < cols <= MAX_COLUMNS:
            return None
        if self.columns is None:
            self._found = cols
        rng = np.sqrt(x * x + y * y + z * z)
        elevation = np.arcsin(np.clip(-z / np.maximum(rng, np.float32(1e-6)), -1.0, 1.0))
        row_of_channel, row_elevation = channel_rows(elevation, channel, n_ch)
        col = np.floor((azimuth + np.float32(np.pi)) * np.float32(cols / _TWO_PI))
        col = col.astype(np.int64)
        col[col >= cols] -= cols  # +180 deg exactly is the first column again
        pixel = row_of_channel[channel.astype(np.intp)] * np.int64(cols) + col
        rid = np.zeros(n, np.uint8) if return_id is None else np.asarray(return_id, np.uint8)
        shape = (n_ch, int(cols))
        if self._buffer is None or self._buffer.shape != shape:
            self._buffer = np.empty(shape, np.int64)
        return RangeImage(n_ch, int(cols), pixel, xyz, rng, rid, row_of_channel,
                          row_elevation, self._buffer)


def channel_rows(elevation: npt.NDArray[np.floating], channel: U16, n_ch: int
                 ) -> tuple[I64, F64]:
    """Row of every channel (channels by descending mean elevation) and every row's
    elevation. A channel with no return this frame is placed by the elevations of the
    channels numbered either side of it, so a sparse frame (a sea: most beams see
    nothing) keeps the rows of a dense one."""
    ch = channel.astype(np.intp)
    hits = np.bincount(ch, minlength=n_ch)
    mean = np.bincount(ch, weights=elevation, minlength=n_ch) / np.maximum(hits, 1)
    seen = hits > 0
    if not seen.all():
        mean[~seen] = np.interp(np.flatnonzero(~seen), np.flatnonzero(seen), mean[seen])
    order = np.argsort(-mean, kind="stable")
    rows = np.empty(n_ch, np.int64)
    rows[order] = np.arange(n_ch)
    return rows, mean[order]
