"""The simulated camera's z-buffer write (one helper behind the full view and the
area-sampled rays): the nearest face wins whatever the drawing order, and rays that miss a
face's plane ahead (edge-on, turned away, behind the camera's near limit) keep what they had."""

from __future__ import annotations

import numpy as np

from simulators.camera_render import _z_write

# Six rays from the camera at the origin, scaled to unit x ("z-depth" along north here).
RAYS = np.array([[1.0, 1.0, 1.0, 1.0, 0.0, -1.0],
                 [-0.2, 0.0, 0.1, 0.2, 1.0, 0.0],
                 [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], np.float32)
FACING_NORTH = np.array([-1.0, 0.0, 0.0], np.float32)  # a plane x = d seen from the origin


def _buffers(n: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    depth = np.full(n, np.inf, np.float32)
    depth[0] = 15.0  # the sea, nearer there than the far face
    return depth, np.full(n, -1, np.int16), np.full(n, -1, np.int16), []


def _draw(order: list[tuple[float, int, list[int]]]) -> tuple[np.ndarray, ...]:
    depth, mask, face, normals = _buffers()
    for d, label, pix in order:
        _z_write(np.array(pix), RAYS, FACING_NORTH, -d, label, depth, mask, face, normals)
    return depth, mask, face, np.array(normals)


def test_nearest_face_wins_in_any_order() -> None:
    far, near = (20.0, 7, [0, 1, 2, 3, 4, 5]), (10.0, 3, [1, 2, 3])
    for order in ([far, near], [near, far]):
        depth, mask, face, normals = _draw(order)
        np.testing.assert_array_equal(depth[:4], [15.0, 10.0, 10.0, 10.0])
        np.testing.assert_array_equal(mask, [-1, 3, 3, 3, -1, -1])
        # face ids index the normals in drawing order; rays no face reached keep -1
        assert len(normals) == 2
        np.testing.assert_array_equal(face, [-1] + [order.index(near)] * 3 + [-1, -1])
        # the ray along the plane and the one turned away from it are not written
        assert np.isinf(depth[4:]).all()


def test_face_at_the_near_limit_is_not_drawn() -> None:
    depth, mask, _, _ = _draw([(0.04, 1, [1, 2, 3])])
    assert np.isinf(depth[1:4]).all()
    assert (mask == -1).all()
