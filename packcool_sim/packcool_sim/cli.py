"""What every command of packcool shares: a reader of its output that stops reading ends it quietly.

``evaluate ... | head`` closes the pipe after a few lines; Python then raises BrokenPipeError at the next
write (or at exit, flushing stdout) and prints a traceback. Unix tools end silently there with status
128 + SIGPIPE; so do ours (the pattern of Python's signal documentation: SIGPIPE itself is left alone,
so a node's sockets never kill it). A broken pipe that is not stdout's (a worker's) stays an error.
"""

from __future__ import annotations

import functools
import os
import select
import signal
import sys
from typing import Callable, TypeVar

BROKEN_PIPE_STATUS = 128 + signal.SIGPIPE
Main = TypeVar("Main", bound=Callable[..., "int | None"])


def stdout_reader_gone() -> bool:
    """Whether stdout's reader has gone: POLLERR on a pipe whose read end closed, POLLHUP on a closed socket."""
    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0))
    except (OSError, ValueError, AttributeError):     # no stdout, or not a file descriptor
        return False


def quiet_broken_pipe(main: Main) -> Main:
    """``main`` returning BROKEN_PIPE_STATUS, with no traceback, where its stdout's reader went away."""

    @functools.wraps(main)
    def wrapper(*args, **kwargs):
        try:
            try:
                return main(*args, **kwargs)
            finally:
                sys.stdout.flush()         # inside: a write buffered until exit fails here, not at shutdown
        except BrokenPipeError:
            if not stdout_reader_gone():
                raise
            devnull = os.open(os.devnull, os.O_WRONLY)      # the interpreter's own last flush goes nowhere
            os.dup2(devnull, sys.stdout.fileno())
            return BROKEN_PIPE_STATUS

    return wrapper  # type: ignore[return-value]
