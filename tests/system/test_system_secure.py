"""The lab as clients of a real ``nsblab router`` over TLS, with user/password authentication
and access control: the mission runs as in peer mode, a session without credentials cannot
join, and an authenticated user that is not the controller cannot move a robot."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from nsblab.bus.connection import BusError, open_session
from nsblab.bus.messages import WheelCommand
from nsblab.system.lab import EmulatedLab
from tests.support.probe import SHORT_MISSION, Observer, wait_until

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

NODES = ("emulator", "vision", "controller", "driver")
USERS = {kind: f"pw-{kind}" for kind in (*NODES, "monitor")}


def lab_acl(lab: str) -> dict[str, Any]:
    """Everyone in the lab discovers, queries and receives; each node publishes only its keys;
    only the controller commands the robots; anyone may press the e-stop."""
    p = f"nsblab/{lab}"
    everyone = list(USERS)
    discovery = [
        "declare_subscriber",
        "declare_queryable",
        "query",
        "reply",
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ]

    def publish(rule: str, keys: list[str], users: list[str]) -> dict[str, Any]:
        return {
            "id": rule,
            "permission": "allow",
            "messages": ["put"],
            "flows": ["ingress"],
            "key_exprs": [f"{p}/{k}" for k in keys],
            "users": users,
        }

    return {
        "default_permission": "deny",
        "rules": [
            {"id": "discover", "permission": "allow", "messages": discovery,
             "key_exprs": [f"{p}/**"], "users": everyone},
            {"id": "deliver", "permission": "allow", "messages": ["put"], "flows": ["egress"],
             "key_exprs": [f"{p}/**"], "users": everyone},
            publish("vision", ["vision/**"], ["vision"]),
            publish("driver", ["robot/*/state"], ["driver"]),
            publish("controller", ["controller/**", "robot/*/cmd"], ["controller"]),
            publish("emulator", ["sim/**"], ["emulator"]),
            publish("estop", ["control/estop"], everyone),
        ],
    }  # fmt: skip


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory, pki: dict[str, str]) -> Iterator[EmulatedLab]:
    run = tmp_path_factory.mktemp("secure-lab")
    users = Path(run / "users.txt")
    users.write_text("".join(f"{u}:{pw}\n" for u, pw in USERS.items()))
    zenoh = {
        "auth": {"dictionary_file": str(users)},
        "acl": lab_acl("paper"),
        "tls": {
            "root_ca_certificate": pki["lab"]["ca"],
            "listen_certificate": pki["lab"]["server"],
            "listen_private_key": pki["lab"]["server_key"],
        },
    }
    env = {k: {"NSBLAB_ZENOH_USER": k, "NSBLAB_ZENOH_PASSWORD": pw} for k, pw in USERS.items()}
    with EmulatedLab(
        run,
        "paper",
        SHORT_MISSION,
        mode="client",
        scheme="tls",
        zenoh=zenoh,
        node_env=env,
        hub_overrides={"user": "monitor", "password": USERS["monitor"]},
    ) as lab:
        yield lab


@pytest.fixture(scope="module")
def seen(lab: EmulatedLab) -> Observer:
    return Observer(lab.bus)


def test_a_session_without_credentials_cannot_join(lab: EmulatedLab) -> None:
    bare = lab.lab.zenoh.model_copy(update={"auth": None})
    with pytest.raises(BusError, match="cannot open session"):
        open_session(bare)
    with pytest.raises(BusError, match="cannot open session"):  # a wrong password neither
        open_session(lab.lab.zenoh, user="driver", password="guess")


def test_an_authenticated_non_controller_cannot_move_a_robot(
    lab: EmulatedLab, seen: Observer
) -> None:
    assert lab.mission("state").state == "waiting"  # the controller holds every robot at 0
    session = lab.bus.session  # authenticated as "monitor", in the lab, not the controller
    start = time.time()
    for seq in range(100):
        for robot in seen.ids:
            command = WheelCommand(
                robot=robot, seq=10**6 + seq, stamp=time.time(), capture_stamp=time.time(),
                left=0.1, right=0.1,
            )  # fmt: skip
            session.put(lab.bus.keys.cmd(robot), command.encode())
        time.sleep(0.01)
    after = time.time() + 0.2  # the last command's way through, and one truth period
    wait_until(lambda: len(seen.truth_since(after)) > 0, 5, "truth after the flood")
    during = seen.truth_since(start)
    assert len(during) > 20 and all(t.still(seen.ids, seen.ids) for t in during)
    # The driver never applied one (its own session echoes our puts, so ask the driver).
    assert all(seen.last_state(i).last_command.seq < 10**6 for i in seen.ids)


def test_client_nodes_through_the_router_run_the_mission(lab: EmulatedLab, seen: Observer) -> None:
    v_max = min(r.v_max_m_s for r in lab.lab.robots)
    start = time.time()
    assert lab.mission("start").state == "entrapping"
    wait_until(lambda: lab.recorder.mission == "done", 90, "the mission to be done")
    assert any(t.entrapped for t in seen.telemetry_since(start))
    truth = seen.truth_since(start)
    assert any(t.target_moving for t in truth)
    speeds = [s for t in truth for s in t.p_speeds]
    assert 0.5 * v_max < max(speeds) <= v_max + 1e-9
    assert lab.recorder.loop_figures()["poses_lost"] < 0.05 * lab.recorder.poses_received
