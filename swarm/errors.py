"""The exception tree of zswarm.

ZswarmError
├── ScenarioError      a scenario file or override is invalid (CLI exit status 2)
├── UsageError         options that cannot be honoured here (CLI exit status 2)
└── Rejected           a wire message was refused (counted and dropped, never fatal)
"""

from __future__ import annotations

__all__ = ["Rejected", "ScenarioError", "UsageError", "ZswarmError"]


class ZswarmError(Exception):
    """Base of every zswarm error."""


class ScenarioError(ZswarmError, ValueError):
    """A scenario is invalid. The message is one line naming the file and the field."""


class UsageError(ZswarmError):
    """A command cannot run as asked (e.g. lockstep with robots that cannot be stepped, or a
    missing optional extra). The message is one line saying what to do."""


class Rejected(ZswarmError):
    """A wire payload was refused.

    Attributes:
        reason: a short counter name: ``decode``, ``nonfinite``, ``range``, ``id_mismatch``,
            ``version``, ``shape``; nodes add their own (``unknown_id``, ``bad_key``,
            ``bad_goal``).
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
