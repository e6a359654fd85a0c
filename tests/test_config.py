"""The config module's small pure checks: which --connect values are MAVLink URLs, the heartbeat override."""

import pytest

from uavq_cli.config import SessionConfig, check_mavlink_url, with_heartbeat_timeout
from uavq_cli.errors import InvalidConfig


@pytest.mark.parametrize("url", ["udpin:0.0.0.0:14550", "udpout:10.0.0.2:14550", "udp:127.0.0.1:14550",
                                 "tcp:127.0.0.1:5760", "tcpin:0.0.0.0:5760", "/dev/ttyACM0:57600",
                                 "/dev/ttyUSB0,57600", "/dev/ttyUSB0", "COM3", "com12:115200"])
def test_mavlink_urls_are_accepted(url):
    assert check_mavlink_url(url) == url


@pytest.mark.parametrize("url, says", [("bogus", "not a MAVLink URL"), ("tcp:127.0.0.1", "tcp: needs HOST:PORT"),
                                       ("udpin:0.0.0.0:99999", "udpin: needs HOST:PORT"),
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
