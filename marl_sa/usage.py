"""The command-line tools' way of saying a bad argument or input: one line on stderr, exit code 2."""

from __future__ import annotations

import argparse
import sys

EXIT_USAGE = 2


class UsageError(Exception):
    """A bad argument or input: reported as one line on stderr, exit code 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but an error is one line on stderr (what was wrong, where to look), exit code 2."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"error: {message} (see {self.prog} --help)\n")


def fail(message: object, code: int) -> int:
    """Say ``error: message`` in one line on stderr; return ``code``, the exit status for the caller to return."""
    print(f"error: {message}", file=sys.stderr)
    return code
