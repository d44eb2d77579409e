"""Sending an e-stop (or its reset) the one way every sender does: several times, so that one
lost datagram cannot lose it, after waiting a moment for the drivers' subscriptions to match."""

from __future__ import annotations

import time
from collections.abc import Callable

from nsblab.bus.messages import EStop
from nsblab.bus.session import Publisher

ESTOP_REPEATS = 5
ESTOP_INTERVAL_S = 0.02
MATCH_WAIT_S = 1.0


def send_estop(
    publisher: Publisher,
    engaged: bool,
    by: str,
    reason: str = "",
    on_sent: Callable[[EStop], None] | None = None,
) -> bool:
    """Publish the e-stop ``ESTOP_REPEATS`` times on ``publisher`` (``on_sent`` is told each);
    False if no subscriber matched within ``MATCH_WAIT_S``."""
    matched = publisher.wait_matching(MATCH_WAIT_S)
    for _ in range(ESTOP_REPEATS):
        message = EStop(engaged=engaged, by=by, stamp=time.time(), reason=reason)
        publisher.put(message)
        if on_sent is not None:
            on_sent(message)
        time.sleep(ESTOP_INTERVAL_S)
    return matched
