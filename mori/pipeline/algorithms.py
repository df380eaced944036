"""The algorithms `mori train --algo` runs: one record each, the only place they are defined."""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from mori.errors import ConfigError


@dataclass(frozen=True)
class Algorithm:
    name: str
    summary: str
    agent: str = "mori"
    """The agent that learns (:attr:`mori.policies.agent.MoRIConfig.algorithm`)."""
    gated: bool = True
    """Its policy is MoRI's gated pair of experts (`mori eval --expert` can pick one)."""
    forced_expert: int | None = None
    """The expert that always acts (0: BC, 1: RL); None: the gate chooses, or the agent has
    one policy."""
    agent_changes: Mapping[str, Any] = field(default_factory=lambda: types.MappingProxyType({}))
    """Fields of the agent's configuration this algorithm sets."""
    learner_changes: Mapping[str, Any] = field(default_factory=lambda: types.MappingProxyType({}))
    """Fields of the learner's configuration this algorithm sets."""

    def apply(self, agent_config, learner_config):
        """(agent config, learner config) as this algorithm runs them."""
        agent = dataclasses.replace(agent_config, algorithm=self.agent, **self.agent_changes)
        return agent, dataclasses.replace(learner_config, **self.learner_changes)


def _frozen(**changes: Any) -> Mapping[str, Any]:
    return types.MappingProxyType(changes)


ALGORITHMS: Mapping[str, Algorithm] = types.MappingProxyType(
    {
        a.name: a
        for a in (
            Algorithm("mori", "MoRI: the gate switches between the BC and the RL expert"),
            Algorithm(
                "bc",
                "the BC expert alone (MoRI's, trained as in MoRI)",
                gated=False,
                forced_expert=0,
            ),
            Algorithm(
                "rl",
                "the RL expert alone: SAC with the BC regulariser, no gate",
                gated=False,
                forced_expert=1,
            ),
            Algorithm(
                "mori-noreg",
                "MoRI without the BC regulariser",
                agent_changes=_frozen(bc_regularizer=0.0),
            ),
            Algorithm(
                "conrft",
                "ConRFT: Cal-QL offline, one consistency policy on BC + Q, continuous gripper",
                agent="conrft",
                gated=False,
                learner_changes=_frozen(gripper_index=None),
            ),
            Algorithm(
                "mori-dqn",
                "MoRI with the gripper learned by DQN instead of discrete BC",
                agent_changes=_frozen(gripper_learner="dqn"),
            ),
        )
    }
)
NAMES = tuple(ALGORITHMS)
EXPERTS: Mapping[str, int | None] = types.MappingProxyType({"gate": None, "bc": 0, "rl": 1})
"""`mori eval --expert`: which of a gated run's experts acts (the gate's choice, or one alone)."""


def algorithm(name: str) -> Algorithm:
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ConfigError(f"unknown algo {name!r}; known: {', '.join(NAMES)}") from None
