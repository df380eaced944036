"""`mori train` configuration: TOML presets in ``configs/``, overridable from the command line.

A preset has the sections ``[run]`` (:class:`RunSection`), ``[learner]``
(:class:`mori.learning.learner.LearnerSettings`), ``[agent]``
(:class:`mori.policies.agent.MoRIConfig`), ``[conrft]``
(:class:`mori.policies.conrft.ConRFTConfig`, the baseline's own numbers), ``[human]``
(:class:`mori.hil.sim_human.SimulatedHumanConfig`), ``[intervention]``
(:class:`mori.hil.intervention.InterventionConfig`) and ``[encoder]``
(:class:`mori.policies.frame_encoder.FrameEncoderConfig`, read with ``run.obs = "vision"``).
An unknown section or key is an error naming it. TOML has no null: ``"none"`` stands for
Python's None where a field allows it.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import tomli_w

from mori.errors import ConfigError
from mori.hil.intervention import InterventionConfig
from mori.hil.sim_human import SimulatedHumanConfig
from mori.learning.learner import LearnerConfig, LearnerSettings
from mori.pipeline.algorithms import Algorithm, algorithm
from mori.policies.agent import MoRIConfig
from mori.policies.conrft import ConRFTConfig
from mori.policies.frame_encoder import FrameEncoderConfig

OBSERVATIONS = ("state", "vision")
ENCODER_FILE = "encoder.msgpack"
"""A vision run's frame encoder, in its run folder."""


DEMONSTRATORS = ("expert", "person")
""":attr:`RunSection.demonstrator`."""


@dataclass(frozen=True)
class RunSection:
    task: str = "drawer"
    algo: str = "mori"
    """One of :data:`mori.pipeline.algorithms.ALGORITHMS` (mori, bc, rl, mori-noreg, conrft,
    mori-dqn)."""
    seed: int = 0
    arm: str = "sim"
    """sim: the in-process simulation; zenoh://HOST:PORT/NAME: an arm node (`mori node`)."""
    demos: int = 20
    """Demonstrations recorded into D_demo before Stage I."""
    demonstrator: str = "expert"
    """Who records them: ``expert``, the task's scripted expert; ``person``, the simulated
    person of ``[human]`` teleoperating whole episodes through the spacemouse channel (as the
    paper's 20 demonstrations were a person's), so that D_demo holds the same hand as the
    corrections Stage II adds to it. The noise settings below are the expert's."""
    demos_file: str = ""
    """A :mod:`mori.learning.demos` file to use as D_demo instead of recording scripted ones."""
    demo_noise: float = 0.0
    """Std of noise on the expert's recorded actions (its labels), in action units."""
    demo_execution_noise: float = 0.0
    """Std of correlated noise on what the expert executes while its clean action is recorded
    (DART): demonstrations of recovering from a learned policy's kind of error."""
    demo_attempts: int = 0
    """Scripted episodes the recording may try to get ``demos`` successful ones (a disturbed
    expert fails some); 0: three times ``demos``."""
    env_steps: int = 20_000
    """Stage II environment steps (whole episodes)."""
    eval_every: int = 5_000
    """Environment steps between evaluations during Stage II."""
    eval_episodes: int = 10
    final_eval_episodes: int = 20
    keep_eval_policies: bool = True
    """Keep the parameters each periodic evaluation judged (``policies/step-N.msgpack``, about
    1.7 MB each for a state run, no optimiser state or buffers), so that `mori eval RUN --at N`
    re-evaluates or probes the policy of any evaluation, not only the last checkpoint's."""
    human: bool = True
    """The simulated human intervenes through Zenoh during Stage II."""
    spacemouse_port: int = 0
    """0: the simulated human (if ``human``); N: no simulated human, a real `mori spacemouse`
    node listening on tcp/127.0.0.1:N intervenes instead."""
    zenoh_config: str = ""
    """A Zenoh JSON5 file for the environment's session (a spacemouse on another machine)."""
    max_episode_steps: int | None = None
    """Truncate Stage II and evaluation episodes here instead of at the task's own step limit
    (quick looks, tests); scripted demonstrations are still recorded at the task's own."""
    log_episodes: bool = True
    """One MCAP log per Stage II episode under the run's logs/."""
    runs_dir: str = "runs"
    obs: str = "state"
    """state: the robot's state and the task's privileged object state (simulation only);
    vision: the robot's own state (TCP pose and velocity, gripper width, wrench) and the
    ``cameras``' frames, no object state, as on a real arm (docs/vision.md)."""
    cameras: tuple[str, ...] = ("wrist", "side", "overview")
    """With ``obs = "vision"``: the cameras rendered (:data:`mori.envs.fr3_env.CAMERAS`)."""
    encoder_episodes: int = 20
    """With ``obs = "vision"``: scripted episodes rendered to pre-train the frame encoder (and a
    quarter as many more, held out, that its probe scores)."""

    def __post_init__(self) -> None:
        algorithm(self.algo)  # an unknown name is an error naming the known ones
        if self.obs not in OBSERVATIONS:
            raise ConfigError(f"run.obs must be one of {', '.join(OBSERVATIONS)}, got {self.obs!r}")
        from mori.envs.fr3_env import CAMERAS

        unknown = sorted(set(self.cameras) - set(CAMERAS))
        if unknown or (self.obs == "vision" and not self.cameras):
            raise ConfigError(
                f"run.cameras must name some of {', '.join(CAMERAS)}, got {list(self.cameras)}"
            )
        if self.encoder_episodes < 2:
            raise ConfigError("run.encoder_episodes must be >= 2")
        if self.demo_attempts and self.demo_attempts < self.demos:
            raise ConfigError(
                f"run.demo_attempts ({self.demo_attempts}) must be 0 or at least run.demos "
                f"({self.demos})"
            )
        if self.demos < 1 or self.env_steps < 0 or self.eval_every < 1:
            raise ConfigError("demos >= 1, env_steps >= 0 and eval_every >= 1 are required")
        if self.demonstrator not in DEMONSTRATORS:
            raise ConfigError(
                f"run.demonstrator must be one of {', '.join(DEMONSTRATORS)}, "
                f"got {self.demonstrator!r}"
            )
        if self.demonstrator == "person" and (self.demo_noise or self.demo_execution_noise):
            raise ConfigError(
                "run.demo_noise and run.demo_execution_noise disturb the scripted expert; "
                "set them to 0 with run.demonstrator = 'person' (the person's hand has its own)"
            )
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ConfigError("max_episode_steps must be >= 1 or none")
        if self.eval_episodes < 1 or self.final_eval_episodes < 1:
            raise ConfigError("eval_episodes and final_eval_episodes must be >= 1")


@dataclass(frozen=True)
class TrainConfig:
    run: RunSection = field(default_factory=RunSection)
    learner: LearnerSettings = field(default_factory=LearnerSettings)
    agent: MoRIConfig = field(default_factory=MoRIConfig)
    conrft: ConRFTConfig = field(default_factory=ConRFTConfig)
    human: SimulatedHumanConfig = field(default_factory=SimulatedHumanConfig)
    intervention: InterventionConfig = field(default_factory=InterventionConfig)
    encoder: FrameEncoderConfig = field(default_factory=FrameEncoderConfig)

    @property
    def algorithm(self) -> Algorithm:
        return algorithm(self.run.algo)

    @property
    def vision(self) -> bool:
        return self.run.obs == "vision"

    def env_options(self) -> dict[str, Any]:
        """:class:`mori.envs.fr3_env.Fr3Env`'s observation arguments for ``run.obs``."""
        if not self.vision:
            return {}
        return {
            "cameras": self.run.cameras,
            "image_size": self.encoder.image_size,
            "privileged": False,
        }

    @classmethod
    def of_obs(cls, obs: str) -> TrainConfig:
        """The default configuration with ``run.obs = obs`` (checked: a bad name is an error
        naming the known ones); benches and tools build their environment from it."""
        return cls(run=RunSection(obs=obs))

    def learner_config(self, run_dir: Path | None = None) -> LearnerConfig:
        """The learner's configuration as the run's algorithm runs it (its record's changes
        to the agent and the learner), with the run's seed; a vision run's frame encoder is
        the one in ``run_dir`` unless ``learner.frame_encoder`` names another."""
        agent, learner = self.algorithm.apply(self.agent, self.learner)
        if self.vision and not learner.frame_encoder:
            if run_dir is None:
                raise ConfigError("a vision run's learner needs its run folder (its encoder)")
            learner = dataclasses.replace(learner, frame_encoder=str(Path(run_dir) / ENCODER_FILE))
        return LearnerConfig.of(learner, agent, self.run.seed, self.conrft)

    def scaled(self, budget: float) -> TrainConfig:
        """The same run at ``budget`` (0, 1] of its data and compute, for a quick look."""
        if not 0.0 < budget <= 1.0:
            raise ConfigError(f"--budget must be in (0, 1], got {budget}")
        r, lr = self.run, self.learner
        return dataclasses.replace(
            self,
            run=dataclasses.replace(
                r,
                demos=max(5, round(r.demos * budget)),
                env_steps=round(r.env_steps * budget),
                eval_every=max(1, round(r.eval_every * budget)),
                eval_episodes=max(2, round(r.eval_episodes * budget)),
                final_eval_episodes=max(3, round(r.final_eval_episodes * budget)),
            ),
            learner=dataclasses.replace(
                lr, offline_iterations=max(10, round(lr.offline_iterations * budget))
            ),
            conrft=dataclasses.replace(
                self.conrft,
                offline_iterations=self.conrft.offline_iterations
                and max(10, round(self.conrft.offline_iterations * budget)),
            ),
        )


def identity(config: TrainConfig) -> TrainConfig:
    """What makes two configs the same run: all of it except where the run folder is kept and,
    for an algorithm other than conrft, the ``[conrft]`` section (a change to the baseline is
    not a change to the other runs)."""
    conrft = config.conrft if config.algorithm.agent == "conrft" else ConRFTConfig()
    run = dataclasses.replace(config.run, runs_dir="")
    return dataclasses.replace(config, run=run, conrft=conrft)


OLD_CONRFT_KEYS = {
    "conrft_bc_weight_offline": "bc_weight_offline",
    "conrft_q_weight_offline": "q_weight_offline",
    "conrft_bc_weight_online": "bc_weight_online",
    "conrft_q_weight_online": "q_weight_online",
    "calql_alpha": "calql_alpha",
    "conrft_k_min": "k_min",
    "conrft_k_max": "k_max",
    "conrft_bc_weighting": "bc_weighting",
    "conrft_levels": "levels",
}
"""Where ConRFT's keys went when they left ``[agent]`` for ``[conrft]`` (saved runs)."""


SECTIONS = {f.name: f for f in dataclasses.fields(TrainConfig)}


def _section_type(name: str) -> type:
    return {
        "run": RunSection,
        "learner": LearnerSettings,
        "agent": MoRIConfig,
        "conrft": ConRFTConfig,
        "human": SimulatedHumanConfig,
        "intervention": InterventionConfig,
        "encoder": FrameEncoderConfig,
    }[name]


def _coerce(cls: type, key: str, value: Any, where: str) -> Any:
    hints = typing.get_type_hints(cls)
    hint = hints[key]
    optional = isinstance(hint, types.UnionType) and type(None) in hint.__args__
    if value == "none" and optional:
        return None
    origin = typing.get_origin(hint)
    if origin is tuple or (optional and any(typing.get_origin(a) is tuple for a in hint.__args__)):
        if not isinstance(value, list):
            raise ConfigError(f"{where}.{key} must be a list, got {value!r}")
        return tuple(value)
    if hint is float or (optional and float in hint.__args__):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}.{key} must be a number, got {value!r}")
        return float(value)
    if hint is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ConfigError(f"{where}.{key} must be an integer, got {value!r}")
    if hint is bool and not isinstance(value, bool):
        raise ConfigError(f"{where}.{key} must be true or false, got {value!r}")
    if hint is str and not isinstance(value, str):
        raise ConfigError(f"{where}.{key} must be a string, got {value!r}")
    return value


def apply(config: TrainConfig, data: dict[str, Any], where: str = "config") -> TrainConfig:
    """``config`` with the sections and keys of ``data`` replaced; unknown ones are errors."""
    return _replaced(config, _checked(data, where))


def _replaced(config: TrainConfig, checked: dict[str, dict[str, Any]]) -> TrainConfig:
    """``config`` with the checked values of each section replaced (each section once)."""
    updates = {sec: dataclasses.replace(getattr(config, sec), **v) for sec, v in checked.items()}
    return dataclasses.replace(config, **updates)


def _checked(data: dict[str, Any], where: str) -> dict[str, dict[str, Any]]:
    """``data``'s values by section, coerced to their fields' types; an unknown section or key
    is an error that names ``where``."""
    out = {}
    for section, values in data.items():
        if section not in SECTIONS:
            raise ConfigError(
                f"unknown section [{section}] in {where}; known: {', '.join(SECTIONS)}"
            )
        if not isinstance(values, dict):
            raise ConfigError(f"[{section}] in {where} must be a table")
        cls = _section_type(section)
        known = {f.name for f in dataclasses.fields(cls)}
        for key in values:
            if key not in known:
                raise ConfigError(
                    f"unknown key {section}.{key} in {where}; known: {', '.join(sorted(known))}"
                )
        out[section] = {k: _coerce(cls, k, v, section) for k, v in values.items()}
    return out


def preset_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.exists():
        return p
    packaged = resources.files("mori.configs") / f"{name_or_path}.toml"
    if packaged.is_file():
        return Path(str(packaged))
    names = sorted(
        q.name[:-5] for q in resources.files("mori.configs").iterdir() if q.name.endswith(".toml")
    )
    raise ConfigError(f"no preset {name_or_path!r}: not a .toml file, and not one of {names}")


def preset_for(preset: str | None, task: str | None) -> Path:
    """The preset a command starts from: the one named, else the task's own (its budget, demos
    and Stage I length), else the drawer's."""
    if preset is not None:
        return preset_path(preset)
    if task is not None and (resources.files("mori.configs") / f"{task}.toml").is_file():
        return preset_path(task)
    return preset_path("drawer")


def load(path: Path, base: TrainConfig | None = None) -> TrainConfig:
    try:
        data = tomllib.loads(Path(path).read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}): not a TOML file") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read ({exc.strerror or exc})") from exc
    agent = data.get("agent")
    if isinstance(agent, dict) and any(k in agent for k in OLD_CONRFT_KEYS):
        # Saved before ConRFT had its own section.
        conrft = data.setdefault("conrft", {})
        for old, new in OLD_CONRFT_KEYS.items():
            if old in agent:
                conrft[new] = agent.pop(old)
    conrft = data.get("conrft")
    saved = {f.name for f in dataclasses.fields(ConRFTConfig)} - {"offline_iterations"}
    if isinstance(conrft, dict) and saved <= conrft.keys() and "offline_iterations" not in conrft:
        # A run saved before ConRFT had its own Stage I length pre-trained for the learner's.
        conrft["offline_iterations"] = 0
    human = data.get("human")
    if isinstance(human, dict) and "model" not in human:
        # Saved before the human had models: that run's person was the oracle.
        human["model"] = "oracle"
    return apply(base or TrainConfig(), data, where=str(path))


def parse_override(text: str) -> dict[str, Any]:
    """``section.key=value`` (value in TOML syntax; bare words are strings) as a nested dict."""
    name, sep, value = text.partition("=")
    section, dot, key = name.strip().partition(".")
    if not sep or not dot or not key:
        raise ConfigError(f"--set needs section.key=value, got {text!r}")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return {section: {key: parsed}}


def apply_overrides(config: TrainConfig, texts: list[str] | None) -> TrainConfig:
    """``config`` with the ``--set section.key=value`` of ``texts`` applied together (of two
    for one key the later wins): settings that must agree with each other (a demonstrator and
    the noise it allows) may come in any order. Each names itself in an error of its own."""
    merged: dict[str, dict[str, Any]] = {}
    for text in texts or []:
        for section, values in _checked(parse_override(text), f"--set {text}").items():
            merged.setdefault(section, {}).update(values)
    return _replaced(config, merged)


def to_dict(config: TrainConfig) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for section in SECTIONS:
        value = getattr(config, section)
        out[section] = {
            f.name: "none" if getattr(value, f.name) is None else _toml(getattr(value, f.name))
            for f in dataclasses.fields(value)
        }
    return out


def _toml(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def save(config: TrainConfig, path: Path) -> None:
    Path(path).write_text(tomli_w.dumps(to_dict(config)))
