"""The Stage I failure probe: a policy's action against its own demonstrations' labels."""

import numpy as np
import pytest
from carry import CarryEnv, demonstrator

from mori.learning import demo_fit as fit_module
from mori.learning.demos import record
from mori.learning.learner import LearnerConfig, MoRILearner
from mori.policies.agent import MoRIConfig


def _learner(env) -> MoRILearner:
    cfg = LearnerConfig(
        agent=MoRIConfig(hidden=(32, 32), gate_hidden=(8, 8)),
        gripper_close="high",
        success_key="solved",
        batch_size=128,
        seed=0,
    )
    return MoRILearner(env, cfg)


def test_the_fit_is_the_policys_own_action_step_by_step_and_falls_as_bc_learns(monkeypatch):
    env = CarryEnv()
    episodes, _ = record(env, demonstrator, 6, seed=0, success_key="solved")
    steps = [s for e in episodes for s in e]
    labels = np.stack([s.action for s in steps]).astype(np.float64)
    learner = _learner(env)
    learner.add_demonstrations(
        [
            [learner.transition(s.obs, s.action, s.reward, s.next_obs, s.terminated) for s in e]
            for e in episodes
        ]
    )
    learner.pretrain(1)
    before = fit_module.demo_fit(learner, episodes, force_expert=0)
    learner.pretrain(300)
    # Chunks of 7 states: the batched forward passes are the per-step actions.
    monkeypatch.setattr(fit_module, "CHUNK", 7)
    after = fit_module.demo_fit(learner, episodes, force_expert=0)
    own = np.stack(
        [learner.policy_action(s.obs, deterministic=True, force_expert=0)[0] for s in steps]
    ).astype(np.float64)
    assert after.transitions == len(steps)
    np.testing.assert_allclose(after.rms, np.sqrt(np.mean((own - labels) ** 2, axis=0)), rtol=1e-5)
    np.testing.assert_allclose(after.label_rms, np.sqrt(np.mean(labels**2, axis=0)), rtol=1e-6)
    # The planar step: BC learns it, from about the label's size to well under half of it.
    for dim in (0, 1):
        assert after.rms[dim] < 0.5 * after.label_rms[dim] < before.rms[dim]
    # The gripper's modes (open, hold, close): the label's on half the steps untrained (0.49),
    # on most once trained (0.82).
    assert after.gripper_agreement > before.gripper_agreement + 0.2
    with pytest.raises(ValueError, match="no demonstrated steps"):
        fit_module.demo_fit(learner, [])
