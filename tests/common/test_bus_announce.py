"""`Bus(announce=False)` holds the liveliness token until `announce()` (what `pf up` waits on)."""

from __future__ import annotations

from services.common.bus import Bus
from tests.conftest import peer_settings, wait_until


def test_the_token_waits_for_announce(bus_pair, endpoint):
    server, client = bus_pair
    with Bus.open(peer_settings(connect=endpoint), "late", "one", announce=False) as late:
        assert wait_until(lambda: "pf/alive/test/client" in server.alive(), 5)
        assert not late.announced and not any("late/one" in k for k in server.alive(timeout=0.5))
        late.announce()
        late.announce()  # once only
        assert late.announced
        assert wait_until(lambda: "pf/alive/late/one" in server.alive(), 5)
    assert wait_until(lambda: "pf/alive/late/one" not in server.alive(), 5)
