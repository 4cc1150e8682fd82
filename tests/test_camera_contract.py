"""The camera contract (docs/design.md rules 1-5) on an analytic scene with exact depth.

Each test would fail if a convention were wrong: the mutation test below removes one flip or K update
at a time from the conversion and shows that cross-view agreement then breaks.
"""

from __future__ import annotations

import numpy as np
import pytest
from support.camera_mutations import MUTATIONS
from support.synthetic_scene import SPHERE_CENTRE, default_cameras, render

import cache_schemas.frames as frames_module
from cache_schemas import camera
from cache_schemas.camera import ImageTransform, project, ray_map, transform_image
from cache_schemas.frames import convert_view
from diagnostics.consistency import cross_view_agreement
from teacher.base import TeacherBatch
from teacher.sim_depth import SimDepthTeacher

T = ImageTransform


def test_transforms_form_the_flip_group():
    img = np.arange(12).reshape(3, 4)
    assert np.array_equal(transform_image(img, T.FLIP_X), img[:, ::-1])
    assert np.array_equal(transform_image(img, T.FLIP_Y), img[::-1])
    assert np.array_equal(transform_image(img, T.ROT180), np.rot90(img, 2))
    assert T.FLIP_X.then(T.FLIP_Y) is T.ROT180
    assert T.ROT180.then(T.FLIP_X) is T.FLIP_Y
    for t in T:
        assert t.then(t) is T.NONE
        assert np.array_equal(transform_image(transform_image(img, t), t.inverse()), img)
    assert [t.handedness for t in (T.NONE, T.FLIP_X, T.FLIP_Y, T.ROT180)] == [1, -1, -1, 1]


def test_centred_camera_has_cx_half_width_and_symmetric_rays():
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])  # W = 64, H = 48, centred
    q = ray_map(K, 48, 64)
    assert q.shape == (2, 48, 64)
    np.testing.assert_allclose(q[0, 0, :], -q[0, 0, ::-1], atol=1e-7)  # x symmetric about the centre
    np.testing.assert_allclose(q[1, :, 0], -q[1, ::-1, 0], atol=1e-7)
    np.testing.assert_allclose(q[0, 0, 0], (0.5 - 32) / 100, rtol=1e-6)  # pixel centre at +0.5


def test_known_point_projects_to_known_pixel_under_every_transform():
    """A world point seen at pixel (column 70.25, row 20.75) of the pinhole image appears at the
    mirrored/rotated/resized pixel of the stored image, as K . c2w^-1 of the converted camera says."""
    cam = default_cameras()[0]
    u, v, depth = 70.25, 20.75, 1.3
    ray = np.array([(u - cam.K[0, 2]) / cam.K[0, 0], (v - cam.K[1, 2]) / cam.K[1, 1], 1.0]) * depth
    X = cam.c2w[:3, :3] @ ray + cam.c2w[:3, 3]
    n, size = cam.size, 224
    s = size / n
    expected = {
        T.NONE: (u * s, v * s),
        T.FLIP_X: ((n - u) * s, v * s),
        T.FLIP_Y: (u * s, (n - v) * s),
        T.ROT180: ((n - u) * s, (n - v) * s),
    }
    rgb = np.zeros((n, n, 3), np.uint8)
    for stored, (eu, ev) in expected.items():
        view = convert_view(transform_image(rgb, stored), None, cam.K, cam.c2w, stored, size=size)
        uv, z = project(view.K, view.c2w, X[None])
        np.testing.assert_allclose(uv[0], [eu, ev], atol=1e-6)
        np.testing.assert_allclose(z[0], depth, rtol=1e-9)
        assert np.sign(np.linalg.det(view.c2w[:3, :3])) == stored.handedness


def test_gl_pose_converts_to_opencv_axes():
    # An OpenGL camera at the origin looking down world -z (its default) looks down +z in OpenCV axes
    # only after the flip of y and z: the optical axis then points to world -z.
    c2w_cv = camera.gl_to_cv_pose(np.eye(4))
    np.testing.assert_allclose(c2w_cv[:3, 2], [0, 0, -1])  # OpenCV z (forward) = GL -z
    np.testing.assert_allclose(c2w_cv[:3, 1], [0, -1, 0])  # OpenCV y (down) = GL -y


def test_nearest_resize_samples_pixel_centres():
    # 256 -> 224: destination pixel k samples source floor((k + 0.5) * 256 / 224); pixel 111's centre
    # 111.5 lands at 127.43 (cv2's floor(k * 256 / 224) would pick 126 and, at the end, 254).
    idx = camera.nearest_indices(256, 224)
    assert idx[0] == 0 and idx[-1] == 255
    assert idx[111] == 127
    assert camera.nearest_indices(3, 2).tolist() == [0, 2]  # centres 0.75 and 2.25
    assert camera.nearest_indices(2, 5).tolist() == [0, 0, 1, 1, 1]  # centres 0.2, 0.6, 1.0, 1.4, 1.8


def _cache_views(stored: ImageTransform, t: float = 0.3):
    """Both cameras of a frame, stored under `stored`, converted and run through sim_depth."""
    teacher = SimDepthTeacher()
    out = []
    for cam in default_cameras(t=t):
        rgb, depth = render(cam)
        view = convert_view(transform_image(rgb, stored), transform_image(depth, stored), cam.K, cam.c2w, stored)
        target = teacher.predict(TeacherBatch(view.rgb[None, None], view.K[None, None], view.depth[None, None], np.ones((1, 1), bool)))[
            0, 0
        ]
        out.append((target, view))
    return out


def _agreement(stored: ImageTransform):
    (ta, va), (tb, vb) = _cache_views(stored)
    gate_a, gate_b = ta[3] > 0, tb[3] > 0
    return cross_view_agreement(ta, gate_a, va.c2w, tb, gate_b, vb.K, vb.c2w), cross_view_agreement(
        tb, gate_b, vb.c2w, ta, gate_a, va.K, va.c2w
    )


@pytest.mark.parametrize("stored", list(T))
def test_cross_view_depth_agrees(stored):
    for agreement in _agreement(stored):
        assert agreement.points > 20000
        assert agreement.consistent, agreement


@pytest.mark.parametrize("name", list(MUTATIONS))
def test_cross_view_agreement_fails_when_one_update_is_left_out(name, monkeypatch):
    attr, broken, stored = MUTATIONS[name]
    monkeypatch.setattr(frames_module, attr, broken)
    results = _agreement(stored)
    assert not all(a.consistent for a in results), f"{name}: {results}"


def test_sphere_lands_where_projection_says_in_every_storage():
    """The sphere's silhouette centre in the stored 224 image is where its world centre projects."""
    cam = default_cameras()[0]
    rgb, _ = render(cam)
    for stored in (T.NONE, T.FLIP_X, T.ROT180):
        view = convert_view(transform_image(rgb, stored), None, cam.K, cam.c2w, stored)
        red = (view.rgb[..., 0] > 60) & (view.rgb[..., 1] < 0.5 * view.rgb[..., 0])
        rows, cols = np.nonzero(red)
        centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])
        uv, _ = project(view.K, view.c2w, SPHERE_CENTRE[None])
        assert np.linalg.norm(uv[0] - centroid) < 2.0, (stored, uv[0], centroid)
