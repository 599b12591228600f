"""The one exception type for bad user input.

:class:`InputError` marks a problem with something the user named or wrote: a scenario
file, a method name, a parameter override, a preset, a weights file. The command line
reports it in one line with exit status 2; every other exception is a bug of ours and
keeps its traceback. The specific errors (``ScenarioError``, ``WeightsError``,
``SweepError``) derive from it, and it derives from ``ValueError`` so that callers that
catch ``ValueError`` keep working.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input: the message says what is wrong and how to fix it."""


__all__ = ["InputError"]
