"""``python -m tests.signal_probe SIGNAL STEP TRAIN_ARGS...``: ``python -m jaxsafe.train``
that sends itself ``SIGNAL`` (SIGINT, SIGTERM or SIGKILL) right after the chunk that
reaches env step ``STEP``, through the operating system like a user's Ctrl-C, a
scheduler's SIGTERM or an out-of-memory kill -9. Exits with the training's status (or
dies of the signal).
"""

from __future__ import annotations

import os
import signal
import sys

from jaxsafe import train


def main(argv: list[str]) -> int:
    name, step, train_args = argv[0], int(argv[1]), argv[2:]
    signum = signal.Signals[name]

    def send(env_steps, state, record):
        if env_steps == step:
            os.kill(os.getpid(), signum)

    return train.main(train_args, on_chunk=send)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
