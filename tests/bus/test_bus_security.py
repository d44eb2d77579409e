"""Security from Zenoh itself, through a real router on loopback: user/password
authentication, access control (only the controller may command a robot) and TLS / mTLS."""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from nsblab.bus import Bus, BusError, EStop, Telemetry, WheelCommand, open_session
from nsblab.bus.router import open_router
from nsblab.config import Lab
from nsblab.config.schema import Zenoh

PASSWORDS = {
    "controller": "pw-controller",
    "driver": "pw-driver",
    "vision": "pw-vision",
    "monitor": "pw-monitor",
    "stranger": "pw-stranger",  # authenticates, but no policy names it
}
NOW = 1_700_000_000.0


def lab_acl(lab: str) -> dict[str, Any]:
    """Allow-list for a lab: everyone discovers and receives; only the controller commands."""
    p = f"nsblab/{lab}"
    everyone = ["controller", "driver", "vision", "monitor"]
    discovery = [
        "declare_subscriber",
        "declare_queryable",
        "query",
        "reply",
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ]
    return {
        "default_permission": "deny",
        "rules": [
            {"id": "discover", "permission": "allow", "messages": discovery,
             "key_exprs": [f"{p}/**"], "users": everyone},
            {"id": "deliver", "permission": "allow", "messages": ["put"], "flows": ["egress"],
             "key_exprs": [f"{p}/**"], "users": everyone},
            {"id": "publish", "permission": "allow", "messages": ["put"], "flows": ["ingress"],
             "key_exprs": [f"{p}/vision/**", f"{p}/robot/*/state", f"{p}/controller/**",
                           f"{p}/sim/**"],
             "users": ["controller", "driver", "vision"]},
            {"id": "command", "permission": "allow", "messages": ["put"], "flows": ["ingress"],
             "key_exprs": [f"{p}/robot/*/cmd"], "users": ["controller"]},
            {"id": "estop", "permission": "allow", "messages": ["put"], "flows": ["ingress"],
             "key_exprs": [f"{p}/control/estop"], "users": everyone},
        ],
    }  # fmt: skip


@pytest.fixture
def secure(
    make_lab: Callable[..., Lab], endpoint, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[Lab, str]]:
    """A router with a user dictionary and the lab's ACL; the lab file as clients see it."""
    monkeypatch.delenv("NSBLAB_ZENOH_USER", raising=False)
    monkeypatch.delenv("NSBLAB_ZENOH_PASSWORD", raising=False)
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("".join(f"{u}:{pw}\n" for u, pw in PASSWORDS.items()))
    router_ep = endpoint()
    probe = make_lab()
    lab = make_lab(
        mode="client",
        connect=[router_ep],
        auth={"dictionary_file": str(dictionary)},
        acl=lab_acl(probe.lab),
    )
    router = open_router(lab, listen=[router_ep])
    yield lab, router_ep
    router.close()


def as_user(open_bus: Callable[..., Bus], lab: Lab, user: str, **kw: Any) -> Bus:
    return open_bus(lab, user, user=user, password=PASSWORDS[user], **kw)


def test_client_without_credentials_is_refused(secure: tuple[Lab, str]) -> None:
    """Zenoh rejects the transport during the handshake: a client's open fails at once."""
    _, router_ep = secure
    bare = Zenoh(mode="client", connect=[router_ep])
    with pytest.raises(BusError, match=r"cannot open session: Unable to connect to any of"):
        open_session(bare)


def test_client_with_a_wrong_password_is_refused(secure: tuple[Lab, str], closing) -> None:
    lab, router_ep = secure
    where = re.escape(router_ep)
    with pytest.raises(BusError, match=rf"Unable to connect to any of \[.*{where}"):
        open_session(lab.zenoh, user="controller", password="guess")
    right = closing(open_session(lab.zenoh, user="controller", password=PASSWORDS["controller"]))
    assert len(list(right.info.routers_zid())) == 1


def test_lab_file_without_a_user_is_a_clear_error(secure: tuple[Lab, str]) -> None:
    lab, _ = secure
    with pytest.raises(BusError, match=r"zenoh\.auth: no user/password"):
        open_session(lab.zenoh)


def test_peer_without_credentials_opens_but_is_never_joined(
    secure: tuple[Lab, str], open_bus: Callable[..., Bus], closing, wait_for
) -> None:
    """A peer's open does not fail, but the router refuses its transport: it is alone."""
    lab, router_ep = secure
    controller = as_user(open_bus, lab, "controller")
    intruder = closing(open_session(Zenoh(mode="peer", connect=[router_ep])))
    heard: list[bytes] = []
    intruder.declare_subscriber(controller.keys.everything, lambda s: heard.append(s))
    time.sleep(0.3)  # give any (refused) connection attempt its chance
    assert list(intruder.info.routers_zid()) == []
    assert list(intruder.info.peers_zid()) == []
    publisher = controller.publisher(controller.keys.telemetry, Telemetry)
    assert not publisher.wait_matching(0.3)
    assert heard == []


def _command(seq: int) -> WheelCommand:
    return WheelCommand(robot=1, seq=seq, stamp=NOW, capture_stamp=NOW, left=0.15, right=0.15)


def test_only_the_controller_can_command_a_robot(
    secure: tuple[Lab, str], open_bus: Callable[..., Bus], wait_for
) -> None:
    lab, _ = secure
    driver = as_user(open_bus, lab, "driver")
    monitor = as_user(open_bus, lab, "monitor")
    controller = as_user(open_bus, lab, "controller")
    commands: list[int] = []
    driver.subscribe(driver.keys.cmd_all, WheelCommand, lambda m, k: commands.append(m.seq))
    telemetry: list[int] = []
    monitor.subscribe(monitor.keys.telemetry, Telemetry, lambda m, k: telemetry.append(m.seq))

    # The monitor is connected and authenticated: it receives the controller's telemetry.
    tele = controller.publisher(controller.keys.telemetry, Telemetry)
    assert tele.wait_matching(5.0)
    tele.put(_telemetry(seq=5))
    assert wait_for(lambda: telemetry == [5])

    # Its puts on a command key leave its session without error, and the router drops them.
    forged = monitor.publisher(monitor.keys.cmd(1), WheelCommand)
    assert forged.wait_matching(5.0)  # a subscriber matches: matching is not permission
    for _ in range(5):
        forged.put(_command(seq=666))
        monitor.put(monitor.keys.cmd(1), _command(seq=667))
    genuine = controller.publisher(controller.keys.cmd(1), WheelCommand)
    assert genuine.wait_matching(5.0)
    genuine.put(_command(seq=1))
    assert wait_for(lambda: 1 in commands)
    forged.put(_command(seq=668))
    genuine.put(_command(seq=2))
    assert wait_for(lambda: 2 in commands)
    assert commands == [1, 2]
    assert driver.stats.dropped == {}  # refused at the router, not malformed at the driver


def _telemetry(seq: int) -> Telemetry:
    return Telemetry(
        seq=seq,
        stamp=NOW,
        cycle_s=0.001,
        tasks=["centroid"],
        task_errors=[0.0],
        alpha=[1.0],
        robots=[1],
        velocity_norms=[[0.0]],
        mission="waiting",
    )


def test_anyone_in_the_lab_may_press_estop(
    secure: tuple[Lab, str], open_bus: Callable[..., Bus], wait_for
) -> None:
    lab, _ = secure
    driver = as_user(open_bus, lab, "driver")
    monitor = as_user(open_bus, lab, "monitor")
    stops: list[str] = []
    driver.subscribe(driver.keys.estop, EStop, lambda m, k: stops.append(m.by))
    publisher = monitor.publisher(monitor.keys.estop, EStop)
    assert publisher.wait_matching(5.0)
    publisher.put(EStop(engaged=True, by="monitor", stamp=NOW))
    assert wait_for(lambda: stops == ["monitor"])


def test_authenticated_user_without_a_policy_gets_nothing(
    secure: tuple[Lab, str], open_bus: Callable[..., Bus], wait_for
) -> None:
    """Default deny: a known user no rule names neither sends nor receives anything."""
    lab, _ = secure
    stranger = as_user(open_bus, lab, "stranger")
    controller = as_user(open_bus, lab, "controller")
    driver = as_user(open_bus, lab, "driver")
    seen: list[int] = []
    # (a session hears its own puts locally, so the stranger listens on robot 1, puts on 2)
    stranger.subscribe(stranger.keys.cmd(1), WheelCommand, lambda m, k: seen.append(m.seq))
    commands: list[int] = []
    driver.subscribe(driver.keys.cmd_all, WheelCommand, lambda m, k: commands.append(m.seq))
    stranger.put(stranger.keys.cmd(2), _command(seq=666))
    genuine = controller.publisher(controller.keys.cmd(1), WheelCommand)
    assert genuine.wait_matching(5.0)
    genuine.put(_command(seq=1))
    assert wait_for(lambda: commands == [1])
    time.sleep(0.1)  # the stranger's copy, were it delivered, travels the same hop
    assert seen == []
    assert commands == [1]


# --- TLS ------------------------------------------------------------------------------------


def tls_lab(make_lab: Callable[..., Lab], router_ep: str, pki: dict[str, str], mtls: bool) -> Lab:
    return make_lab(
        mode="client",
        connect=[router_ep],
        tls={
            "root_ca_certificate": pki["ca"],
            "listen_certificate": pki["server"],
            "listen_private_key": pki["server_key"],
            "connect_certificate": pki["client"],
            "connect_private_key": pki["client_key"],
            "enable_mtls": mtls,
        },
    )


@pytest.fixture(params=[False, True], ids=["tls", "mtls"])
def tls_router(
    request: pytest.FixtureRequest, make_lab: Callable[..., Lab], endpoint, pki, closing
) -> tuple[Lab, bool]:
    mtls: bool = request.param
    router_ep = endpoint("tls", "localhost")
    lab = tls_lab(make_lab, router_ep, pki["lab"], mtls)
    closing(open_router(lab, listen=[router_ep]))
    return lab, mtls


def test_tls_clients_exchange_messages_through_the_router(
    tls_router: tuple[Lab, bool], open_bus: Callable[..., Bus], wait_for
) -> None:
    lab, _ = tls_router
    a = open_bus(lab, "vision")
    b = open_bus(lab, "driver")
    stops: list[str] = []
    b.subscribe(b.keys.estop, EStop, lambda m, k: stops.append(m.by))
    publisher = a.publisher(a.keys.estop, EStop)
    assert publisher.wait_matching(5.0)
    publisher.put(EStop(engaged=True, by="over-tls", stamp=NOW))
    assert wait_for(lambda: stops == ["over-tls"])


def test_tls_client_trusting_another_ca_is_refused(tls_router: tuple[Lab, bool], pki) -> None:
    lab, _ = tls_router
    wrong = lab.zenoh.model_copy(
        update={"tls": lab.zenoh.tls.model_copy(update={"root_ca_certificate": pki["other"]["ca"]})}
    )
    with pytest.raises(BusError, match="Unable to connect to any of"):
        open_session(wrong)


def test_plain_tcp_client_cannot_reach_a_tls_router(tls_router: tuple[Lab, bool]) -> None:
    lab, _ = tls_router
    tcp = Zenoh(mode="client", connect=[lab.zenoh.connect[0].replace("tls/", "tcp/", 1)])
    with pytest.raises(BusError, match="Unable to connect to any of"):
        open_session(tcp)


def test_mtls_refuses_clients_without_a_certificate_of_the_lab(
    tls_router: tuple[Lab, bool], pki, closing
) -> None:
    lab, mtls = tls_router
    tls = lab.zenoh.tls
    no_cert = tls.model_copy(update={"connect_certificate": None, "connect_private_key": None})
    foreign = tls.model_copy(
        update={
            "connect_certificate": pki["other"]["client"],
            "connect_private_key": pki["other"]["client_key"],
        }
    )
    for variant in (no_cert, foreign):
        zc = lab.zenoh.model_copy(update={"tls": variant})
        if mtls:
            with pytest.raises(BusError, match="Unable to connect to any of"):
                open_session(zc)
        else:  # plain TLS authenticates the server only: any client that trusts it joins
            session = closing(open_session(zc))
            assert isinstance(session, zenoh.Session)
            assert len(list(session.info.routers_zid())) == 1
