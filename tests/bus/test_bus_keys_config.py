"""Key expressions and the mapping of a lab's zenoh section onto Zenoh's configuration."""

from __future__ import annotations

from pathlib import Path

import pytest

from nsblab.bus import ENV_PASSWORD, ENV_USER, BusError, Keys, build_config, zenoh_config
from nsblab.config import load_config
from nsblab.config.schema import Zenoh


def test_keys_follow_the_design() -> None:
    keys = Keys("paper")
    assert keys.poses == "nsblab/paper/vision/poses"
    assert keys.cmd(3) == "nsblab/paper/robot/3/cmd"
    assert keys.state(0) == "nsblab/paper/robot/0/state"
    assert keys.telemetry == "nsblab/paper/controller/telemetry"
    assert keys.mission == "nsblab/paper/controller/mission"
    assert keys.estop == "nsblab/paper/control/estop"
    assert keys.camera("left") == "nsblab/paper/sim/camera/left"
    assert keys.alive("driver-1") == "nsblab/paper/alive/driver-1"
    assert keys.cmd_all == "nsblab/paper/robot/*/cmd"
    assert keys.everything == "nsblab/paper/**"


def test_keys_parse_back() -> None:
    keys = Keys("lab-2")
    assert keys.robot_id(keys.cmd(12)) == 12
    assert keys.robot_id(keys.state(4)) == 4
    assert keys.node(keys.alive("vision")) == "vision"
    assert keys.camera_id(keys.camera("top")) == "top"
    for wrong in ("nsblab/other/robot/1/cmd", "nsblab/lab-2/robot/x/cmd", keys.poses):
        with pytest.raises(ValueError):
            keys.robot_id(wrong)
    with pytest.raises(ValueError, match="not a liveliness key"):
        keys.node(keys.poses)


@pytest.mark.parametrize("bad", ["a/b", "*", "x**", "", "..", "$x", "a?b", "#"])
def test_key_segments_reject_separators_and_wildcards(bad: str) -> None:
    with pytest.raises(ValueError, match="cannot be a Zenoh key segment"):
        Keys("lab").alive(bad)
    with pytest.raises(ValueError, match="camera id"):
        Keys("lab").camera(bad)


@pytest.mark.parametrize("bad", [-1, True, 1.5])
def test_robot_ids_are_non_negative_integers(bad: object) -> None:
    with pytest.raises(ValueError, match="robot id"):
        Keys("lab").cmd(bad)  # type: ignore[arg-type]


# --- configuration --------------------------------------------------------------------------


def test_default_lab_config_is_quiet_peer_without_listeners() -> None:
    config = zenoh_config(load_config("paper").zenoh, env={})
    assert config["mode"] == "peer"
    assert config["listen"] == {"endpoints": []}  # never Zenoh's default "every interface"
    assert config["connect"] == {"endpoints": []}
    assert config["scouting"]["multicast"] == {"enabled": False}
    assert config["scouting"]["gossip"] == {"enabled": True}
    assert config["scouting"]["delay"] == 0
    assert "transport" not in config and "access_control" not in config


def test_overrides_add_or_replace_endpoints() -> None:
    zc = Zenoh(mode="peer", listen=["tcp/127.0.0.1:7000"], connect=["tcp/127.0.0.1:7001"])
    added = zenoh_config(zc, listen=["tcp/127.0.0.1:0"], connect=["tcp/h:1"], env={})
    assert added["listen"]["endpoints"] == ["tcp/127.0.0.1:7000", "tcp/127.0.0.1:0"]
    assert added["connect"]["endpoints"] == ["tcp/127.0.0.1:7001", "tcp/h:1"]
    replaced = zenoh_config(zc, mode="client", connect=["tcp/h:1"], replace_endpoints=True, env={})
    assert replaced["mode"] == "client"
    assert replaced["listen"]["endpoints"] == []
    assert replaced["connect"]["endpoints"] == ["tcp/h:1"]


def test_multicast_scouting_keeps_zenoh_scouting_delay() -> None:
    config = zenoh_config(Zenoh(multicast_scouting=True), env={})
    assert config["scouting"]["multicast"] == {"enabled": True}
    assert "delay" not in config["scouting"]


def test_client_without_router_is_a_clear_error() -> None:
    with pytest.raises(BusError, match=r"zenoh\.connect: a client needs a router"):
        zenoh_config(Zenoh(mode="client"), env={})


def test_credentials_from_file_environment_and_arguments(tmp_path: Path) -> None:
    zc = Zenoh(mode="client", connect=["tcp/h:1"], auth={"user": "file", "password": "pw"})
    usrpwd = lambda **kw: zenoh_config(zc, **kw)["transport"]["auth"]["usrpwd"]  # noqa: E731
    assert usrpwd(env={}) == {"user": "file", "password": "pw"}
    env = {ENV_USER: "envuser", ENV_PASSWORD: "envpw"}
    assert usrpwd(env=env) == {"user": "envuser", "password": "envpw"}
    assert usrpwd(env=env, user="arg", password="argpw") == {"user": "arg", "password": "argpw"}
    # Credentials from the environment alone switch authentication on.
    bare = zenoh_config(Zenoh(mode="client", connect=["tcp/h:1"]), env=env)
    assert bare["transport"]["auth"]["usrpwd"] == {"user": "envuser", "password": "envpw"}


def test_incomplete_credentials_are_errors(tmp_path: Path) -> None:
    zc = Zenoh(mode="client", connect=["tcp/h:1"], auth={"user": "u"})
    with pytest.raises(BusError, match=f"zenoh.auth.password: not set .*{ENV_PASSWORD}"):
        zenoh_config(zc, env={})
    zc = Zenoh(mode="client", connect=["tcp/h:1"], auth={})
    with pytest.raises(BusError, match=r"zenoh\.auth: no user/password"):
        zenoh_config(zc, env={})


def test_dictionary_file_is_for_the_accepting_side(tmp_path: Path) -> None:
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("controller:pw\n")
    zc = Zenoh(mode="router", auth={"dictionary_file": str(dictionary)})
    assert zenoh_config(zc, env={})["transport"]["auth"]["usrpwd"] == {
        "dictionary_file": str(dictionary)
    }
    missing = Zenoh(mode="router", auth={"dictionary_file": str(tmp_path / "nope")})
    with pytest.raises(BusError, match=r"zenoh\.auth\.dictionary_file: no such file"):
        zenoh_config(missing, env={})
    # A client never reads the dictionary: it only presents its own credentials.
    client = zenoh_config(
        zc, mode="client", connect=["tcp/h:1"], env={ENV_USER: "controller", ENV_PASSWORD: "pw"}
    )
    assert "dictionary_file" not in client["transport"]["auth"]["usrpwd"]


def test_tls_files_must_exist(tmp_path: Path) -> None:
    ca = tmp_path / "ca.pem"
    ca.write_text("x")
    zc = Zenoh(mode="client", connect=["tls/h:1"], tls={"root_ca_certificate": str(ca)})
    tls = zenoh_config(zc, env={})["transport"]["link"]["tls"]
    assert tls == {"root_ca_certificate": str(ca), "enable_mtls": False}
    zc = Zenoh(
        mode="router",
        listen=["tls/127.0.0.1:7447"],
        tls={"root_ca_certificate": str(ca), "listen_certificate": str(tmp_path / "gone.pem")},
    )
    with pytest.raises(BusError, match=r"zenoh\.tls\.listen_certificate: no such file"):
        zenoh_config(zc, env={})
    # Without a TLS listener the server pair is not needed (a client machine lacks the key).
    client = zenoh_config(zc, mode="client", connect=["tls/h:1"], replace_endpoints=True, env={})
    assert client["transport"]["link"]["tls"] == tls


ACL = {
    "default_permission": "deny",
    "rules": [
        {
            "id": "commands",
            "permission": "allow",
            "messages": ["put"],
            "key_exprs": ["nsblab/lab/robot/*/cmd"],
            "users": ["controller"],
            "flows": ["ingress"],
        }
    ],
}


def test_access_control_maps_rules_to_subjects_and_policies() -> None:
    acl = zenoh_config(Zenoh(mode="router", acl=ACL), env={})["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert acl["rules"] == [
        {
            "id": "commands",
            "permission": "allow",
            "messages": ["put"],
            "flows": ["ingress"],
            "key_exprs": ["nsblab/lab/robot/*/cmd"],
        }
    ]
    assert acl["subjects"] == [{"id": "commands.users", "usernames": ["controller"]}]
    assert acl["policies"] == [
        {"id": "commands.policy", "rules": ["commands"], "subjects": ["commands.users"]}
    ]
    config = build_config(Zenoh(mode="router", acl=ACL), env={})
    assert '"usernames":["controller"]' in config.get_json("access_control")


def test_clients_never_apply_access_control() -> None:
    config = zenoh_config(Zenoh(mode="client", connect=["tcp/h:1"], acl=ACL), env={})
    assert "access_control" not in config


def test_extra_raw_zenoh_configuration_is_merged_last() -> None:
    config = build_config(Zenoh(), node="n1", extra={"adminspace": {"enabled": True}}, env={})
    assert config.get_json("adminspace/enabled") == "true"
    assert config.get_json("metadata") == '{"name":"n1"}'


def test_zenoh_rejection_becomes_a_bus_error() -> None:
    with pytest.raises(BusError, match="zenoh: invalid configuration") as err:
        build_config(Zenoh(listen=["nonsense-endpoint"]), env={})
    assert ".rs:" not in str(err.value)  # no Rust source locations for users
