"""The simulated thermal camera: its temperature field, 8-bit AGC and 16-bit radiometric
frames, the latter checked through the HTTP stream (16-bit PNG parts)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.config import Mount
from plugins.detectors.thermal_hotspot import ThermalHotspotDetector
from simulators.camera import CameraSim, CameraSimOptions
from simulators.camera_thermal import agc8, raw16
from simulators.clock import SimClock
from tests.test_sim_camera import START, scene_sim, stream_parts

# seen from its starboard quarter: the starboard side and the transom with the engine
BOAT = [{"id": "mb", "class": "motor_boat", "position": {"north": 25.0, "east": 0.0},
         "course_deg": 60.0}]
SMALL = {"width": 320, "height": 256, "fx": 400.0, "fy": 400.0}


def thermal(mode: str = "thermal16", targets: list[dict[str, object]] = BOAT,
            **opts: object) -> CameraSim:
    return scene_sim(targets, mode=mode, **{**SMALL, **opts})


def test_thermal_defaults_to_a_640x512_core() -> None:
    o = CameraSimOptions(mode="thermal8")
    assert (o.width, o.height, o.fx, o.fy) == (640, 512, 800.0, 800.0)
    assert CameraSimOptions(mode="thermal8", width=320).width == 320
    assert CameraSimOptions().width == 640
    assert CameraSimOptions().height == 480
    with pytest.raises(ValueError, match="thermal8_high_k"):
        CameraSimOptions(thermal8_low_k=300.0, thermal8_high_k=290.0)


def test_temperature_field_water_sky_hull_engine() -> None:
    view = thermal().render(START)[0]
    k = view.kelvin
    assert k is not None
    assert k.dtype == np.float32
    assert k.shape == view.mask.shape == (256, 320)
    water = k[(view.mask == -1) & np.isfinite(view.depth)]
    sky = k[np.isinf(view.depth)]
    hull = k[view.mask == 0]
    assert 278.0 < np.median(water) < 290.0
    assert 0.05 < water.std() < 3.0  # waves and the mirrored sky, but no more
    assert np.median(sky) < np.median(water) - 5.0
    assert 245.0 < sky.min() < sky.max() < 275.0
    assert k[0].mean() < k[np.isinf(view.depth).sum(axis=0).min() - 1].mean()  # colder up high
    assert np.median(hull) > np.median(water) + 2.0
    assert abs(np.median(hull) - 288.15) < 8.0  # a few kelvin above the air
    # the engine at the stern is the hottest thing in the picture
    assert k.max() > 320.0
    v, u = np.unravel_index(np.argmax(k), k.shape)
    assert view.mask[v, u] == 0
    cols = np.nonzero(view.mask == 0)[1]
    assert u < cols.mean()  # heading east-north-east: its stern is on our left
    assert not np.any(k[view.mask == 0][np.nonzero(view.mask == 0)[1] > cols.mean()] > 310)


def test_options_set_the_temperatures() -> None:
    warm = thermal(ambient_k=300.0, water_k=295.0).render(START)[0]
    cold = thermal().render(START)[0]
    assert warm.kelvin is not None
    assert cold.kelvin is not None
    sea = (cold.mask == -1) & np.isfinite(cold.depth)
    assert np.median(warm.kelvin[sea]) - np.median(cold.kelvin[sea]) == pytest.approx(
        8.85, abs=1.5)
    hull = cold.mask == 0
    assert np.median(warm.kelvin[hull]) - np.median(cold.kelvin[hull]) == pytest.approx(
        11.85, abs=2.0)


def test_thermal8_hot_spot_above_128_and_the_detector_finds_it() -> None:
    view = thermal("thermal8").render(START)[0]
    img, k = view.image, view.kelvin
    assert img.dtype == np.uint8
    assert img.ndim == 2
    assert k is not None
    assert np.array_equal(img, agc8(k, thermal("thermal8")._thermal))
    water = (view.mask == -1) & np.isfinite(view.depth)
    assert img[water].max() < 100
    assert np.median(img[view.mask == 0]) < 100
    assert img.max() > 200
    hot = img > 128
    assert hot.any()
    assert np.all(view.mask[hot] == 0)  # only the engine is over the threshold
    boxes = ThermalHotspotDetector().detect(img)
    assert len(boxes) == 1
    v, u = np.unravel_index(np.argmax(img), img.shape)
    b = boxes[0]
    assert b.x0 <= u <= b.x1
    assert b.y0 <= v <= b.y1
    # radiometric frames reach the same answer on temperature
    raw = thermal("thermal16").render(START)[0].image
    assert len(ThermalHotspotDetector().detect(raw)) == 1


def test_darkness_does_not_change_the_thermal_picture() -> None:
    day = thermal("thermal8").render(START)[0]
    night = thermal("thermal8", light="night").render(START)[0]
    assert np.array_equal(day.image, night.image)


def test_distorted_thermal_keeps_temperature_and_mask_together() -> None:
    view = thermal(k1=-0.2, k2=0.05).render(START)[0]
    assert view.kelvin is not None
    hull = view.kelvin[view.mask == 0]
    assert hull.min() > 280.0  # nearest-neighbour mask against a bilinear field: no sky
    assert np.array_equal(view.image, raw16(view.kelvin))


def test_radiometric_counts_survive_the_png_stream() -> None:
    clock = SimClock(START + 7_000_000, speed=1.0)
    sim = scene_sim(BOAT, mode="thermal16", clock=clock, fps=20.0, width=160, height=128,
                    fx=200.0, fy=200.0, mount=Mount(z=-2.5))
    parts = stream_parts(sim, 2)
    for headers, body, _ in parts:
        assert headers["content-type"] == "image/png"
        raw = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16
        assert raw.shape == (128, 160)
        truth = sim.render(int(headers["x-timestamp"]))[0]  # deterministic: same instant
        assert truth.kelvin is not None
        assert np.array_equal(raw, np.rint(truth.kelvin.astype(np.float64) * 100))
        assert raw.max() / 100.0 > 320.0  # the engine, in 0.01 K counts


def test_thermal8_streams_as_grey_jpeg() -> None:
    clock = SimClock(START, speed=1.0)
    sim = scene_sim(BOAT, mode="thermal8", clock=clock, fps=20.0, width=160, height=128,
                    fx=200.0, fy=200.0, jpeg_quality=95)
    (headers, body, _), = stream_parts(sim, 1)
    assert headers["content-type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (128, 160)  # one channel
    truth = sim.render(int(headers["x-timestamp"]))[0].image
    assert np.abs(img.astype(int) - truth.astype(int)).mean() < 2.0
