"""The one exception tree of cablectl.

Like h11, it separates the two ways a protocol exchange goes wrong: the *peer*
sent something invalid (:class:`RemoteProtocolError`, nothing the caller can fix)
and the *caller* misused an API (:class:`UsageError` and its subclasses).
"""

from __future__ import annotations

from collections.abc import Sequence


class CablectlError(Exception):
    """Root of every exception raised on purpose by cablectl."""


class UsageError(CablectlError, ValueError):
    """The caller misused an API: bad argument, invalid state, bad config."""


class LocalProtocolError(UsageError):
    """We were asked to send something the protocol does not allow."""


class ConfigError(UsageError):
    """A configuration or calibration file is missing, malformed or invalid."""


class RemoteProtocolError(CablectlError):
    """The peer sent bytes or messages that violate the protocol."""


class VersionMismatchError(RemoteProtocolError):
    """The peer speaks a protocol version this build does not support."""

    def __init__(self, ours: int, theirs: int, what: str = "board") -> None:
        super().__init__(
            f"protocol version mismatch: cablectl speaks v{ours}, the {what} speaks v{theirs}; "
            f"update the {'firmware' if what == 'board' else 'host software'} so both match"
        )
        self.ours = ours
        self.theirs = theirs


class ChannelCountMismatchError(RemoteProtocolError):
    """The board has fewer channels than the robot description's cables use on it."""

    def __init__(self, expected: int, reported: int) -> None:
        super().__init__(
            f"the board reports {reported} channels (IDENTIFY.channel_count) but the robot "
            f"description uses {expected} of it (channel {expected - 1}): connect the board the "
            "robot file names, or fix the actuator maps"
        )
        self.expected = expected
        self.reported = reported


class LinkError(CablectlError):
    """The transport to the board failed: port gone, I/O error, no answer."""


class LinkTimeoutError(LinkError, TimeoutError):
    """A bounded wait on the link ran out."""


class KinematicsError(CablectlError):
    """A kinematic computation could not produce a valid answer."""


class InvalidLengthsError(KinematicsError):
    """Cable lengths no valid configuration has: the backbone would stretch, or a limit breaks.

    ``kind`` says which rule: ``"stretch"`` (a segment's implied backbone length is not its
    rest length: inextensible), ``"sections"`` (the lengths differ more than any n-section
    arc allows), ``"bend"`` (over the bend limit), ``"stroke"`` (an actuator outside
    ``[slack_margin, stroke]``). ``segment`` (1 or 2) or ``cable`` (1…6) names where;
    ``details`` carries the figures (SI units, JSON-ready).
    """

    def __init__(
        self,
        message: str,
        *,
        kind: str,
        segment: int | None = None,
        cable: int | None = None,
        details: dict[str, object] | None = None,
    ) -> None:
        super().__init__(message)
        self.kind = kind
        self.segment = segment
        self.cable = cable
        self.details: dict[str, object] = dict(details or {})


class UnreachableError(KinematicsError):
    """A task-space target lies outside the reachable, limit-respecting workspace."""

    def __init__(self, message: str, nearest_position_m: Sequence[float] | None = None) -> None:
        super().__init__(message)
        self.nearest_position_m = None if nearest_position_m is None else tuple(nearest_position_m)


class ApiError(CablectlError):
    """The daemon (or emulator) answered a JSON-RPC request with an error object."""

    def __init__(self, code: int, message: str, data: object = None) -> None:
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.message = message
        self.data = data


class RpcError(ApiError):
    """Raised by a JSON-RPC method handler to answer with a structured error object.

    The server turns it into the response's ``error`` member; a client that receives
    that response raises the plain :class:`ApiError` with the same code, message and data.
    """
