"""The errors of polab's client: one class per kind of failure, each with the server's message."""

from __future__ import annotations


class PolabError(Exception):
    """A request to the server failed.

    ``status`` is the HTTP status (``None`` when no answer came) and ``message`` the server's
    ``{"error": ...}`` text, or what went wrong on the way.
    """

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message if status is None else f"{status}: {message}")
        self.message = message
        self.status = status


class Unreachable(PolabError):
    """No answer came: the server is down, unreachable or too slow."""


class BadRequest(PolabError):
    """400, 413, 415 or 422: the server could not read the request, or it is not valid."""


class Unauthorized(PolabError):
    """401: no token, or one the server does not know, where one is needed."""


class Forbidden(PolabError):
    """403: the token's role may not do this."""


class NotFound(PolabError):
    """404: no such experiment, execution or route (or nothing to draw)."""


class Fenced(PolabError):
    """409: the attempt no longer holds its job's lease, so it may not write."""


class Busy(PolabError):
    """409 to a deletion: a job of the experiment still runs (cancel it and let it end)."""


class Corrupt(PolabError):
    """A download's bytes are not the ones the server holds: their SHA-256 is not the one its
    ``x-polab-sha256`` header names (``status`` is the answer's). Nothing is left on disk."""


class ServerError(PolabError):
    """5xx: the server failed."""


def for_status(status: int, message: str) -> PolabError:
    """The error of an answer with this status and message."""
    kinds: dict[int, type[PolabError]] = {
        401: Unauthorized,
        403: Forbidden,
        404: NotFound,
        409: Fenced,
    }
    if status in kinds:
        return kinds[status](message, status)
    if status >= 500:
        return ServerError(message, status)
    if status >= 400:
        return BadRequest(message, status)
    return PolabError(message, status)
