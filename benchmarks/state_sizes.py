"""How large a run's state is, part by part, from its layout alone (nothing is trained).

Rebuilds the program of a run directory (its ``config.json``) and sums the bytes of the
train state's leaves without allocating them (``abstract_state``): the replay buffers,
the envs, the agents (parameters, optimiser states, target networks), the rest, and the
two things that can be carried off a machine: the checkpoint without the replay
(``jaxsafe.export``) and the evaluation state (``jaxsafe.export --evaluation-only``).
All runs of the program together; orbax may compress the files a little.

    python benchmarks/state_sizes.py benchmarks/results/table54_random_dense_h200 \\
        --json benchmarks/results/state_sizes_table54.json
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np
from bench_utils import device_info, write_json
from flax import serialization

from jaxsafe import program as program_lib
from jaxsafe.eval_state import evaluation_tree, left_out


def nbytes(tree) -> int:
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def _agent_parts(agent) -> dict[str, int]:
    """Bytes of the agents' parameters, optimiser states and target networks."""
    parts = {"params": 0, "optimiser": 0, "targets": 0}

    def walk(tree, key=""):
        if part := left_out(key):  # the evaluation state's own rule
            parts[part] += nbytes(tree)
        elif isinstance(tree, dict):
            for k, v in tree.items():
                walk(v, k)
        else:
            parts["params"] += nbytes(tree)

    walk(serialization.to_state_dict(agent))
    return parts


def state_sizes(run_dir: str) -> dict:
    config = program_lib.load_run_config(run_dir)
    program = program_lib.build(config, devices=1, check_memory=False)
    state = program.sweep.abstract_state(program.keys, program.hparams)
    parts = {
        "replay": nbytes(state.replay),
        "env": nbytes(state.env),
        **{f"agent_{k}": v for k, v in _agent_parts(state.agent).items()},
    }
    parts["other"] = nbytes(state) - sum(parts.values())
    return {
        "run": os.path.normpath(run_dir),
        "runs_in_program": len(program.runs),
        "bytes": parts,
        "checkpoint_bytes": nbytes(state),
        "export_bytes": nbytes(state.replace(replay=None)),
        "evaluation_state_bytes": nbytes(evaluation_tree(state)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="run directory with config.json")
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()
    result = state_sizes(args.run)
    for name, value in result["bytes"].items():
        print(f"{name:>16}: {value / 1e6:10.1f} MB")
    for name in ("checkpoint_bytes", "export_bytes", "evaluation_state_bytes"):
        print(f"{name:>24}: {result[name] / 1e6:10.1f} MB")
    if args.json:
        write_json(args.json, {**result, **device_info()})


if __name__ == "__main__":
    main()
