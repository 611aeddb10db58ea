"""Receipts through a router with access control (the soak's and a multi-host study's setup).

A robot asks every collector at once (`collector/*/receipt/ROBOT`). A collector replied on the
query's own key, wildcard and all, and the router, which lets a collector reply only on its own
`collector/NAME/receipt/**`, dropped every reply: a robot met no collector, so it never forgot
what they held (the 32-robot soak's learners grew by ~1.8 KB per label, docs/deploy.md section
9) and, done, waited for none. Now a queryable replies on its own chunk where the asker named
a wildcard (`services.bus.bus.reply_key`).
"""

from __future__ import annotations

from schemas.messages import Receipt, ReceiptRequest
from services.bus import Bus
from services.bus.bus import reply_key
from services.learner.service import BusEvents
from tests.helpers import wait_for
from tests.test_security import Deployment, _buses
from tests.test_security import deployment as deployment  # the TLS router with access control

ROBOT = "r-0"


def test_a_reply_names_the_queryables_own_chunks_where_the_asker_named_a_wildcard() -> None:
    served, asked = "amps/s/collector/recorder/receipt/*", "amps/s/collector/*/receipt/r-0"
    assert reply_key(served, asked) == "amps/s/collector/recorder/receipt/r-0"
    assert reply_key("amps/s/sim/*/step", "amps/s/sim/r-0/step") == "amps/s/sim/r-0/step"
    assert reply_key("amps/s/a/**", "amps/s/a/*/b") == "amps/s/a/*/b"  # no shape to match


def serve_receipts(collector: Bus) -> None:
    def receipt(request: ReceiptRequest, _key: str) -> Receipt:
        return Receipt(collector=collector.name, robot=request.robot, episodes=[0])

    collector.serve(collector.keys.receipt(collector.name, "*"), ReceiptRequest, receipt)


def test_a_robot_gets_every_collectors_receipt_through_a_router_with_access_control(
    deployment: Deployment,
) -> None:
    d = deployment
    robot = d.bus("robot-a", f"robot.{ROBOT}", "learner", ROBOT)
    launcher = d.bus("lab", "launcher.launcher", "launcher", "launcher")  # the collector here
    with _buses(robot, launcher):
        serve_receipts(launcher)
        events = BusEvents(robot, ROBOT)

        def met() -> bool:
            events.note_collectors()
            return events.collectors == {"launcher"}

        assert wait_for(met, timeout=30, every=0.5), "the robot met no collector"
        assert set(events.receipts()) == {"launcher"}
