"""Zenoh sessions: loopback-only defaults, config files, and subscribers that drop bad samples."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest

from civil.runtime.protocol import JointState
from civil.runtime.transport import (
    Latest,
    TransportError,
    ZenohSettings,
    free_endpoint,
    open_client_session,
    open_listening_session,
)


def _listening_ports(pid_port: int) -> list[str]:
    out = subprocess.run(["ss", "-ltnH"], capture_output=True, text=True, check=True).stdout
    return [
        line.split()[3] for line in out.splitlines() if line.split()[3].endswith(f":{pid_port}")
    ]


def test_default_session_listens_on_loopback_only() -> None:
    endpoint = free_endpoint()
    port = int(endpoint.rsplit(":", 1)[1])
    server = open_listening_session(ZenohSettings(endpoint=endpoint))
    try:
        assert _listening_ports(port) == [f"127.0.0.1:{port}"]
    finally:
        server.close()


def test_subscriber_counts_and_drops_malformed_samples() -> None:
    settings = ZenohSettings(endpoint=free_endpoint())
    server = open_listening_session(settings)
    client = open_client_session(settings)
    try:
        latest = Latest(client, "civil/t/state", JointState.decode)
        time.sleep(0.3)
        good = JointState(seq=3, time=1.0, q=np.ones(7), dq=np.zeros(7), gripper_width=0.01)
        for payload in (b"junk", good.encode()[:-1], good.encode(), b"\x00" * 144):
            server.put("civil/t/state", payload)
        deadline = time.monotonic() + 3
        while latest.counter.received + latest.counter.dropped < 4 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert latest.counter.received == 1
        assert latest.counter.dropped == 3
        msg, _ = latest.get()
        assert msg.seq == 3 and np.array_equal(msg.q, np.ones(7))
    finally:
        client.close()
        server.close()


def test_zenoh_config_file_replaces_the_defaults(tmp_path) -> None:
    endpoint = free_endpoint()
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    server = open_listening_session(ZenohSettings(endpoint="tcp/127.0.0.1:1", config_file=cfg))
    try:
        client = open_client_session(ZenohSettings(endpoint=endpoint, connect_timeout_s=3))
        client.close()
    finally:
        server.close()


def test_bad_config_and_unreachable_driver_give_one_line_errors(tmp_path) -> None:
    with pytest.raises(TransportError, match="not found"):
        open_listening_session(ZenohSettings(config_file=tmp_path / "missing.json5"))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(TransportError, match="invalid Zenoh config"):
        open_listening_session(ZenohSettings(config_file=bad))
    with pytest.raises(TransportError, match="cannot connect") as info:
        open_client_session(ZenohSettings(endpoint=free_endpoint(), connect_timeout_s=0.3))
    assert "\n" not in str(info.value)
