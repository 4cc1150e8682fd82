"""The evaluation protocol against the real LIBERO simulator and a fake policy server on 127.0.0.1
that records what it was asked and returns known actions: wait, chunking, step limit, success
from `done`, the observation on the wire (equal to the recorder's frame), the steps that render,
videos."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libero")

from support.fake_policy_server import FakeServer, KnownActions  # noqa: E402
from support.libero import LIBERO_SUITES  # noqa: E402

from evaluation import protocol  # noqa: E402
from evaluation.protocol import TrialSpec  # noqa: E402
from evaluation.trial import EnvPool, EvalRunConfig, rollout, run_trial  # noqa: E402
from libero_sim import episode_start, simulator  # noqa: E402
from serving.client import PolicyClient  # noqa: E402

# The tests that run the simulator are slow; one pytest-xdist worker runs the whole module, so its
# module fixtures are made once.
pytestmark = pytest.mark.xdist_group("test_eval_protocol")

SUITE, TASK = "libero_object", 0


class StepSpy:
    """A real env whose step() calls are recorded; optionally `done` is forced at policy step N
    (counted after the wait) to check that success is read from it."""

    def __init__(self, env, done_at: int | None = None) -> None:
        self._env = env
        self.actions: list[np.ndarray] = []
        self.rendered: list[bool] = []  # per step: did any camera render
        self.done_at = done_at

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, action):
        self.actions.append(np.array(action, dtype=np.float64))
        obs, reward, done, info = self._env.step(action)
        self.rendered.append(any(obs[f"{camera}_image"].size > 0 for camera in simulator.CAMERAS.values()))
        if self.done_at is not None:
            done = len(self.actions) - protocol.WAIT_STEPS == self.done_at
        return obs, reward, done, info


@pytest.fixture(scope="module")
def envs():
    pool = EnvPool()
    yield pool
    pool.close()


def test_protocol_constants() -> None:
    """openpi examples/libero/main.py (docs/design.md, "Facts the code relies on")."""
    assert protocol.MAX_STEPS == {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
    assert (protocol.IMAGE_SIZE, protocol.SEED, protocol.WAIT_STEPS, protocol.REPLAN_STEPS, protocol.TRIALS_PER_TASK) == (256, 7, 10, 5, 50)
    np.testing.assert_array_equal(protocol.WAIT_ACTION, [0, 0, 0, 0, 0, 0, -1])
    assert episode_start.SETTLE_STEPS == protocol.WAIT_STEPS  # the recorder's episode start is the protocol's
    assert protocol.max_steps("libero_10") == 520 and protocol.max_steps("libero_10", 3) == 3
    specs = protocol.trial_specs(["libero_object"], [0, 3], 2)
    assert [s.key[:3] for s in specs] == [
        ("libero_object", 0, 0),
        ("libero_object", 0, 1),
        ("libero_object", 3, 0),
        ("libero_object", 3, 1),
    ]
    assert {s.camera_shift for s in specs} == {"none"}
    shifted = protocol.trial_specs(["libero_object"], [0], 2, ["none", "large"])  # each trial at each shift, a task's together
    assert [s.key for s in shifted] == [
        ("libero_object", 0, 0, "none", (), "benchmark"),
        ("libero_object", 0, 1, "none", (), "benchmark"),
        ("libero_object", 0, 0, "large", (), "benchmark"),
        ("libero_object", 0, 1, "large", (), "benchmark"),
    ]
    withheld = protocol.trial_specs(["libero_object"], [0], 1, ["none"], [(), ("wrist",)])  # each trial under each withholding
    assert [s.key for s in withheld] == [
        ("libero_object", 0, 0, "none", (), "benchmark"),
        ("libero_object", 0, 0, "none", ("wrist",), "benchmark"),
    ]
    fewer = protocol.trial_specs(["libero_object"], [0], 3, ["none"], [(), ("wrist",)], withheld_trials_per_task=2)
    assert [(s.trial, s.withhold) for s in fewer] == [(0, ()), (1, ()), (2, ()), (0, ("wrist",)), (1, ("wrist",))]
    with pytest.raises(protocol.EvaluationError, match="4 withheld trials per task, of 3"):
        protocol.trial_specs(["libero_object"], [0], 3, ["none"], [(), ("wrist",)], withheld_trials_per_task=4)
    with pytest.raises(protocol.EvaluationError, match="but no camera is withheld"):
        protocol.trial_specs(["libero_object"], [0], 3, ["none"], [()], withheld_trials_per_task=2)
    assert all(s.init_state == s.trial for s in specs)
    with pytest.raises(protocol.EvaluationError):
        protocol.trial_specs(["libero_object"], [10], 1)
    with pytest.raises(protocol.EvaluationError):
        protocol.trial_specs(["libero_object"], [0], 51)  # 50 init states per task


@pytest.mark.slow
def test_wait_then_first_five_of_each_chunk_in_order(envs, tmp_path: Path) -> None:
    policy = KnownActions(horizon=8)
    env = StepSpy(envs.get(SUITE, TASK))
    config = EvalRunConfig(server="", out=str(tmp_path), max_steps_override=12)
    with FakeServer(policy) as server, PolicyClient(server.url) as client:
        outcome = rollout(env, client, TrialSpec(SUITE, TASK, 1), config)
    assert outcome.success is False and outcome.steps == 12
    wait, acted = env.actions[: protocol.WAIT_STEPS], env.actions[protocol.WAIT_STEPS :]
    np.testing.assert_array_equal(np.stack(wait), np.broadcast_to(protocol.WAIT_ACTION, (protocol.WAIT_STEPS, 7)))
    assert len(policy.chunks) == len(server.requests) == 3  # 5 + 5 + 2 actions
    expected = np.concatenate([c[: protocol.REPLAN_STEPS] for c in policy.chunks])[:12].astype(np.float64)
    np.testing.assert_array_equal(np.stack(acted), expected)
    first = server.requests[0]
    assert first["prompt"] == simulator.task_language(SUITE, TASK)
    assert not any(k.startswith("observation/privileged/") for k in first)  # not asked for by the metadata
    # Each request is the observation after the actions executed before it: the state moves.
    assert not np.array_equal(server.requests[0]["observation/state"], server.requests[1]["observation/state"])
    # Only the step before each request renders (the last wait step, then each chunk's fifth action).
    rendered = [i for i, on in enumerate(env.rendered) if on]
    assert rendered == [protocol.WAIT_STEPS - 1, protocol.WAIT_STEPS + 4, protocol.WAIT_STEPS + 9]


class NoiseActions:
    """Actions drawn from each request's noise seed alone, as the real policy's are (its seeded
    noise is batch-invariant: test_serving)."""

    metadata = KnownActions().metadata

    def infer(self, observation: dict) -> dict:
        chunk = np.random.default_rng(observation["noise_seed"]).uniform(-0.2, 0.2, (8, 7)).astype(np.float32)
        chunk[:, 6] = -1.0
        return {"actions": chunk}


@pytest.mark.slow
def test_a_rerun_trial_asks_with_the_same_noise_seeds_and_acts_the_same(envs, tmp_path: Path) -> None:
    """Request r of trial k carries a noise seed of (evaluation seed, task, k, r): a rerun asks the
    same, so the policy acts the same; a withheld twin meets the same noise (it differs only in what
    it sees); another trial or evaluation seed meets other noise."""

    def asked(spec: TrialSpec, seed: int = protocol.SEED) -> tuple[list[int], np.ndarray]:
        env = StepSpy(envs.get(SUITE, TASK))
        config = EvalRunConfig(server="", out=str(tmp_path), seed=seed, max_steps_override=12)
        with FakeServer(NoiseActions()) as server, PolicyClient(server.url) as client:
            rollout(env, client, spec, config)
        return [r["noise_seed"] for r in server.requests], np.stack(env.actions)

    seeds, actions = asked(TrialSpec(SUITE, TASK, 1))
    assert len(set(seeds)) == 3 and all(isinstance(s, int) and 0 <= s < 2**63 for s in seeds)  # 5 + 5 + 2 actions
    again, actions_again = asked(TrialSpec(SUITE, TASK, 1))
    assert again == seeds
    np.testing.assert_array_equal(actions_again, actions)
    assert asked(TrialSpec(SUITE, TASK, 1, withhold=("wrist",)))[0] == seeds
    assert set(asked(TrialSpec(SUITE, TASK, 2))[0]).isdisjoint(seeds)
    assert set(asked(TrialSpec(SUITE, TASK, 1), seed=8)[0]).isdisjoint(seeds)


@pytest.mark.slow
def test_a_privileged_policy_may_take_no_camera_and_then_no_step_renders(envs, tmp_path: Path) -> None:
    """A policy that reads the simulator's state (the scripted one) may take no camera: its
    requests carry no image and no step of its trial renders one. Any other policy must take one."""
    policy = KnownActions(horizon=8, cameras=())
    policy.metadata["privileged"] = True
    env = StepSpy(envs.get(SUITE, TASK))
    config = EvalRunConfig(server="", out=str(tmp_path), max_steps_override=12)
    with FakeServer(policy) as server, PolicyClient(server.url) as client:
        outcome = rollout(env, client, TrialSpec(SUITE, TASK, 1), config)
    assert outcome.steps == 12 and len(server.requests) == 3
    camera_keys = ("observation/images/", "observation/intrinsics/", "observation/extrinsics/")
    assert not any(k.startswith(camera_keys) for r in server.requests for k in r)
    assert "observation/privileged/suite" in server.requests[0]  # what it reads instead
    assert not any(env.rendered[protocol.WAIT_STEPS :])
    with FakeServer(KnownActions(cameras=())) as server, PolicyClient(server.url) as client:
        with pytest.raises(protocol.EvaluationError, match=r"the policy server asks for cameras \[\]"):
            rollout(StepSpy(envs.get(SUITE, TASK)), client, TrialSpec(SUITE, TASK, 1), config)


@pytest.mark.slow
def test_success_is_read_from_done(envs, tmp_path: Path) -> None:
    env = StepSpy(envs.get(SUITE, TASK), done_at=7)
    config = EvalRunConfig(server="", out=str(tmp_path), max_steps_override=50)
    with FakeServer(KnownActions(horizon=8)) as server, PolicyClient(server.url) as client:
        outcome = rollout(env, client, TrialSpec(SUITE, TASK, 0), config)
    assert outcome.success is True and outcome.steps == 7
    assert len(env.actions) == protocol.WAIT_STEPS + 7 and len(server.requests) == 2


@pytest.mark.slow
def test_trial_record_video_and_recorded_failure(envs, tmp_path: Path) -> None:
    import av

    with FakeServer(KnownActions(horizon=3)) as server:
        config = EvalRunConfig(server=server.url, out=str(tmp_path), max_steps_override=4, videos_per_task=1)
        record = run_trial(TrialSpec(SUITE, TASK, 0), config, envs)
        assert record["error"] is None and record["steps"] == 4 and record["success"] is False
        assert record["max_steps"] == 4 and record["seed"] == 7 and record["init_state"] == 0
        assert record["timing"]["requests"] == 2  # chunks of 3: 3 + 1 actions
        video = tmp_path / record["video"]
        assert video.name == "task00_trial000_failure.mp4" and video.is_file()
        with av.open(str(video)) as container:
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
        assert len(frames) == 5 and frames[0].shape == (256, 512, 3)  # both cameras side by side, one per step
        assert run_trial(TrialSpec(SUITE, TASK, 1), config, envs)["video"] is None  # only the first trial per task
    # A policy answering the wrong shape: a failed trial with its message, not a crash.
    bad = KnownActions(horizon=2)
    bad.metadata["action_dim"] = 6
    bad.infer = lambda obs: {"actions": np.zeros((2, 6), np.float32)}
    with FakeServer(bad) as server:
        record = run_trial(TrialSpec(SUITE, TASK, 2), EvalRunConfig(server=server.url, out=str(tmp_path), max_steps_override=4), envs)
    assert record["success"] is False and record["steps"] == 0
    assert record["error"].startswith("ValueError: the policy returned actions of shape (2, 6)")


@pytest.mark.slow
def test_observation_equals_the_recorders_frame(envs, libero_recording, tmp_path: Path) -> None:
    """The first request of a trial on init state k is the recorder's first frame of an episode on
    init state k: image exactly, K and pose to 1e-6, the same state."""
    _, frames = libero_recording
    spec = episode_start.episode_schedule(LIBERO_SUITES, len(LIBERO_SUITES), seed=0)[0]
    recorded = frames[0]  # the first frame of the first episode
    with FakeServer(KnownActions(horizon=1)) as server, PolicyClient(server.url) as client:
        rollout(
            envs.get(spec.suite, spec.task_id),
            client,
            TrialSpec(spec.suite, spec.task_id, spec.init_index),
            EvalRunConfig(server="", out=str(tmp_path), max_steps_override=1),
        )
    sent = server.requests[0]
    for camera in simulator.CAMERAS:
        np.testing.assert_array_equal(sent[f"observation/images/{camera}"], recorded[f"observation.images.{camera}"])
        np.testing.assert_allclose(
            sent[f"observation/intrinsics/{camera}"], recorded[f"observation.calib.{camera}.intrinsics"].reshape(3, 3), atol=1e-6
        )
        np.testing.assert_allclose(
            sent[f"observation/extrinsics/{camera}"], recorded[f"observation.calib.{camera}.extrinsics"].reshape(4, 4), atol=1e-6
        )
    np.testing.assert_array_equal(sent["observation/state"], recorded["observation.state"])
    assert sent["prompt"] == recorded["task"]


@pytest.mark.slow
def test_a_shifted_trial_tells_the_policy_where_its_moved_camera_is(envs, tmp_path: Path) -> None:
    """Trial 0 at `large`: the policy is sent the moved agentview's image, K and c2w (the ones the
    trial's record names), the wrist camera as at `none`; the video is named by the shift."""
    from libero_sim.camera_shift import CAMERA

    sent, records = {}, {}
    for shift in ("none", "large"):
        with FakeServer(KnownActions(horizon=1)) as server:
            config = EvalRunConfig(server=server.url, out=str(tmp_path), max_steps_override=1, videos_per_task=1)
            records[shift] = run_trial(TrialSpec(SUITE, TASK, 0, shift), config, envs)
        sent[shift] = server.requests[0]
    assert records["large"]["camera_shift"] == "large" and records["large"]["error"] is None
    assert Path(records["large"]["video"]).name == "task00_trial000_large_failure.mp4"
    for shift in sent:
        np.testing.assert_allclose(sent[shift][f"observation/extrinsics/{CAMERA}"].reshape(16), records[shift]["camera"]["c2w"], atol=1e-6)
    assert not np.allclose(sent["large"][f"observation/extrinsics/{CAMERA}"], sent["none"][f"observation/extrinsics/{CAMERA}"], atol=1e-3)
    assert records["large"]["camera"]["fovy"] != records["none"]["camera"]["fovy"] == 45.0
    expected_f = 0.5 * protocol.IMAGE_SIZE / np.tan(np.radians(records["large"]["camera"]["fovy"]) / 2)
    assert sent["large"][f"observation/intrinsics/{CAMERA}"][0, 0] == pytest.approx(expected_f)
    np.testing.assert_array_equal(sent["large"]["observation/extrinsics/wrist"], sent["none"]["observation/extrinsics/wrist"])
    assert (
        np.abs(sent["large"][f"observation/images/{CAMERA}"].astype(int) - sent["none"][f"observation/images/{CAMERA}"].astype(int)).mean()
        > 10
    )
