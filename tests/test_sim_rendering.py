"""Rendering only what is read, and soft resets, change nothing a trial or a recording sees: a
soft-reset episode starts from the state and images of a hard-reset one, whatever ran on the env
before; a shifted episode after an unshifted one (and the reverse) renders the camera its record
names; steps that do not render leave the physics and the next rendered image as they were."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libero")

from libero_sim import simulator  # noqa: E402
from libero_sim.camera_shift import LEVELS, CameraMove, camera_record, draw  # noqa: E402
from libero_sim.episode_start import EpisodeSpec, start_episode  # noqa: E402

SUITE, TASK, SIZE, SEED = "libero_object", 0, 96, 7


@pytest.fixture(scope="module")
def hard_env():
    env = simulator.make_env(SUITE, TASK, SIZE, depth=False, hard_reset=True)
    yield env
    env.close()


@pytest.fixture(scope="module")
def soft_env():
    env = simulator.make_env(SUITE, TASK, SIZE, depth=False, hard_reset=False)
    yield env
    env.close()


def _start(env, init: int, shift: str = "none") -> tuple[np.ndarray, dict[str, simulator.CameraFrame], dict]:
    """(sim state, camera frames, camera record) at the first frame of an episode from init state `init`."""
    camera = CameraMove(LEVELS[shift], draw(SEED, SUITE, TASK, init))
    obs = start_episode(env, EpisodeSpec(SUITE, TASK, init), SEED, camera)
    return env.get_sim_state().copy(), simulator.camera_frames(env, obs), camera_record(env)


def _play(env, steps: int = 25) -> None:
    """Drive the arm about with the gripper closing, as an episode before the next one would."""
    rng = np.random.default_rng(0)
    for _ in range(steps):
        env.step(np.r_[rng.uniform(-1, 1, 6), 1.0])


def _same_frames(a: dict[str, simulator.CameraFrame], b: dict[str, simulator.CameraFrame]) -> None:
    for camera in simulator.CAMERAS:
        assert np.array_equal(a[camera].rgb, b[camera].rgb), camera
        np.testing.assert_array_equal(a[camera].K, b[camera].K)
        np.testing.assert_array_equal(a[camera].c2w, b[camera].c2w)


@pytest.mark.slow
def test_soft_reset_starts_where_a_hard_reset_does(hard_env, soft_env) -> None:
    state_hard, frames_hard, _ = _start(hard_env, 1)
    _start(soft_env, 0)
    _play(soft_env)  # the gripper left closing: a soft reset must not carry that into the next episode
    state_soft, frames_soft, _ = _start(soft_env, 1)
    np.testing.assert_array_equal(state_soft, state_hard)
    _same_frames(frames_soft, frames_hard)


@pytest.mark.slow
def test_shifted_after_unshifted_and_back_render_their_records(hard_env, soft_env) -> None:
    _, nominal_frames, nominal_record = _start(hard_env, 2)
    _, shifted_frames, shifted_record = _start(hard_env, 3, "large")
    assert shifted_record != nominal_record  # the shift moved the camera
    for shift, init, frames, record in (
        ("none", 2, nominal_frames, nominal_record),
        ("large", 3, shifted_frames, shifted_record),
        ("none", 2, nominal_frames, nominal_record),
        ("large", 3, shifted_frames, shifted_record),
    ):
        _play(soft_env, 5)
        _, got, got_record = _start(soft_env, init, shift)
        assert got_record == record, shift
        # The record is the camera the simulator holds, and the image is the one a fresh model renders.
        np.testing.assert_allclose(np.array(got_record["c2w"]).reshape(4, 4), got["agentview"].c2w, atol=1e-6)
        _same_frames(got, frames)


@pytest.mark.slow
def test_steps_that_do_not_render_change_nothing_but_the_cost(soft_env) -> None:
    actions = np.random.default_rng(1).uniform(-1, 1, (12, 7))
    results = []
    for render_every_step in (True, False):
        _start(soft_env, 4)
        for i, action in enumerate(actions):
            with simulator.rendering(soft_env, on=render_every_step or i == len(actions) - 1):
                obs, _, _, _ = soft_env.step(action)
        results.append((soft_env.get_sim_state().copy(), simulator.camera_frames(soft_env, obs)))
    np.testing.assert_array_equal(results[0][0], results[1][0])
    _same_frames(results[0][1], results[1][1])
    with simulator.rendering(soft_env, on=False):
        obs, _, _, _ = soft_env.step(actions[0])
    with pytest.raises(RuntimeError, match="not rendered on this step"):
        simulator.camera_frames(soft_env, obs)
