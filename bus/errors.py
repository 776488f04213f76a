"""The one base of the errors that carry a ``reason``: a word of the wire's (a drop reason, an
error reply's reason) that callers count or send on, beside the message a person reads."""

from __future__ import annotations


class ReasonError(Exception):
    """An error with a ``reason``; its message is the reason itself if none is given."""

    def __init__(self, reason: str, message: str = "") -> None:
        super().__init__(message or reason)
        self.reason = reason
