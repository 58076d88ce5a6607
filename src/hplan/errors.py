"""The errors hplan reports to a user: one line that names the thing and what to do, and an exit code; and
the warnings it gives while a run goes on."""

from __future__ import annotations


class HplanError(Exception):
    """Bad input or a failed run; the CLI prints the message and exits with `exit_code`."""

    exit_code = 1


class UsageError(HplanError):
    """The user's input is wrong (missing data, unknown split, invalid config): exit code 2."""

    exit_code = 2


class DataError(UsageError):
    """An ALFRED file is missing or malformed."""

    def __init__(self, path: object, problem: str, fix: str = "run `hplan data check` to list every problem"):
        self.path = str(path)
        self.problem = problem
        self.fix = fix
        super().__init__(f"{self.path}: {problem} ({fix})")

    def __reduce__(self) -> tuple:
        """Rebuilt whole in another process: a sweep's job raises it in a joblib worker."""
        return (type(self), (self.path, self.problem, self.fix))


class RunFailed(HplanError):
    """A run went through but has nothing to show (every episode errored): what it recorded is kept, exit 1."""


class Interrupted(HplanError):
    """The user stopped a run (Ctrl-C); what is done is kept and the same command resumes."""

    exit_code = 130


class HplanWarning(UserWarning):
    """Something hplan repaired or left out while the run goes on (a torn last line it dropped, say): the CLI
    shows it as one line, `warning: ...`, not as Python's file, line and source."""
