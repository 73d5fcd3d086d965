"""The project's exception hierarchy.

Every error lineslam raises on purpose derives from :class:`LineslamError`; the CLI maps these to
a one-line message and exit code 1. Each package adds its own subclass. Input errors also derive
from :class:`ValueError` so callers that only know the standard library can still catch them.
"""

from __future__ import annotations


class LineslamError(Exception):
    """Base class of every error lineslam raises deliberately."""


class FeatureError(LineslamError, ValueError):
    """Bad input to, or an impossible geometry in, the ``features`` package."""


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (its type's name where it has none)."""
    return " ".join(str(exc).split()) or type(exc).__name__
