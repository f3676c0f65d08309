"""The stop's cancel reaches a loop even when an await inside it swallowed the CancelledError (Python 3.11's
asyncio.wait_for does when its inner future completes as the cancel arrives): the service's action loop hung a
shutdown that way (after `landing -> landed`, never exiting)."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import pytest

from companion.adapters.aio import check_cancelled
from companion.config import load_config
from companion.service import Service

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(sys.version_info < (3, 11), reason="Task.cancelling() is Python >= 3.11")


async def _swallowing_loop(check: bool) -> None:
    swallowed = False
    while True:
        if check:
            check_cancelled()
        try:
            await asyncio.sleep(0.01)
        except asyncio.CancelledError:
            if swallowed:
                raise
            swallowed = True  # what wait_for's race does, once


@pytest.mark.parametrize("check", [True, False])
def test_a_loop_that_checks_ends_on_a_swallowed_cancel(check: bool) -> None:
    async def body() -> bool:
        task = asyncio.ensure_future(_swallowing_loop(check))
        await asyncio.sleep(0.05)
        task.cancel()
        await asyncio.sleep(0.1)
        ended = task.done()
        task.cancel()  # for the loop that does not check: a second request ends it
        return ended

    assert asyncio.run(body()) is check


def test_the_services_action_loop_ends_on_a_swallowed_cancel(tmp_path: Path) -> None:
    """GIVEN the service's action loop WHEN its wait for the next action swallows the stop's cancel THEN the loop
    still ends at its next turn."""
    cfg = load_config(ROOT / "examples" / "sim.toml", [f"log.dir={tmp_path}"], check_files_exist=False)
    svc = Service(cfg, environ={})

    async def body() -> bool:
        real_wait_for = asyncio.wait_for
        swallowed: list[bool] = []

        async def swallowing_wait_for(aw: object, timeout: float) -> object:
            try:
                return await real_wait_for(aw, timeout)  # type: ignore[arg-type]
            except asyncio.CancelledError:
                if swallowed:
                    raise
                swallowed.append(True)
                raise TimeoutError from None  # the race, once: the caller sees no cancel

        asyncio.wait_for = swallowing_wait_for  # type: ignore[assignment]
        try:
            task = asyncio.ensure_future(svc._action_loop())
            await asyncio.sleep(0.05)
            task.cancel()
            await asyncio.sleep(1.2)  # past the loop's 0.5 s wait twice
            done = task.done()
            task.cancel()
            return done
        finally:
            asyncio.wait_for = real_wait_for

    assert asyncio.run(body())
