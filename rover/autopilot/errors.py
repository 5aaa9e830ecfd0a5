"""Typed failures of the autopilot link: each says what the autopilot did not do."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mav


def enum_name(enum: str, value: int) -> str:
    """'MAV_CMD_DO_SET_MODE' for (MAV_CMD, 176); 'MAV_CMD(9999)' for a number not in the dialect."""
    entry = mav.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else f"{enum}({value})"


class AutopilotError(Exception):
    """Something the autopilot did not do."""


class AutopilotTimeout(AutopilotError):
    """No answer (ack, heartbeat, state, parameter) within the timeout."""

    def __init__(self, what: str, timeout: float):
        super().__init__(f"timed out after {timeout:g} s waiting for {what}")
        self.what = what
        self.timeout = timeout


class CommandRejected(AutopilotError):
    """COMMAND_ACK with a result other than MAV_RESULT_ACCEPTED; `text` is the autopilot's
    STATUSTEXT that came with it (e.g. "Arm: Need Position Estimate")."""

    def __init__(self, command: int, result: int, text: str = ""):
        self.command = command
        self.result = result
        self.text = text
        msg = f"{self.command_name} rejected: {self.result_name}"
        super().__init__(msg + (f" ({text})" if text else ""))

    @property
    def command_name(self) -> str:
        return enum_name("MAV_CMD", self.command)

    @property
    def result_name(self) -> str:
        return enum_name("MAV_RESULT", self.result)


class MissionUploadFailed(AutopilotError):
    """A mission or fence transfer was refused or did not complete."""

    def __init__(self, reason: str, seq: int | None = None):
        super().__init__(f"mission upload failed: {reason}" + ("" if seq is None else f" (item {seq})"))
        self.reason = reason
        self.seq = seq


class LinkDown(AutopilotError):
    """There is no open link to send on (it is being reopened)."""


class Cancelled(AutopilotError):
    """The command belongs to a `Ticket` that was cancelled: it was not sent."""


__all__ = ["AutopilotError", "AutopilotTimeout", "CommandRejected", "MissionUploadFailed", "LinkDown",
           "Cancelled", "enum_name"]
