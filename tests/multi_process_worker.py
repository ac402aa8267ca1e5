"""``python -m tests.multi_process_worker TRAIN_ARGS``: one process of a ``jaxsafe.train``
job that can be made to die (``tests/multi_process_check.py``).

With ``JAXSAFE_TEST_DIE_AT=STEPS`` in its environment, the process whose id is
``JAXSAFE_TEST_DIE_PROCESS`` (default 1) fails after the chunk that reaches ``STEPS`` env
steps, i.e. after that chunk's checkpoint is written: with ``JAXSAFE_TEST_DIE_HOW=exit``
(default) it exits at once (``os._exit(9)``, as a killed or crashed host would: no
cleanup), with ``stop`` it stops itself (``SIGSTOP``: a hung host, whose connections stay
open and whose heartbeats end), with ``term`` it sends itself SIGTERM once (as SLURM's time
limit would) and goes on. Otherwise it is ``jaxsafe.train``; the exit status is the CLI's.
"""

from __future__ import annotations

import os
import signal
import sys

import jax

from jaxsafe import distributed, train


def main(argv: list[str]) -> int:
    die_at = int(os.environ.get("JAXSAFE_TEST_DIE_AT", "0"))
    die_process = int(os.environ.get("JAXSAFE_TEST_DIE_PROCESS", "1"))
    how = os.environ.get("JAXSAFE_TEST_DIE_HOW", "exit")
    args = train.parse_args(argv)
    distributed.initialize(args.distributed)
    if args.compilation_cache:
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(args.compilation_cache))

    sent = []

    def on_chunk(env_steps, state, record):
        if die_at and env_steps >= die_at and jax.process_index() == die_process and not sent:
            print(f"process {die_process}: {how} at env step {env_steps}", file=sys.stderr)
            sys.stderr.flush()
            if how == "term":
                sent.append(env_steps)
                os.kill(os.getpid(), signal.SIGTERM)
                return
            if how == "stop":
                os.kill(os.getpid(), signal.SIGSTOP)
            os._exit(9)

    try:
        result = train.run(
            args.config,
            args.out,
            resume=args.resume,
            tensorboard=args.tensorboard,
            progress=args.progress,
            devices=args.devices,
            on_chunk=on_chunk,
        )
    except ValueError as error:
        print(distributed.error_message(error), file=sys.stderr)
        return distributed.exit_status(1)
    except Exception as error:  # several processes: this one stops now, naming the cause
        if not distributed.stop_on_error(error):
            raise
    if result.get("status") == "interrupted":
        code = int(result["exit_status"])
        return code if result.get("agreed") else distributed.exit_status(code)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
