"""Who a consumer takes a key from (protocols/sources.py), and how what it refuses reaches the run.

Unit tests on fakes and on zenoh's own log lines; tests/test_attacks.py runs the same checks in real
runs, and against a real router with a real learner-credential session.
"""

from __future__ import annotations

import logging
from types import SimpleNamespace
from typing import Any

from protocols import messages as m
from protocols.keys import Keys
from protocols.node import Node
from protocols.sources import SIM, SIM_OWNERS, Sources, from_owner, refused_by_services
from services.nodes.router import DenialCounter

NS = "apprentice"
SIM_SRC = "sim:10:abcdef"


def _node(answers: dict[str, str]) -> Any:
    """Enough of a Node for Sources: NodeInfo answers (service name -> src) on each name's own key."""
    keys = Keys(NS)

    def query_keyed(wanted: list[str], _cls: type, timeout: float = 1.0) -> list[tuple[str, m.NodeInfo]]:
        out = []
        for name, src in answers.items():
            if keys.node_info(name) in wanted:
                out.append((keys.node_info(name), m.NodeInfo(name=name, pid=1, host="test", src=src)))
        return out

    return SimpleNamespace(keys=keys, log=logging.getLogger("test"), query_keyed=query_keyed, refusals=[])


def test_a_controller_takes_the_clock_only_from_the_sims_session_and_reports_the_rest() -> None:
    node = _node({"sim": SIM_SRC, "rogue": "rogue:2:000001"})
    sources = Sources(node, {"planner": ("planner",), **SIM_OWNERS}, sync=True)
    got: list[int] = []
    on_clock = from_owner(sources, SIM, lambda _k, _h, c: got.append(c.tick))
    key = node.keys.clock
    sim = SimpleNamespace(src=SIM_SRC, seq=0)
    on_clock(key, sim, m.Clock(tick=0, sim_time=0.0, dt=0.1))  # resolved in this thread
    for t in range(5):
        on_clock(key, SimpleNamespace(src="rogue:2:000001", seq=t), m.Clock(tick=100 + t, sim_time=0.0, dt=0.1))
    on_clock(key, SimpleNamespace(src=SIM_SRC, seq=1), m.Clock(tick=1, sim_time=0.1, dt=0.1))
    assert got == [0, 1]  # the first message resolves the owner: not lost
    assert sources.summary() == {key: 5}
    # the node's NodeInfo reports it: Node.refused sums every registered summary
    assert node.refusals == [sources.summary]
    node.refusals.append(lambda: {key: 2, "other/key": 0})
    assert Node.refused(node) == {key: 7}


def test_a_copy_of_the_sims_src_is_told_by_its_sequence_numbers() -> None:
    """--insecure: a rogue copies the sim's src from a clock header. The sim's one publisher of a key
    numbers its messages in order; a copy numbered 0 (or anything not past the last taken) is refused
    and counted as copied. One numbered ahead is taken, and then the sim's own next message shows it."""
    node = _node({"sim": SIM_SRC})
    sources = Sources(node, SIM_OWNERS, sync=True)
    got: list[tuple[int, int]] = []
    on_events = from_owner(sources, SIM, lambda _k, h, _e: got.append((h.seq, 0)))
    key = node.keys.events
    ev = m.Events(tick=0, sim_time=0.0, events=())
    for seq in range(3):
        on_events(key, SimpleNamespace(src=SIM_SRC, seq=seq), ev)
    on_events(key, SimpleNamespace(src=SIM_SRC, seq=0), ev)  # the copier's raw put
    on_events(key, SimpleNamespace(src=SIM_SRC, seq=3), ev)
    assert [s for s, _ in got] == [0, 1, 2, 3]
    assert sources.refused == {(key, f"{SIM_SRC} (copied)"): 1}
    on_events(key, SimpleNamespace(src=SIM_SRC, seq=100), ev)  # a smarter copy, numbered ahead: taken ...
    on_events(key, SimpleNamespace(src=SIM_SRC, seq=4), ev)  # ... and the sim's next one shows it
    assert sources.refused[(key, f"{SIM_SRC} (copied)")] == 2
    sources.resolve()  # the owner's own refusals before it was known are forgiven; a copy's are not
    assert sources.summary() == {key: 2}


def test_a_session_claiming_the_sim_on_another_key_is_not_believed() -> None:
    """A rogue answering ``nodes/rogue`` with a NodeInfo that names itself ``sim`` is not the sim: a
    claim counts only on the owner's own key."""
    keys = Keys(NS)
    node = _node({})
    forged = m.NodeInfo(name="sim", pid=1, host="test", src="rogue:2:000001")
    node.query_keyed = lambda wanted, _cls, timeout=1.0: [(keys.node_info("rogue"), forged)]
    sources = Sources(node, SIM_OWNERS, sync=True)
    assert not sources.accept(SIM, keys.clock, "rogue:2:000001")
    assert sources.src(SIM) is None


def test_refused_by_services_leaves_out_itself_and_those_that_refused_nothing() -> None:
    infos = {
        "expert": m.NodeInfo(name="expert", pid=1, host="h", refused={"ns/sim/clock": 3}),
        "observer": m.NodeInfo(name="observer", pid=2, host="h"),
        "launcher": m.NodeInfo(name="launcher", pid=3, host="h", refused={"ns/sim/events": 9}),
    }
    asked: list[set[str]] = []

    def node_infos(names: set[str], timeout: float) -> list[m.NodeInfo]:
        asked.append(names)
        return [infos[n] for n in sorted(names)]

    node = SimpleNamespace(name="launcher", service_names=lambda timeout: set(infos), node_infos=node_infos)
    assert refused_by_services(node) == {"expert": {"ns/sim/clock": 3}}
    assert asked == [{"expert", "observer"}]  # the asker counts its own refusals itself
    assert refused_by_services(node, {"router"}) == {}  # none of that name alive: nothing asked
    assert len(asked) == 1


# zenoh 1.10's trace of its ACL (target zenoh::net::routing::interceptor::access_control), as a
# router with the generated ACL writes it for a learner-credential session (ANSI colours and all)
ZID = "d315a063d37333089b8c8d3001e443c8"
T = "\x1b[2mzenoh::net::routing::interceptor::access_control\x1b[0m\x1b[2m:\x1b[0m"
LINES = [
    f"\x1b[2m2026-12-24T10:27:40.27Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-1 {T} ACL (ingress): caching permissions for `x`",
    f"2026-12-24T10:27:40.27Z TRACE rx-1 {T} {ZID} on Interface(lo)+Username(learner)+Transport(Tcp)+{ZID} is "
    "unauthorized to Query (ingress) on ns/robots/expert/cmd",
    f"2026-12-24T10:27:40.27Z TRACE rx-1 {T} Using cached result: {ZID} is unauthorized to Put (ingress) on "
    "ns/robots/expert/cmd",
    f"2026-12-24T10:27:40.27Z TRACE rx-1 {T} Using cached result: {ZID} is authorized to Put (ingress) on "
    "ns/robots/learner/cmd",
    f"2026-12-24T10:27:40.27Z TRACE rx-1 {T} Using cached result: {ZID} is unauthorized to Put (egress) on "
    "ns/alive/clock",
    "2026-12-24T10:27:41.00Z ERROR rx-1 zenoh::net::routing::hat::broker::token: Unknown token id=4",
]


def test_the_router_counts_ingress_denials_per_subject_message_and_key(caplog: Any) -> None:
    forwarded: list[bytes] = []
    counter = DenialCounter(logging.getLogger("test.router"), forwarded.append)
    denial = (LINES[2] + "\n").encode()
    data = ("\n".join(LINES) + "\n").encode() + denial * 4
    with caplog.at_level(logging.WARNING):
        for i in range(0, len(data), 37):  # lines cut across reads
            counter.feed(data[i : i + 37])
    assert counter.summary() == {"learner Put (ingress) ns/robots/expert/cmd": 5}
    # the authorized put, the egress denial and the caching listing are not counted; the rest of the
    # log goes on to the router's own log, and the ACL's trace does not
    assert b"".join(forwarded) == (LINES[-1] + "\n").encode()
    assert sum("ACL denied learner: Put on ns/robots/expert/cmd" in r.getMessage() for r in caplog.records) == 1
    # a session whose subject was never listed is named by its zid
    counter.feed(f"{T} Using cached result: ffff is unauthorized to Get (ingress) on ns/sim/control\n".encode())
    assert counter.summary()["ffff Get (ingress) ns/sim/control"] == 1


def test_a_rogue_that_makes_up_a_src_per_message_grows_no_log_and_no_memory(caplog: Any) -> None:
    """A src is header text: on --insecure a rogue may write a new one in every message. Past
    MAX_KEPT distinct (key, src) pairs the rest are counted together and not logged."""
    from protocols.sources import MAX_KEPT, OTHERS

    node = _node({"sim": SIM_SRC})
    sources = Sources(node, SIM_OWNERS, sync=True)
    key = node.keys.clock
    assert sources.accept(SIM, key, SIM_SRC)
    with caplog.at_level(logging.WARNING):
        for i in range(MAX_KEPT + 500):
            sources.accept(SIM, key, f"rogue:{i}:000000")
    assert len(sources.refused) == MAX_KEPT + 1 and sources.refused[(key, OTHERS)] == 500
    assert sources.summary() == {key: MAX_KEPT + 500}
    assert len([r for r in caplog.records if "refused" in r.getMessage()]) == MAX_KEPT


def test_a_mutual_tls_session_is_named_once_by_its_certificate_and_user() -> None:
    counter = DenialCounter(logging.getLogger("test.router"))
    listing = f"{T} {ZID} on Interface(lo)+CertCommonName(learner)+Username(learner)+Transport(Tls)+{ZID} is "
    counter.feed((listing + "unauthorized to Put (ingress) on ns/sim/events\n").encode())
    counter.feed(f"{T} Using cached result: {ZID} is unauthorized to Put (ingress) on ns/sim/events\n".encode())
    assert counter.summary() == {"learner Put (ingress) ns/sim/events": 1}


def test_the_router_is_asked_only_through_a_router() -> None:
    from protocols.sources import router_denials

    asked: list[set[str]] = []
    info = m.NodeInfo(name="router", pid=1, host="h", refused={"learner Put (ingress) ns/sim/events": 4})

    def node(mode: str) -> Any:
        return SimpleNamespace(
            settings=SimpleNamespace(mode=mode), node_infos=lambda n, timeout: asked.append(n) or [info]
        )

    assert router_denials(node("peer")) == {} and asked == []  # --insecure: no router, nothing waited for
    assert router_denials(node("client")) == {"learner Put (ingress) ns/sim/events": 4} and asked == [{"router"}]
