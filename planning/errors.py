"""The exceptions that sightlink raises for input a user can correct.

`planning` speaks in its own parameters, never in command-line flags: an error carries the
name of the parameter (and the value, the limit) as fields, and the CLI that called it
words it in its own flags (`groundstation.args.explain`). The message of every error is
still one line a user can act on, for callers that print it as it is.
"""

from __future__ import annotations


class SightlinkError(ValueError):
    """Bad input: a broken map, a point outside free space, a non-finite number, ...

    The message is one line a user can act on; CLIs print it and exit with status 2.
    """


class BadParameter(SightlinkError):
    """A parameter out of its domain: `name` must satisfy `requirement`, got `value`."""

    def __init__(self, name: str, value: object, requirement: str):
        self.name, self.value, self.requirement = name, value, requirement
        super().__init__(f"{name} must be {requirement}, got {value!r}")


class TooLarge(SightlinkError):
    """Work refused before it starts because it would exceed a limit.

    `quantity` is what was estimated ("memory", "grid nodes", "iterations", ...), `estimate`
    and `limit` are in `unit`; `parameter` names the planning parameter that lifts the limit
    (for example ``max_nodes``), and `hint` says what else would help (a coarser grid, ...).
    """

    def __init__(self, quantity: str, estimate: float, limit: float, unit: str = "",
                 parameter: str | None = None, hint: str | None = None):
        self.quantity, self.estimate, self.limit, self.unit = quantity, estimate, limit, unit
        self.parameter, self.hint = parameter, hint
        u = f" {unit}" if unit else ""
        msg = f"{quantity} would be {estimate:.4g}{u}, over the limit of {limit:.4g}{u}"
        if hint:
            msg += f"; {hint}"
        if parameter:
            msg += f" (raise {parameter} to allow it)"
        super().__init__(msg)
