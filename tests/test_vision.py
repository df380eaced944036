"""The vision path: cameras and the robot's own state, no object state, through a frozen frame
encoder pre-trained on rendered frames."""

import json

import gymnasium as gym
import numpy as np
import pytest

from mori.envs.fr3_env import Fr3Env
from mori.errors import ConfigError
from mori.learning.learner import SpaceAdapter
from mori.learning.reward import ClassifierConfig, SuccessClassifier
from mori.pipeline import config as run_config
from mori.pipeline.frames import FrameSet, probe
from mori.policies.frame_encoder import FrameEncoder, FrameEncoderConfig, init_params, pretrain
from mori.tasks.drawer import DrawerTask
from mori.tools.cli import main

SIZE = 32


def _squares(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Frames of a grey background with a red 6x6 square at a random place, and its centre."""
    rng = np.random.default_rng(seed)
    frames = np.full((n, SIZE, SIZE, 3), 90, np.uint8)
    centres = rng.uniform(3, SIZE - 3, (n, 2))
    for f, (y, x) in zip(frames, centres.astype(int), strict=True):
        f[y - 3 : y + 3, x - 3 : x + 3] = (230, 40, 40)
    return frames, centres


def _small(**kw) -> FrameEncoderConfig:
    return FrameEncoderConfig(image_size=SIZE, latent=16, decoder_hidden=128, **kw)


@pytest.fixture(scope="module")
def squares_encoder() -> FrameEncoder:
    frames, _ = _squares(600, seed=0)
    return pretrain(frames, _small(steps=600, batch_size=32, shift=2))


def test_pretraining_makes_an_encoding_that_holds_where_the_object_is(squares_encoder):
    frames, centres = _squares(600, seed=0)
    test_frames, test_centres = _squares(200, seed=1)
    encoder = squares_encoder
    config = encoder.config
    untrained = FrameEncoder.untrained(config)

    def sets(f, c):
        return FrameSet(f[:, None], c, np.arange(len(f)))

    train, held = sets(frames, centres), sets(test_frames, test_centres)
    r2 = probe(encoder, train, held, steps=800)
    r2_untrained = probe(untrained, train, held, steps=800)
    # The reconstruction error falls, and an MLP reading the frozen encoding finds the square
    # on frames it never saw, better than one reading the encoder before training.
    losses = encoder.history["loss_every_100"]
    assert losses[-1] < 0.5 * losses[0]
    assert min(r2) > 0.9, r2
    assert np.mean(r2) > np.mean(r2_untrained) + 0.1, (r2, r2_untrained)


def test_a_success_classifier_reads_frames_through_the_frozen_encoder(squares_encoder, tmp_path):
    path = squares_encoder.save(tmp_path / "enc.msgpack")
    frames, centres = _squares(600, seed=3)
    test_frames, test_centres = _squares(200, seed=4)

    def observations(f):
        return [{"tcp_pos": np.zeros(3, np.float32), "image_cam": x} for x in f]

    # "Success": the square in the right half of the frame, which no state key says.
    config = ClassifierConfig(
        keys=("tcp_pos", "image_cam"), steps=800, frame_encoder=str(path), hidden=(64, 64)
    )
    clf = SuccessClassifier(config)
    clf.fit(observations(frames), (centres[:, 1] > SIZE / 2).astype(np.float32))
    clf.save(tmp_path / "clf.npz")
    again = SuccessClassifier.load(tmp_path / "clf.npz")
    predicted = again.prob_batch(observations(test_frames)) > 0.5
    far = np.abs(test_centres[:, 1] - SIZE / 2) > 2  # a pixel or two either side is a toss-up
    assert np.mean(predicted[far] == (test_centres[far, 1] > SIZE / 2)) > 0.9
    assert again.image_keys == () and again.encoded_keys == ("image_cam",)


def test_an_encoder_file_round_trips_and_a_bad_one_is_refused(tmp_path):
    config = _small(steps=0)
    encoder = FrameEncoder(config, init_params(config)["encoder"], {"note": 1})
    path = encoder.save(tmp_path / "enc.msgpack")
    again = FrameEncoder.load(path)
    frames, _ = _squares(3, seed=2)
    np.testing.assert_array_equal(encoder.encode(frames), again.encode(frames))
    assert again.config == config and again.history == {"note": 1}
    with pytest.raises(ConfigError, match="takes"):
        again.encode(frames[:, :16])  # the wrong size
    with pytest.raises(ConfigError, match="takes"):
        again.encode(frames.astype(np.float32))
    (tmp_path / "bad.msgpack").write_bytes(b"\x00not msgpack")
    with pytest.raises(ConfigError, match="not a frame encoder"):
        FrameEncoder.load(tmp_path / "bad.msgpack")
    with pytest.raises(ConfigError, match="no frame encoder"):
        FrameEncoder.load(tmp_path / "missing.msgpack")
    with pytest.raises(ConfigError, match="multiple of 8"):
        FrameEncoderConfig(image_size=60)


def test_the_vision_observation_is_the_robots_own_state_and_its_cameras():
    env = Fr3Env(DrawerTask(), cameras=("wrist", "side"), image_size=SIZE, privileged=False)
    try:
        obs, _ = env.reset(seed=0)
        assert "object" not in obs and "object" not in env.observation_space.spaces
        assert env.observation_space.contains(obs)
        assert obs["image_side"].shape == (SIZE, SIZE, 3) and obs["image_side"].std() > 5
        config = _small()
        encoder = FrameEncoder.untrained(config)
        spaces = SpaceAdapter(env.observation_space, env.action_space, -1, frame_encoder=encoder)
        assert spaces.cameras == 0  # the agent sees numbers, not frames
        proprio = ("tcp_pos", "tcp_quat", "tcp_vel", "gripper_width", "wrench")
        assert spaces.obs_dim == 20 + 2 * config.latent
        state = spaces.state(obs)
        assert sorted(spaces.keys) == sorted(proprio)
        assert sorted(spaces.encoded_keys) == ["image_side", "image_wrist"]
        expected = np.concatenate(
            [*(obs[k] for k in spaces.keys), *(encoder.encode(obs[k]) for k in spaces.encoded_keys)]
        )
        np.testing.assert_allclose(state, expected, atol=1e-5)  # one batch against one frame
        # Each observation's frames are encoded once, however often its state is asked for
        # (acted on, then stored as one transition's next and the next one's first).
        calls = []
        encode = encoder.encode
        encoder.encode = lambda frames: calls.append(1) or encode(frames)
        previous = obs
        for _ in range(3):
            obs, *_ = env.step(np.array([1, 0, 0, 0, 0, 0, 1], np.float32))  # the hand moves
            spaces.state(obs), spaces.state(previous), spaces.state(obs)
            previous = obs
        assert len(calls) == 3
        reused = {k: v.copy() for k, v in obs.items()}
        reused["image_side"][:4] = 0  # the same buffer written again: a new frame
        assert not np.allclose(spaces.state(reused), spaces.state(obs))
        assert len(calls) == 4
        big = FrameEncoder.untrained(FrameEncoderConfig())
        with pytest.raises(ConfigError, match="frame encoder takes"):
            SpaceAdapter(env.observation_space, env.action_space, -1, frame_encoder=big)
        flat = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (3,), np.float32)})
        with pytest.raises(ConfigError, match="needs camera"):
            SpaceAdapter(flat, env.action_space, -1, frame_encoder=encoder)
    finally:
        env.close()


def test_vision_settings_are_checked_and_name_what_is_wrong(tmp_path, capsys):
    base = run_config.TrainConfig()
    with pytest.raises(ConfigError, match=r"run\.obs"):
        run_config.apply(base, {"run": {"obs": "pixels"}})
    with pytest.raises(ConfigError, match=r"run\.cameras"):
        run_config.apply(base, {"run": {"obs": "vision", "cameras": ["top"]}})
    vision = run_config.apply(base, {"run": {"obs": "vision"}})
    assert vision.env_options() == {
        "cameras": ("wrist", "side", "overview"),
        "image_size": 64,
        "privileged": False,
    }
    assert vision.learner_config(tmp_path).frame_encoder == str(tmp_path / "encoder.msgpack")
    with pytest.raises(ConfigError, match="run folder"):
        vision.learner_config()
    assert main(["train", "--set", "run.obs='vision'", "--arm", "zenoh://127.0.0.1:7447/fr3"])
    assert "simulation-only" in capsys.readouterr().err


VISION_TINY = [
    "--set", "run.obs='vision'",
    "--set", "run.encoder_episodes=2",
    "--set", "encoder.steps=30",
    "--set", "encoder.image_size=32",
    "--set", "agent.hidden=[32, 32]",
    "--set", "agent.gate_hidden=[16, 16]",
    "--set", "run.demos=2",
    "--set", "run.env_steps=60",
    "--set", "run.eval_every=60",
    "--set", "run.max_episode_steps=30",
    "--set", "run.eval_episodes=1",
    "--set", "run.final_eval_episodes=1",
    "--set", "learner.offline_iterations=10",
    "--set", "learner.batch_size=32",
]  # fmt: skip


@pytest.mark.slow
def test_a_vision_run_pretrains_its_encoder_trains_evaluates_and_exports(tmp_path, capsys):
    runs = tmp_path / "runs"
    assert main(["train", *VISION_TINY, "--runs-dir", str(runs), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    run = next(runs.iterdir())
    encoder = FrameEncoder.load(run / "encoder.msgpack")
    assert encoder.config.image_size == 32 and encoder.history["task"] == "drawer"
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    kinds = [r["kind"] for r in records]
    assert kinds.index("encoder") < kinds.index("stage1") < kinds.index("episode")
    assert len(records[kinds.index("encoder")]["probe_r2"]) == DrawerTask().object_state_dim
    # The demonstrations hold frames, not the object state the policy may not see.
    with np.load(run / "demos.npz") as demos:
        assert "obs/image_side" in demos and "obs/object" not in demos
    assert report["env_steps"] >= 60
    out = tmp_path / "kept"
    assert main(["export", str(run), str(out)]) == 0
    capsys.readouterr()
    assert (out / "encoder.msgpack").is_file()
    assert main(["eval", str(out), "--episodes", "1", "--json"]) == 0
    evaluated = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert evaluated["checkpoint"] == "policy.msgpack"


def test_mori_encoder_train_writes_an_encoder_with_its_probe(tmp_path, capsys):
    out = tmp_path / "enc.msgpack"
    args = ["encoder", "train", "--task", "drawer", "--episodes", "2", "--probe-episodes", "1"]
    small = ["--set", "encoder.steps=5", "--set", "encoder.image_size=32", "--cameras", "side"]
    assert main([*args, *small, "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["cameras"] == ["side"] and report["steps"] == 5
    assert len(report["probe_r2"]) == DrawerTask().object_state_dim
    assert FrameEncoder.load(out).config.image_size == 32
    with pytest.raises(SystemExit, match=r"encoder\.KEY"):
        main([*args, "--set", "run.seed=1", "--out", str(out)])


def test_the_end_to_end_paths_buffers_hold_each_rendered_observation_once():
    """``agent.cameras > 0`` (no frozen encoder): the frames go into the buffers; an episode's
    observations are stored once each, and a batch gives each transition the frames its
    observation and next observation rendered."""
    from mori.learning.learner import LearnerConfig, MoRILearner
    from mori.policies.agent import MoRIConfig

    env = Fr3Env(DrawerTask(), cameras=("wrist", "side"), image_size=SIZE, privileged=False)
    try:
        agent = MoRIConfig(hidden=(16, 16), gate_hidden=(8, 8), cameras=2, image_size=SIZE)
        learner = MoRILearner(env, LearnerConfig(agent=agent, batch_size=8))
        keys = learner.spaces.image_keys  # the learner's order of the cameras
        obs, _ = env.reset(seed=0)
        rendered = [np.stack([obs[k] for k in keys])]
        episode = []
        for step in range(4):
            action = np.array([0.5, 0, -0.5 * (step % 2), 0, 0, 0, 1], np.float32)
            next_obs, reward, terminated, _, _ = env.step(action)
            rendered.append(np.stack([next_obs[k] for k in keys]))
            episode.append(
                learner.transition(obs, action, reward, next_obs, terminated, intervened=True)
            )
            obs = next_obs
    finally:
        env.close()
    learner.add_demonstrations([episode])
    assert len(learner.buffers.frames) == 5  # 4 transitions in D_demo and D_success
    assert len({f.tobytes() for f in rendered}) == 5  # the hand moved: 5 distinct observations
    batch = learner.buffers.demo.gather(np.arange(4))
    np.testing.assert_array_equal(batch["images"], np.stack(rendered[:4]))
    np.testing.assert_array_equal(batch["next_images"], np.stack(rendered[1:]))
    stacked = learner._stacked(learner.buffers.sample_bc, 1)
    assert stacked.images.shape == (1, 8, 2, SIZE, SIZE, 3) and stacked.images.dtype == np.uint8
