"""Navigation and deck lights for the dark: where each class carries them (COLREGs sectors)
and how they show in the image, as small saturated blobs with a halo.

Power-driven vessels (motor boats, ships) show a white masthead light (225 deg ahead), red
port and green starboard sidelights (112.5 deg each, ahead to 22.5 deg abaft the beam) and a
white sternlight (135 deg aft); sailing boats the side and stern lights only; buoys an
all-round light coloured by their id (``red``/``port``, ``green``/``starboard``, else white).
Sidelights stand on the deck edge just above it, so that they show over the bow from
ahead. Deck lights (optional) are warm-white floods on superstructures and lamp posts on quays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from simulators.camera_lens import Intrinsics, project
from simulators.world import World

WHITE = (0.92, 1.0, 1.0)  # BGR, 0..1
RED = (0.16, 0.16, 1.0)
GREEN = (0.62, 1.0, 0.18)
YELLOW = (0.2, 0.9, 1.0)
WARM = (0.55, 0.8, 1.0)
ALL_ROUND = (0.0, 360.0)  # (start, width), degrees clockwise from the bow
MASTHEAD = (-112.5, 225.0)
STARBOARD = (-2.0, 114.5)  # sidelights spill 2 deg across the bow (COLREGs Annex I: 1-3)
PORT = (-112.5, 114.5)
STERN = (112.5, 135.0)


@dataclass(frozen=True)
class Light:
    x: float  # target frame: forward, starboard, down from the waterline centre (m)
    y: float
    z: float
    colour: tuple[float, float, float]
    sector: tuple[float, float] = ALL_ROUND
    size_m: float = 0.15


def lights_of(cls: str, tid: str, length: float, width: float, height: float,
              deck: bool = False) -> list[Light]:
    L, W, H = length, width, height
    out: list[Light] = []
    if cls == "motor_boat":
        f = 0.4 * H
        out = [Light(-0.05 * L, 0.0, -H - 0.3, WHITE, MASTHEAD),
               Light(0.3 * L, W / 2 - 0.1, -f - 0.25, GREEN, STARBOARD),
               Light(0.3 * L, -W / 2 + 0.1, -f - 0.25, RED, PORT),
               Light(-L / 2 - 0.03, 0.0, -f + 0.15, WHITE, STERN)]
        if deck:
            out.append(Light(0.1 * L + 0.03, 0.0, -0.8 * H, WARM, (-90.0, 180.0), 0.25))
    elif cls == "sailing_boat":
        f = min(1.2, 0.3 * H)
        out = [Light(0.3 * L, W / 2 - 0.1, -f - 0.25, GREEN, STARBOARD),
               Light(0.3 * L, -W / 2 + 0.1, -f - 0.25, RED, PORT),
               Light(-L / 2 - 0.03, 0.0, -f + 0.15, WHITE, STERN)]
    elif cls == "ship":
        f = 0.35 * H
        out = [Light(0.3 * L, 0.0, -0.8 * H, WHITE, MASTHEAD, 0.3),
               Light(-0.3 * L, 0.0, -H - 2.0, WHITE, MASTHEAD, 0.3),
               Light(-0.2 * L + 0.5, 0.45 * W + 0.05, -0.9 * H, GREEN, STARBOARD, 0.3),
               Light(-0.2 * L + 0.5, -0.45 * W - 0.05, -0.9 * H, RED, PORT, 0.3),
               Light(-L / 2 - 0.05, 0.0, -f + 0.5, WHITE, STERN, 0.3)]
        if deck:
            out += [Light(-0.2 * L + 0.05, y * W, -0.6 * H, WARM, (-90.0, 180.0), 0.4)
                    for y in (-0.3, 0.0, 0.3)]
    elif cls == "buoy":
        name = tid.lower()
        colour = (RED if "red" in name or "port" in name else
                  GREEN if "green" in name or "starboard" in name else
                  YELLOW if "yellow" in name else WHITE)
        out = [Light(0.0, 0.0, -H - 0.1, colour, ALL_ROUND, 0.12)]
    elif cls == "quay" and deck:
        n = max(1, int(L // 15))
        out = [Light((i + 0.5) * L / n - L / 2, 0.0, -H - 4.0, WARM, ALL_ROUND, 0.3)
               for i in range(n)]
    return out


def visible_lights(world: World, t_ns: int, centre: np.ndarray, rot: np.ndarray,
                   k: Intrinsics, depth: np.ndarray, deck: bool = False
                   ) -> list[tuple[float, float, float, tuple[float, float, float]]]:
    """(u, v, radius px, colour) of every light in its sector, in the image and not hidden
    behind a solid (checked against the z-buffer ``depth``, H x W)."""
    pos = world.target_ned(t_ns)
    course = world.target_course_deg(t_ns)
    pts, cols, sizes = [], [], []
    for i, tgt in enumerate(world.targets):
        c_deg = float(course[i])
        c = math.radians(c_deg)
        cc, sc = math.cos(c), math.sin(c)
        rel = (math.degrees(math.atan2(centre[1] - pos[i, 1], centre[0] - pos[i, 0]))
               - c_deg)
        for lt in lights_of(tgt.cls, tgt.id, *tgt.dims(), deck=deck):
            if (rel - lt.sector[0]) % 360.0 > lt.sector[1]:
                continue
            pts.append((pos[i, 0] + cc * lt.x - sc * lt.y, pos[i, 1] + sc * lt.x + cc * lt.y,
                        lt.z))
            cols.append(lt.colour)
            sizes.append(lt.size_m)
    if not pts:
        return []
    uv, z = project(np.array(pts), centre, rot, k)
    out = []
    h, w = depth.shape
    for (u, v), zi, col, size in zip(uv, z, cols, sizes, strict=True):
        if not (zi > 0.5 and -0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
            continue
        if depth[int(round(v)), int(round(u))] < zi - 0.3 - 0.02 * zi:
            continue  # behind a solid
        out.append((float(u), float(v), max(1.0, size * k.fx / zi), col))
    return out


def draw_lights(img: np.ndarray, lights: list[tuple[float, float, float,
                                                    tuple[float, float, float]]],
                level: float, halo_px: float = 2.5) -> None:
    """Add the lights to a float BGR image (0..255 scale) in place: an antialiased disc and
    a Gaussian halo of the same energy as the disc blurred by ``halo_px``, each in a small
    window of its own."""
    h, w = img.shape[:2]
    for u, v, r, col in lights:
        hs = int(math.ceil(r + 3.0 * halo_px))
        x0, x1 = max(int(u) - hs, 0), min(int(u) + hs + 2, w)
        y0, y1 = max(int(v) - hs, 0), min(int(v) + hs + 2, h)
        if x0 >= x1 or y0 >= y1:
            continue
        dx = np.arange(x0, x1, dtype=np.float32) - np.float32(u)
        dy = np.arange(y0, y1, dtype=np.float32) - np.float32(v)
        d2 = dx[None, :] ** 2 + dy[:, None] ** 2
        core = np.clip(r + 0.5 - np.sqrt(d2), 0.0, 1.0)
        halo = (r * r / (2.0 * halo_px ** 2)) * np.exp(d2 / np.float32(-2.0 * halo_px ** 2))
        img[y0:y1, x0:x1] += ((255.0 * level) * (core + 1.5 * halo))[..., None] * np.array(
            col, np.float32)
