"""The one way every command-line entry point reports bad input.

    if __name__ == "__main__":
        sys.exit(cli.run(main))

`run` calls ``main(argv)`` and returns its exit code (an int it returns, else 0). Input the user can fix
(an `InputError`, or a FileNotFoundError / NotADirectoryError / FileExistsError, which in cast_jax always
name a path the user gave: a checkpoint folder, a config file, a non-empty output folder) is printed as
``error: <message>`` on stderr with exit code 2 and no traceback; a message of several lines continues
on the lines after. Ctrl-C exits 130 with one short line. Anything else is a bug and keeps its traceback.

Run as the process's entry point (``argv`` None, `main` defined in ``__main__``), it first restarts the process
once with huge pages for large allocations where that helps (cast_jax/hugepages.py: a third of a CPU training
step is page faults otherwise).

``CAST_JAX_DEBUG=1`` in the environment, or ``--debug`` anywhere on the command line (removed before
`main` sees the arguments), re-raises user errors and Ctrl-C so that their traceback shows too.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence

from cast_jax import hugepages
from cast_jax.errors import InputError

DEBUG_ENV = "CAST_JAX_DEBUG"
DEBUG_FLAG = "--debug"
INPUT_ERROR_EXIT = 2  # what argparse uses for a bad command line
INTERRUPTED_EXIT = 130  # 128 + SIGINT, as shells report it
USER_ERRORS = (InputError, FileNotFoundError, NotADirectoryError, FileExistsError)


class UsageError(InputError, ValueError):
    """A command-line argument that the entry point parses itself (without argparse) is unknown or malformed."""


def debug_requested(argv: Sequence[str]) -> bool:
    return os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false") or DEBUG_FLAG in argv


def error_message(error: BaseException) -> str:
    """The error's own text, or its type name when it has none (an empty line would say nothing)."""
    return str(error) or type(error).__name__


def run(main: Callable[[list[str]], object], argv: Sequence[str] | None = None) -> int:
    """Calls ``main(argv)`` (default: ``sys.argv[1:]``) and returns the process exit code.

    `main` returns its exit code; None or any other value (evaluate's results) means success.
    """
    if argv is None and getattr(main, "__module__", None) == "__main__":
        hugepages.reexec_if_needed()
    args = list(sys.argv[1:] if argv is None else argv)
    debug = debug_requested(args)
    args = [a for a in args if a != DEBUG_FLAG]
    try:
        code = main(args)
    except USER_ERRORS as e:
        if debug:
            raise
        print(f"error: {error_message(e)}", file=sys.stderr)
        return INPUT_ERROR_EXIT
    except KeyboardInterrupt:
        if debug:
            raise
        print("interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT
    return code if isinstance(code, int) else 0
