"""The camera contract in the real LIBERO simulator (docs/design.md rule 5).

At a packaged init state, for every object and both cameras: the object's mesh vertices (world
coordinates from the MuJoCo model) projected with the stored image's K and c2w, as
`cache_schemas.frames.convert_view` produces them, land on that object's pixels in a segmentation
render of the stored 224 image, for three storage variants of the pinhole view. The segmentation
goes through the same flip rule as the RGB, the variant's transform and nearest resizing. Depth is
checked by back-projecting one camera into the other.

LIBERO's init states leave objects sunk by up to 4 cm into the floor (they settle in the first
steps), so the floor would cut off their bottoms: each object's silhouette is rendered with every
other geom hidden, which makes every object in view unoccluded.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("libero")

from support.sim_masks import isolated_silhouette, mesh_objects, pixel_box  # noqa: E402

from cache_schemas.camera import ImageTransform, backproject, project, resize_nearest, scale_intrinsics, transform_image  # noqa: E402
from cache_schemas.frames import convert_view  # noqa: E402
from libero_sim import simulator  # noqa: E402

RENDER = 256  # the dataset's image size
STORED = 224  # the cache's image size
VARIANTS = (ImageTransform.NONE, ImageTransform.FLIP_X, ImageTransform.ROT180)
TOLERANCE_PX = 2.0
SCENES = [("libero_object", 0), ("libero_spatial", 0)]  # floor scene and table scene
# Objects fully in view at init state 0, at least: the table scene's wrist camera sees only parts.
MIN_OBJECTS = {("libero_object", 0): {"agentview": 7, "wrist": 2}, ("libero_spatial", 0): {"agentview": 5, "wrist": 0}}
# One worker runs the module, so each scene's env (the module fixture) is made once, not once a worker.
pytestmark = pytest.mark.xdist_group("test_projection_sim")


@pytest.fixture(scope="module", params=SCENES, ids=[f"{s}-{t}" for s, t in SCENES])
def scene(request: pytest.FixtureRequest) -> Iterator[dict]:
    suite, task_id = request.param
    env = simulator.make_env(suite, task_id, RENDER)
    try:
        env.reset()
        obs = env.set_init_state(simulator.init_states(suite, task_id)[0])
        frames = simulator.camera_frames(env, obs)
        silhouettes = {
            camera: {name: isolated_silhouette(env, camera, name, RENDER) for name in mesh_objects(env)} for camera in simulator.CAMERAS
        }
        vertices = {name: simulator.object_vertices(env, name) for name in mesh_objects(env)}
        yield {"frames": frames, "silhouettes": silhouettes, "vertices": vertices, "min_objects": MIN_OBJECTS[request.param]}
    finally:
        env.close()


def projected_box(K: np.ndarray, c2w: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, bool]:
    """(x0, y0, x1, y1) of the projected points, and whether they are all in front and in view."""
    uv, z = project(K, c2w, points)
    box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    in_view = bool(np.all(z > 0.05) and box[0] > 1 and box[1] > 1 and box[2] < STORED - 1 and box[3] < STORED - 1)
    return box, in_view


def stored_view(frame: simulator.CameraFrame, variant: ImageTransform):
    """The frame as a dataset storing `variant` of the pinhole view has it, converted to the cache."""
    return convert_view(
        transform_image(frame.rgb, variant),
        transform_image(frame.depth, variant),
        frame.K,
        frame.c2w,
        stored_from_pinhole=variant,
        size=STORED,
    )


def box_errors(scene: dict, camera: str, variant: ImageTransform, K: np.ndarray, c2w: np.ndarray) -> dict[str, float]:
    """Largest corner distance (px) between projected and rendered box, per object fully in view."""
    errors = {}
    for name, silhouette in scene["silhouettes"][camera].items():
        box, in_view = projected_box(K, c2w, scene["vertices"][name])
        stored_mask = resize_nearest(transform_image(silhouette, variant), STORED)
        if in_view and stored_mask.sum() >= 16:
            errors[name] = float(np.abs(box - pixel_box(stored_mask)).max())
    return errors


@pytest.mark.slow
@pytest.mark.parametrize("variant", VARIANTS, ids=[v.value for v in VARIANTS])
@pytest.mark.parametrize("camera", list(simulator.CAMERAS))
def test_projected_vertices_match_segmentation(scene: dict, camera: str, variant: ImageTransform) -> None:
    view = stored_view(scene["frames"][camera], variant)
    errors = box_errors(scene, camera, variant, view.K, view.c2w)
    assert len(errors) >= scene["min_objects"][camera], errors
    assert max(errors.values(), default=0.0) <= TOLERANCE_PX, errors


@pytest.mark.slow
@pytest.mark.parametrize("variant", VARIANTS, ids=[v.value for v in VARIANTS])
@pytest.mark.parametrize("camera", list(simulator.CAMERAS))
def test_unconverted_camera_misses(scene: dict, camera: str, variant: ImageTransform) -> None:
    """The check has teeth: a K not rescaled to 224, or a flip applied to the image but not to
    K and c2w, misses by far more than the tolerance."""
    frame = scene["frames"][camera]
    if variant is ImageTransform.NONE:
        K, c2w = frame.K, frame.c2w  # resize ignored
    else:
        K, c2w = scale_intrinsics(frame.K, STORED / RENDER, STORED / RENDER), frame.c2w  # flip ignored
    errors = box_errors(scene, camera, variant, K, c2w)
    if not errors:
        pytest.skip("no object of this scene is fully in this camera's view")
    assert max(errors.values()) > 4 * TOLERANCE_PX, errors


@pytest.mark.slow
def test_camera_axes_are_opencv(scene: dict) -> None:
    """Rigid right-handed poses whose z (optical axis) looks down at the scene; agentview's image
    y axis points down in the world too (OpenGL's y would point up)."""
    for frame in scene["frames"].values():
        R = frame.c2w[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert R[2, 2] < -0.3
    agent = scene["frames"]["agentview"]
    assert agent.c2w[2, 1] < -0.3
    # The optical axis of agentview meets the ground plane of the scene where it sees the scene's middle:
    depth_centre = float(agent.depth[RENDER // 2, RENDER // 2])
    centre_world = agent.c2w[:3, 3] + depth_centre * agent.c2w[:3, 2]
    object_centres = np.stack([v.mean(axis=0) for v in scene["vertices"].values()])
    assert np.linalg.norm(centre_world[:2] - object_centres[:, :2].mean(axis=0)) < 0.3


@pytest.mark.slow
@pytest.mark.parametrize("variant", VARIANTS, ids=[v.value for v in VARIANTS])
def test_depth_agrees_across_cameras(scene: dict, variant: ImageTransform) -> None:
    """Wrist depth back-projected to the world and projected into agentview agrees with agentview's
    own depth where agentview sees the same surface (rule 5), for every storage variant."""
    wrist = stored_view(scene["frames"]["wrist"], variant)
    agent = stored_view(scene["frames"]["agentview"], variant)
    points = backproject(wrist.K, wrist.c2w, wrist.depth).reshape(-1, 3)
    uv, z = project(agent.K, agent.c2w, points)
    cols, rows = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (z > 0) & (cols >= 0) & (cols < STORED) & (rows >= 0) & (rows < STORED)
    error = z[inside] - agent.depth[rows[inside], cols[inside]]
    # Visible points agree to millimetres; hidden ones lie behind agentview's surface; only pixels
    # straddling a depth edge may land in front of it.
    visible = np.abs(error) < 0.01
    assert visible.mean() > 0.5, visible.mean()
    assert np.median(np.abs(error[visible])) < 0.003
    assert (error < -0.02).mean() < 0.02
