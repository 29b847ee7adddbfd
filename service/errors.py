"""Domain exceptions raised by the pipeline, and their HTTP (RFC 9457 problem+json) mapping.

The pipeline raises these; ``service.routes`` turns them into responses.  Nothing here imports FastAPI,
so the CLI and the benches can use the same exceptions.
"""
from __future__ import annotations


class DiffRegError(Exception):
    """Base class: ``status`` is the HTTP status, ``type_`` the problem type slug, ``title`` a short summary."""

    status: int = 400
    type_: str = "bad-request"
    title: str = "Bad request"

    def __init__(self, detail: str, *, field: str | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.field = field


class BadInput(DiffRegError):
    """The upload or a parameter is malformed or unusable (422)."""

    status = 422
    type_ = "invalid-input"
    title = "Invalid input"


class UnsupportedFormat(BadInput):
    """The file format is not one we read (415 would be pedantic for multipart; 422 is what clients expect)."""

    type_ = "unsupported-format"
    title = "Unsupported point cloud format"


class TooLarge(DiffRegError):
    """Upload bytes or point count above the configured limit (413)."""

    status = 413
    type_ = "payload-too-large"
    title = "Payload too large"


class TooFewPoints(BadInput):
    """Fewer points than the pipeline needs (422)."""

    type_ = "too-few-points"
    title = "Too few points"


class ModelContractError(RuntimeError):
    """The artifacts on disk disagree with their manifest: the service must not become ready."""
