"""Recording demonstrations with DART-style execution noise."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from pointmass import STEP, PointMassGrasp, scripted_action

from mori.errors import ConfigError
from mori.learning.demos import ExecutionNoise, record


def test_execution_noise_is_ar1_with_the_stated_std_and_spares_the_gripper():
    space = gym.spaces.Box(-10.0, 10.0, (3,), np.float32)
    noise = ExecutionNoise(0.3, dims=2, rho=0.8)
    noise.reset(seed=5)
    out = np.array([noise(np.zeros(3, np.float32), space) for _ in range(20_000)])
    assert np.all(out[:, 2] == 0.0)
    x = out[:, :2]
    np.testing.assert_allclose(x.std(axis=0), 0.3, rtol=0.05)
    lag1 = [np.corrcoef(x[:-1, i], x[1:, i])[0, 1] for i in range(2)]
    np.testing.assert_allclose(lag1, 0.8, atol=0.02)
    # Clipped into the action space.
    tight = gym.spaces.Box(-0.1, 0.1, (3,), np.float32)
    assert np.all(np.abs(noise(np.zeros(3, np.float32), tight)) <= 0.1)
    with pytest.raises(ConfigError):
        ExecutionNoise(0.1, dims=2, rho=1.0)


def test_recorded_labels_are_clean_while_the_motion_follows_the_disturbed_action():
    env = PointMassGrasp()
    rng = np.random.default_rng(0)
    labels = []

    def policy(_env, obs):
        a = scripted_action(obs, rng, 0.0)
        labels.append(a)
        return a

    noise = ExecutionNoise(0.4, dims=2)
    episodes, _ = record(env, policy, 1, seed=1, only_successes=False, execution_noise=noise)
    steps = episodes[0]
    np.testing.assert_array_equal([s.action for s in steps], labels)
    moved = [s for s in steps if s.obs[4] > 0 and s.next_obs[4] > 0]  # gripper open: it moves
    step = np.array([s.next_obs[:2] - s.obs[:2] for s in moved])
    asked = np.array([s.action[:2] * STEP for s in moved])
    # The executed (disturbed) step differs from the label's by the noise, ~0.4 * STEP.
    assert np.abs(step - asked).mean() > 0.1 * STEP
    # Replaying the episode with the same noise seed reproduces it exactly.
    rng = np.random.default_rng(0)
    labels.clear()
    again, _ = record(env, policy, 1, seed=1, only_successes=False, execution_noise=noise)
    np.testing.assert_array_equal([s.next_obs for s in again[0]], [s.next_obs for s in steps])


def test_a_recording_keeps_to_its_attempts_and_a_run_allows_more_by_its_setting(tmp_path):
    from mori.pipeline import config as run_config
    from mori.pipeline.config import RunSection
    from mori.pipeline.train import _record_demos

    env = PointMassGrasp()
    rng = np.random.default_rng(0)
    _, attempts = record(
        env, lambda _e, obs: scripted_action(obs, rng, 1.5), 50, seed=0, max_attempts=7
    )
    assert attempts == 7  # stopped at the limit, 50 wanted
    # A run's setting reaches its recording: an expert that cannot succeed (its executed
    # actions drowned in noise) is given 2 attempts, not the default 3, and leaves no file.
    preset = run_config.load(run_config.preset_path("drawer"))
    run = dataclasses.replace(preset.run, demos=1, demo_attempts=2, demo_execution_noise=10.0)
    out = tmp_path / "demos.npz"
    with pytest.raises(ConfigError, match=r"only 0 of 2 episodes.*run\.demo_attempts"):
        _record_demos(dataclasses.replace(preset, run=run), out)
    assert not out.exists()
    RunSection(demos=20, demo_attempts=20)  # as many attempts as demonstrations: allowed
    with pytest.raises(ConfigError, match=r"run\.demo_attempts"):
        RunSection(demos=20, demo_attempts=19)


def test_the_critic_learns_from_the_executed_action_and_bc_from_the_clean_label(tmp_path):
    # With execution noise, (s, clean label, s') would tell the critic that the label led to a
    # state the disturbed action reached. The file keeps both; the learner routes each.
    from mori.learning.demos import load_demos, save_demos
    from mori.learning.learner import LearnerConfig, MoRILearner
    from mori.policies.agent import MoRIConfig

    env = PointMassGrasp()
    rng = np.random.default_rng(0)
    noise = ExecutionNoise(0.4, dims=2)
    make = lambda seed: lambda _e, obs: scripted_action(obs, rng, 0.0)  # noqa: E731
    episodes, _ = record(
        env, None, 1, seed=1, only_successes=False, make_policy=make, execution_noise=noise
    )
    path = save_demos(tmp_path / "dart.npz", episodes, env=env, name="pointmass")
    _, loaded = load_demos(path)
    steps = loaded[0]
    moved = [s for s in steps if s.obs[4] > 0 and s.next_obs[4] > 0]
    # The executed action is the one the motion followed (an independent physical check).
    np.testing.assert_allclose(
        [s.next_obs[:2] - s.obs[:2] for s in moved],
        [np.clip(s.executed[:2], -1, 1) * STEP for s in moved],
        atol=1e-5,
    )
    assert any(np.abs(s.executed[:2] - s.action[:2]).max() > 0.05 for s in moved)

    learner = MoRILearner(
        env, LearnerConfig(agent=MoRIConfig(hidden=(16,), gate_hidden=(8,)), gripper_index=-1)
    )
    learner.add_demonstration_file(path)
    demo = learner.buffers.demo
    np.testing.assert_allclose(demo.action[: len(steps)], [s.executed for s in steps], atol=1e-6)
    np.testing.assert_allclose(demo.label[: len(steps)], [s.action for s in steps], atol=1e-6)
    batch = learner._batch(demo.gather(np.arange(len(steps))))
    np.testing.assert_allclose(batch.action, [s.executed[:2] for s in steps], atol=1e-6)
    np.testing.assert_allclose(batch.bc_target, [s.action[:2] for s in steps], atol=1e-6)

    # Without noise nothing extra is stored, and the label is the executed action.
    clean, _ = record(env, None, 1, seed=1, only_successes=False, make_policy=make)
    _, again = load_demos(save_demos(tmp_path / "clean.npz", clean, env=env, name="pointmass"))
    assert all(s.executed is None for s in again[0])


def _corrupt(path, out, change):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    np.savez(out, **arrays)
    return out


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: a.update(obs=a["obs"][:, :4]), r"observations are \(4,\)"),
        (lambda a: a.update(action=a["action"][:, :2]), r"actions are \(2,\)"),
        (lambda a: a.update(reward=a["reward"][:-1]), "'reward' has"),
        (lambda a: a["obs"].__setitem__((0, 0), np.nan), "'obs' holds non-finite"),
        (lambda a: a["action"].__setitem__((1, 0), 1e6), "outside the environment's action"),
        (lambda a: a.pop("episode"), r"\['episode'\] are missing"),
        (lambda a: a.update(meta=np.array("{not json")), "not a readable mori-demos file"),
    ],
)
def test_a_bad_demonstration_file_is_an_error_that_names_it(tmp_path, change, message):
    from mori.learning.demos import save_demos
    from mori.learning.learner import LearnerConfig, MoRILearner
    from mori.policies.agent import MoRIConfig

    env = PointMassGrasp()
    rng = np.random.default_rng(0)
    episodes, _ = record(
        env, lambda _e, obs: scripted_action(obs, rng, 0.0), 2, seed=1, only_successes=False
    )
    good = save_demos(tmp_path / "good.npz", episodes, env=env, name="pointmass")
    bad = _corrupt(good, tmp_path / "bad.npz", change)
    learner = MoRILearner(
        env, LearnerConfig(agent=MoRIConfig(hidden=(16,), gate_hidden=(8,)), gripper_index=-1)
    )
    with pytest.raises(ConfigError, match=message) as err:
        learner.add_demonstration_file(bad)
    assert str(bad) in str(err.value) and len(learner.buffers.demo) == 0
    (tmp_path / "noise.npz").write_bytes(np.random.default_rng(1).bytes(4096))
    with pytest.raises(ConfigError, match=r"noise\.npz: not a readable"):
        learner.add_demonstration_file(tmp_path / "noise.npz")
    learner.add_demonstration_file(good)  # the good one still loads
    assert len(learner.buffers.demo) == sum(len(e) for e in episodes)


def test_a_persons_teleoperated_demonstration_is_what_the_arm_executed(tmp_path):
    """``run.demonstrator = "person"``: the simulated operator drives whole drawer episodes
    through the spacemouse channel; the stored actions, replayed open loop from the same
    seed, do the task again (they are what was executed, not the idle policy beneath)."""
    import dataclasses

    from mori.envs.fr3_env import Fr3Env
    from mori.learning.demos import load_demos
    from mori.pipeline import config as run_config
    from mori.pipeline.train import _record_demos
    from mori.tasks import make_task

    preset = run_config.load(run_config.preset_path("drawer"))
    with pytest.raises(ConfigError, match="demo_execution_noise"):
        dataclasses.replace(preset.run, demonstrator="person")
    run = dataclasses.replace(
        preset.run, demos=1, demonstrator="person", demo_execution_noise=0.0, seed=3
    )
    out = tmp_path / "demos.npz"
    recorded = _record_demos(dataclasses.replace(preset, run=run), out)
    _, (episode,) = load_demos(out)
    actions = np.stack([s.action for s in episode])
    assert len(episode) > 156  # the person is slower than the expert's 156 steps
    assert np.any(np.abs(actions[:, :6]) > 0.1) and np.any(actions[:, 6] == -1.0)
    assert not any(s.intervened for s in episode)  # a demonstration, not a correction
    env = Fr3Env(make_task("drawer"))
    try:
        # the kept episode is the last attempt's: seeds run from the run's own
        env.reset(seed=(episode_seed := 3 + recorded["attempts"] - 1))
        for action in actions:
            _, _, terminated, _, info = env.step(action)
        assert terminated and info["is_success"], f"seed {episode_seed}"
    finally:
        env.close()
