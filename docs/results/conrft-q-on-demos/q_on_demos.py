"""Stage I, then Stage II updates on the demonstrations alone (D_bc = D_rl = D_demo, no
online data, no person): the critic's mean Q on the batch every 100 updates.

    python q_on_demos.py RUN_DIR ALGO ITERATIONS [KEY=VALUE ...]

RUN_DIR gives the task's config and its demos.npz; ALGO is mori or conrft; ITERATIONS is the
Stage I length for either; KEY=VALUE set numbers of the ``[conrft]`` section (e.g.
q_weight_online=0), and deterministic_target=1 takes ConRFT's a' in the TD target from z = 0
instead of a sample.
"""

import dataclasses
import sys
import time
from pathlib import Path

import jax

from mori.learning.learner import MoRILearner
from mori.pipeline.train import load_run, simulated_setup

KEYS = ("q_mean", "q_pi", "critic_loss", "calql_penalty", "bc_loss", "actor_loss")


def main(run: Path, algo: str, iterations: int, conrft: dict[str, float]) -> None:
    deterministic_target = bool(conrft.pop("deterministic_target", 0.0))
    config = load_run(run)
    config = dataclasses.replace(config, run=dataclasses.replace(config.run, human=False))
    with simulated_setup(config, human=False) as env:
        lc = config.learner_config(run)
        lc = dataclasses.replace(
            lc,
            agent=dataclasses.replace(lc.agent, algorithm=algo),
            conrft=dataclasses.replace(lc.conrft, offline_iterations=iterations, **conrft),
            offline_iterations=iterations,
        )
        learner = MoRILearner(env, lc)
        if deterministic_target:
            agent = learner.agent
            agent._next_action = lambda p, f, r: agent.sample(p, f, r, deterministic=True)
        learner.add_demonstration_file(run / "demos.npz")
        t0 = time.time()
        m = learner.pretrain()
        shown = {k: round(v, 3) for k, v in m.items() if k in KEYS}
        print(algo, "stage I", iterations, shown, f"{time.time() - t0:.0f} s", flush=True)
        for k in range(10):
            bc = learner._stacked(learner.buffers.sample_demo, 100)
            rl = learner._stacked(learner.buffers.sample_demo, 100)
            learner.state, m = learner.agent.online_scan(learner.state, bc, rl)
            shown = {key: round(float(v), 3) for key, v in jax.device_get(m).items() if key in KEYS}
            print(algo, "stage II", (k + 1) * 100, shown, flush=True)


if __name__ == "__main__":
    sets = dict(arg.split("=", 1) for arg in sys.argv[4:])
    main(Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), {k: float(v) for k, v in sets.items()})
