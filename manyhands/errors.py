"""The one error type for bad input: a file, a flag or a client's message that cannot be used.

Raise :class:`UserError` where the input is checked, with a message that names the
input and says what was expected. The CLI prints it as one line (``manyhands:
error: ...``) and exits with status 2; any other exception is a bug and keeps its
traceback. ``UserError`` is a ``ValueError`` so that library callers that catch
``ValueError`` keep working.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input from a file, a command line or a client, explained in one line."""


class UnknownNameError(UserError, KeyError):
    """A name (hand, object, env) that is not registered; also a ``KeyError`` for lookups."""

    def __str__(self) -> str:
        # KeyError would print the message in quotes.
        return str(self.args[0]) if self.args else "unknown name"
