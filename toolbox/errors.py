"""Exceptions of the toolbox (built-in subclasses, as python-control does)."""
from __future__ import annotations


class UsageError(ValueError):
    """Bad input from a user: printed as a message by the CLI, exit code 2."""

    def __init__(self, problems):
        if isinstance(problems, str):
            problems = [problems]
        self.problems = list(problems)
        super().__init__("\n  - ".join(["invalid input:", *self.problems]) if len(self.problems) > 1 else self.problems[0])


def unknown_name(kind: str, name: str, valid) -> UsageError:
    return UsageError(f"unknown {kind} {name!r}; valid: {', '.join(sorted(valid))}")
