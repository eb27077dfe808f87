"""One exception tree for every device link (robot, table, probe).

``LinkError`` is the root, so a caller can catch any link failure with one clause;
``LinkTimeout`` is also a built-in ``TimeoutError`` so generic timeout handling
(``asyncio.timeout``, ``except TimeoutError``) catches it too.
"""

from __future__ import annotations

__all__ = ["LinkDown", "LinkError", "LinkTimeout", "ProtocolError"]


class LinkError(Exception):
    """Root of every error raised by a device link."""


# The names are the links' contract (shared with the table and probe links), hence N818.
class LinkTimeout(LinkError, TimeoutError):  # noqa: N818
    """The peer did not answer within the link's timeout (s)."""


class LinkDown(LinkError):  # noqa: N818
    """The link is not connected (never was, lost, or refused); retry after reconnect."""


class ProtocolError(LinkError):
    """The peer sent something the protocol does not allow: bad framing, bad JSON, a wrong
    field, a checksum mismatch or a mismatching major version."""
