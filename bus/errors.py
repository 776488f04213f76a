"""The one base of the errors that carry a ``reason``: a word of the wire's (a drop reason, an
error reply's reason) that callers count or send on, beside the message a person reads; and
:class:`AskFailed`, which the approximator's client raises and the robots' policies catch
(low in the house, so that neither imports the other)."""

from __future__ import annotations


class ReasonError(Exception):
    """An error with a ``reason``; its message is the reason itself if none is given."""

    def __init__(self, reason: str, message: str = "") -> None:
        super().__init__(message or reason)
        self.reason = reason


class AskFailed(ReasonError):
    """A robot's ask of the approximator (``agents.policy.Ask``) got no answer (``reason``:
    timeout, or the service's error reply's reason); the table answers instead."""
