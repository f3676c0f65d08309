"""asyncio helpers the adapters and the service share."""

from __future__ import annotations

import asyncio

__all__ = ["check_cancelled"]


def check_cancelled() -> None:
    """Raise CancelledError if this task has a pending cancel request.

    Python 3.11's asyncio.wait_for (used inside aiomqtt too) can swallow a cancellation that arrives as its inner
    future completes; a loop would then run on and a shutdown would hang. Each loop here checks at every turn.
    """
    task = asyncio.current_task()
    cancelling = getattr(task, "cancelling", None)  # Python >= 3.11
    if cancelling is not None and cancelling():
        raise asyncio.CancelledError
