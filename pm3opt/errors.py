"""The package's error types.

Every problem with user input (files, arrays, settings) raises :class:`InputError`, whose
message names the file, row or field and says what was expected and what came. The
command line prints it as one line and exits with status 2.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input: a file, a table row, a field or an array that breaks the contract."""


class SolverError(RuntimeError):
    """A solver could not produce a result (for example a singular system)."""
