"""Stream protocol and live-event models (docs/api.md "Streaming", "Live leaves")."""

from __future__ import annotations

from pydantic import BaseModel, Field


class StreamAck(BaseModel):
    """The answer to a stored batch."""

    acked: list[tuple[int, int]] = Field(
        description="Inclusive [first_seq, last_seq] ranges of this feeder's sequence numbers that are stored "
        "durably (committed): the batch's new samples and those stored before (a resend). The feeder deletes "
        "them from its spool."
    )
