"""The config module's small pure checks: which --connect values are MAVLink URLs, the heartbeat override."""

import pytest
from pydantic import ValidationError

from uavq_cli.config import SessionConfig, check_mavlink_url, with_heartbeat_timeout
from uavq_cli.errors import InvalidConfig


@pytest.mark.parametrize("url", ["udpin:0.0.0.0:14550", "udpout:10.0.0.2:14550", "udp:127.0.0.1:14550",
                                 "tcp:127.0.0.1:5760", "tcpin:0.0.0.0:5760", "/dev/ttyACM0:57600",
                                 "/dev/ttyUSB0,57600", "/dev/ttyUSB0", "COM3", "com12:115200"])
def test_mavlink_urls_are_accepted(url):
    assert check_mavlink_url(url) == url


@pytest.mark.parametrize("url, says", [("bogus", "not a MAVLink URL"), ("tcp:127.0.0.1", "tcp: needs HOST:PORT"),
                                       ("udpin:0.0.0.0:99999", "port 99999 is out of range 1–65535"),
                                       ("udp:1.2.3.4:0", "port 0 is out of range 1–65535"),
                                       ("http://drone:14550", "not a MAVLink URL"), ("ttyACM0", "not a MAVLink URL")])
def test_anything_else_is_not_a_mavlink_url(url, says):
    with pytest.raises(InvalidConfig, match=says):
        check_mavlink_url(url)


def test_heartbeat_timeout_override_is_bounded_like_the_model():
    cfg = SessionConfig()
    assert with_heartbeat_timeout(cfg, None) is cfg
    assert with_heartbeat_timeout(cfg, 2.5).mavlink.heartbeat_timeout_s == 2.5
    assert cfg.mavlink.heartbeat_timeout_s == 10.0
    with pytest.raises(InvalidConfig, match="--heartbeat-timeout"):
        with_heartbeat_timeout(cfg, 0)


def test_the_seed_is_bounded_to_a_signed_64_bit_integer():
    assert SessionConfig.model_validate({"learning": {"seed": 2**63 - 1}}).learning.seed == 2**63 - 1
    for seed in (2**63, 2**200, -1):
        with pytest.raises(ValidationError, match="learning.seed"):
            SessionConfig.model_validate({"learning": {"seed": seed}})


def test_the_arrival_radius_must_be_below_half_the_cell_size_and_the_level_spacing():
    """A model-level check, so a hand-written config.json is refused like --radius is."""
    for data, says in (({"controller": {"radius_m": 1000}}, "below half the cell size 1 m"),
                       ({"controller": {"radius_m": 0.5}}, "below half the cell size 1 m"),
                       ({"controller": {"radius_m": 0.3}, "grid": {"cell_size_m": 0.6}}, "below half the cell size 0.6 m"),
                       ({"grid": {"levels": 3, "start": [1, 1, 1], "goal": [5, 5, 3], "level_spacing_m": 0.3}},
                        "the level spacing 0.3 m")):
        with pytest.raises(ValidationError, match=says):
            SessionConfig.model_validate(data)
    assert SessionConfig.model_validate({"controller": {"radius_m": 0.49}}).controller.radius_m == 0.49
    room = {"levels": 3, "start": [1, 1, 1], "goal": [5, 5, 3]}  # the default room with levels: d 0.3 m, 0.5 m apart
    assert SessionConfig.model_validate({"grid": room}).grid.levels == 3


def test_a_hand_written_config_with_too_large_a_radius_is_refused_before_training(tmp_path):
    import json

    from uavq_cli.errors import SessionCorrupt
    from uavq_cli.session import create_session, open_for_training

    create_session(tmp_path, "s", SessionConfig())
    path = tmp_path / "s" / "config.json"
    data = json.loads(path.read_text())
    data["controller"]["radius_m"] = 1000.0
    path.write_text(json.dumps(data))
    with pytest.raises(SessionCorrupt, match="config.json: the arrival radius 1000 m"):
        open_for_training(tmp_path, "s")


def test_the_integral_limit_is_named_in_m_s_but_config_json_keeps_its_key():
    """integral_limit_m_s (m·s; "_ms" means milliseconds elsewhere) is stored as integral_limit_ms, so
    existing sessions' config.json, and the SHA-256 recorded for it, are unchanged."""
    from uavq_cli.config import trusted_config

    cfg = SessionConfig()
    stored = cfg.model_dump(mode="json")["controller"]
    assert stored["integral_limit_ms"] == 1.0 and "integral_limit_m_s" not in stored
    for key in ("integral_limit_ms", "integral_limit_m_s"):
        assert SessionConfig.model_validate({"controller": {key: 2.5}}).controller.integral_limit_m_s == 2.5
    assert trusted_config({"controller": {"integral_limit_ms": 2.5}}).controller.integral_limit_m_s == 2.5


def test_a_trusted_config_is_the_validated_one_with_older_files_defaults():
    """What a read-only open builds without validating equals what validation builds, sections and fields
    a file from before them lacks included."""
    from uavq_cli.config import trusted_config

    data = SessionConfig.model_validate({"grid": {"obstacles": [[2, 2]]}, "learning": {"seed": 3}})\
        .model_dump(mode="json")
    assert trusted_config(data) == SessionConfig.model_validate(data)
    del data["planning"], data["learning"]["epsilon_decay"]
    assert trusted_config(data) == SessionConfig.model_validate(data)
    assert trusted_config(data).planning.mode == "none" and trusted_config(data).grid.obstacles == ((2, 2),)
    assert trusted_config({**data, "unknown": 1}) is None  # not a file this uavq wrote: validate it instead


def test_a_read_only_open_of_an_unchanged_session_imports_no_validation_machinery(tmp_path):
    """The start-up design of uavq status: pydantic's models cost more than the rest of the command, so a
    config.json that matches its recorded SHA-256 is read without them; an edited one is validated."""
    import json
    import subprocess
    import sys

    from uavq_cli.session import create_session

    create_session(tmp_path, "s", SessionConfig.model_validate({"planning": {"mode": "dyna", "steps": 3}}))
    code = ("import sys\nfrom uavq_cli.session import open_session\n"
            f"s = open_session({str(tmp_path)!r}, 's')\n"
            "print(s.config.planning.mode, 'pydantic.main' in sys.modules)")
    run = lambda: subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert run().split() == ["dyna", "False"]
    path = tmp_path / "s" / "config.json"
    path.write_text(json.dumps(json.loads(path.read_text()), indent=1))  # the same config, other bytes
    assert run().split() == ["dyna", "True"]


def test_a_file_shaped_unlike_any_uavq_writes_is_validated_even_when_its_hash_matches(tmp_path):
    """trusted_config declines a key it does not know; the open then validates and says what is wrong."""
    import json

    import pytest

    from uavq_cli.errors import SessionCorrupt
    from uavq_cli.session import create_session, open_session, state_digest
    from uavq_cli.storage import sha256_hex

    create_session(tmp_path, "s", SessionConfig())
    path, state_path = tmp_path / "s" / "config.json", tmp_path / "s" / "state.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "colour": "red"}))
    state = json.loads(state_path.read_text())
    state["config_sha256"] = sha256_hex(path.read_bytes())
    state["state_sha256"] = state_digest(state)
    state_path.write_text(json.dumps(state))
    with pytest.raises(SessionCorrupt, match="colour: Extra inputs are not permitted"):
        open_session(tmp_path, "s")


@pytest.mark.parametrize("url, device, baud", [
    ("udpbcast:192.168.1.255:14550", "udpbcast:192.168.1.255:14550", 115200),  # was opened as a serial device
    ("UDPIN:0.0.0.0:14550", "udpin:0.0.0.0:14550", 115200),  # pymavlink's schemes are lower case
    ("Tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760", 115200),
    ("udp:127.0.0.1:14550", "udp:127.0.0.1:14550", 115200),
    ("/dev/ttyACM0:921600", "/dev/ttyACM0", 921600), ("/dev/ttyUSB0,57600", "/dev/ttyUSB0", 57600),
    ("/dev/ttyUSB0", "/dev/ttyUSB0", 115200), ("COM3", "COM3", 115200), ("com12:115200", "com12", 115200)])
def test_a_url_that_passes_is_opened_as_written(url, device, baud):
    """One grammar (issue 21): what --connect's check accepts is what the link opens, through the same
    parse; before, config listed udpbcast: and matched schemes in any case while the link did neither, and
    opened `udpbcast:192.168.1.255:14550` as the serial device `udpbcast:192.168.1.255` at 14550 baud."""
    from uavq_cli.drone.link import parse_connect

    assert check_mavlink_url(url) == url
    assert parse_connect(url) == (device, baud)
