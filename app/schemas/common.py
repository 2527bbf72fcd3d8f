"""Schemas shared by every endpoint: the problem+json body."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class Problem(BaseModel):
    """An RFC 9457 problem+json error body."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="URN naming the problem kind, urn:ecoleaf:problem:<code>.")
    title: str = Field(description="HTTP reason phrase of the status.")
    status: int = Field(description="HTTP status code.")
    detail: str = Field(description="Plain-words explanation for the person who sent the request.")
    code: str = Field(description="Stable machine-readable slug, e.g. negative-speed, rate-limited.")
    instance: str | None = Field(None, description="Path of the request that failed.")
    location: str | None = Field(
        None, description="Where in the uploaded file it went wrong (line, frame, column)."
    )
    filename: str | None = Field(None, description="Name of the rejected file.")


PROBLEM_RESPONSES = {
    status: {"model": Problem, "content": {"application/problem+json": {}}, "description": text}
    for status, text in {
        401: "Missing, unknown or revoked bearer token.",
        404: "Not found (or not visible to this caller — another fleet's objects always answer 404).",
        429: "Too many requests for this token; retry after the Retry-After header's seconds.",
    }.items()
}
