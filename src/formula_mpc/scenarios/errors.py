"""Errors of scenario files and definitions: one line each, naming the source and field."""

from __future__ import annotations

from pydantic import ValidationError
from pydantic_core import PydanticCustomError

from formula_mpc.config.core import describe
from formula_mpc.errors import InputError


class ScenarioError(InputError):
    """An invalid scenario file or definition; the message is one line."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


def invalid(message: str) -> PydanticCustomError:
    """A validation error, raised inside a model validator, whose message is ``message``
    verbatim (field path first)."""
    return PydanticCustomError("scenario_invalid", "{detail}", {"detail": message})


def format_validation_error(exc: ValidationError, source: str) -> str:
    """One line from a pydantic error: source, dotted location and message of the first error.

    Args:
        exc: The validation error.
        source: What was validated, usually the file name (``paper-4.yaml``).

    Returns:
        For example ``paper-4.yaml: robots.2.slot: Field required (+1 more)``.
    """
    errors = exc.errors(include_url=False, include_input=True)
    if not errors:
        return f"{source}: invalid scenario"
    first = errors[0]
    location = ".".join(str(part) for part in first["loc"])
    message = " ".join(str(first["msg"]).split())
    if first["type"] == "finite_number":
        message += f", got {describe(first.get('input'))}"
    line = f"{source}: {location}: {message}" if location else f"{source}: {message}"
    if len(errors) > 1:
        line += f" (+{len(errors) - 1} more)"
    return line
