"""The openpi websocket server, exercised with the real openpi-client on 127.0.0.1."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import websockets.sync.client as ws_client
import yaml
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from serve_helpers import (
    IMAGE,
    SIM_SAFETY,
    analytic_policy,
    droid_request,
    home_state,
    write_goal_dir,
    write_tiny_checkpoint,
)
from websockets.exceptions import ConnectionClosed

from duetwm.serve import codec
from duetwm.serve.openpi_server import OpenPIServer
from duetwm.sim.kinematics import HOME_Q

REPO = Path(__file__).resolve().parents[2]


def _goal():
    return home_state() + np.array([0.05, -0.04, 0.04, 0, 0, 0, 0])


@pytest.fixture(scope="module")
def server():
    policy = analytic_policy(_goal(), samples=32, max_message_bytes=1 << 20, max_connections=8)
    with OpenPIServer(policy, host="127.0.0.1", port=0) as srv:
        yield srv


def _ok(client, q=HOME_Q):
    out = client.infer(droid_request(q))
    assert not isinstance(out, str)
    assert out["actions"].shape == (4, 8) and np.all(np.isfinite(out["actions"]))
    return out


@pytest.mark.slow
def test_openpi_client_against_duet_serve(tmp_path):
    """`duet serve` on a tiny real checkpoint: metadata, infer, reset with a new goal, infer again."""
    run = write_tiny_checkpoint(tmp_path / "run")
    goal = write_goal_dir(tmp_path / "goal")
    log = tmp_path / "decisions.jsonl"
    serve_yaml = tmp_path / "serve.yaml"  # the Panda home pose sits 5 cm above the base: a table below it
    serve_yaml.write_text(
        yaml.safe_dump({"safety": {k: list(v) if isinstance(v, tuple) else v for k, v in SIM_SAFETY.items()}})
    )
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "DUET_API_KEY": "k3y"}
    cmd = [
        sys.executable,
        "-m",
        "duetwm.cli",
        "serve",
        "--checkpoint",
        str(run),
        "--goal",
        str(goal),
        "--port",
        "0",
        "--samples",
        "16",
        "--iterations",
        "1",
        "--log",
        str(log),
        "--config",
        str(serve_yaml),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path)
    try:
        port, deadline, lines = None, time.time() + 120, []
        while port is None and time.time() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "openpi protocol on ws://127.0.0.1:" in line:
                port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        assert port is not None, "server did not start:\n" + "".join(lines[-30:])
        threading.Thread(target=proc.stdout.read, daemon=True).start()  # keep draining its output

        with pytest.raises(ConnectionClosed):  # the key from $DUET_API_KEY is enforced
            WebsocketClientPolicy("127.0.0.1", port)
        client = WebsocketClientPolicy("127.0.0.1", port, api_key="k3y")
        meta = client.get_server_metadata()
        assert meta["image_resolution"] == [224, 224] and meta["needs_wrist_camera"] is True
        assert meta["n_external_cameras"] == 1 and meta["action_space"] == "joint_position"
        assert meta["has_goal"] is True and meta["safety_filter"] is True
        out = client.infer(droid_request(HOME_Q, size=96))
        assert out["status"] == "ok", out
        assert out["actions"].shape == (4, 8) and np.all(np.isfinite(out["actions"]))
        # joint targets of the accepted plan start near the current joints and move the arm
        assert 0 < np.abs(out["actions"][0, :7] - HOME_Q).max() < 0.15
        assert 0.0 <= out["actions"][:, 7].min() and out["actions"][:, 7].max() <= 1.0  # gripper in [0, 1]
        client.reset()  # the openpi client's reset is local; the server's reset is an endpoint:
        rng = np.random.default_rng(5)
        reply = client.infer(
            {
                "endpoint": "reset",
                "goal/side_image": rng.integers(0, 255, (IMAGE, IMAGE, 3), dtype=np.uint8),
                "goal/wrist_image": rng.integers(0, 255, (IMAGE, IMAGE, 3), dtype=np.uint8),
            }
        )
        assert reply["status"] == "reset" and reply["episode"] == 1
        out2 = client.infer(droid_request(HOME_Q, seed=1))
        assert out2["info"]["episode"] == 1 and out2["info"]["step"] == 0
        client._ws.close()
        assert log.is_file() and '"decision": "reset"' in log.read_text()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_metadata_infer_reset_in_process(server):
    client = WebsocketClientPolicy("127.0.0.1", server.port)
    meta = client.get_server_metadata()
    assert meta["action_dim"] == 8 and meta["action_chunk"] == 4 and meta["control_hz"] == 15.0
    out = client.infer({**droid_request(HOME_Q), "endpoint": "infer"})  # RoboArena's client names the endpoint
    assert out["status"] == "ok" and out["stop"] is False and out["actions"].shape == (4, 8)
    assert out["info"]["step"] == 0 and _ok(client)["info"]["step"] == 1
    goal = home_state() + np.array([-0.04, 0.04, 0.0, 0, 0, 0, 0])
    reply = client.infer({"endpoint": "reset", "goal/state": goal})
    assert reply["status"] == "reset" and reply["episode"] == 1
    out = _ok(client)
    assert out["info"]["episode"] == 1 and out["info"]["step"] == 0
    client._ws.close()


def test_api_key_is_enforced():
    policy = analytic_policy(_goal(), samples=16)
    with OpenPIServer(policy, port=0, api_key="s3cret") as srv:
        authorised = WebsocketClientPolicy("127.0.0.1", srv.port, api_key="s3cret")
        _ok(authorised)
        authorised._ws.close()
        for key in ("wrong", None):
            with pytest.raises(ConnectionClosed) as exc:
                WebsocketClientPolicy("127.0.0.1", srv.port, api_key=key)
            assert exc.value.rcvd.code == 1008 and "API key" in exc.value.rcvd.reason
        assert srv.stats["rejected_auth"] == 2


def _raw(port):
    conn = ws_client.connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None)
    meta = codec.unpackb(conn.recv())
    assert meta["server"] == "duetwm"
    return conn


def _bad_requests():
    img = droid_request(HOME_Q)["observation/wrist_image_left"]
    nan_q = HOME_Q.copy()
    nan_q[2] = np.nan
    req = droid_request(HOME_Q)
    missing = dict(req)
    del missing["observation/wrist_image_left"]
    return [
        ("not msgpack", b"\xc1\x00garbage", "not a valid msgpack"),
        ("text frame", "hello", "text frame"),
        ("not a map", codec.packb([1, 2, 3]), "must be a msgpack map"),
        ("missing key", codec.packb(missing), "missing key 'observation/wrist_image_left'"),
        (
            "channel-first image",
            codec.packb({**req, "observation/wrist_image_left": img.transpose(2, 0, 1).copy()}),
            "expected [H, W, 3]",
        ),
        (
            "float image",
            codec.packb({**req, "observation/exterior_image_1_left": img.astype(np.float32)}),
            "dtype float32",
        ),
        ("NaN state", codec.packb({**req, "observation/joint_position": nan_q}), "NaN"),
        ("short state", codec.packb({**req, "observation/joint_position": HOME_Q[:6]}), "expected 7"),
        ("unknown endpoint", codec.packb({"endpoint": "load_checkpoint", "path": "/etc/passwd"}), "unknown endpoint"),
        (
            "goal as a path",
            codec.packb({"endpoint": "reset", "goal/side_image": "/tmp/x.png", "goal/wrist_image": "/tmp/y.png"}),
            "must be a uint8 image",
        ),
        ("truncated msgpack", codec.packb(req)[:-7], "not a valid msgpack"),
        (
            "object dtype",
            msgpack.packb(
                {
                    "observation/joint_position": {
                        b"__ndarray__": True,
                        b"data": b"\0" * 8,
                        b"dtype": "|O",
                        b"shape": [1],
                    }
                }
            ),
            "is not allowed",
        ),
    ]


@pytest.mark.parametrize("name,payload,reason", _bad_requests(), ids=[b[0] for b in _bad_requests()])
def test_malformed_input_gets_its_error_while_others_are_served(server, name, payload, reason):
    good = WebsocketClientPolicy("127.0.0.1", server.port)
    _ok(good)
    bad = _raw(server.port)
    bad.send(payload)
    msg = bad.recv(timeout=30)
    assert isinstance(msg, str) and msg.startswith("error:") and reason in msg, msg
    with pytest.raises(ConnectionClosed) as exc:
        bad.recv(timeout=10)
    assert exc.value.rcvd.code in (1007, 1011)
    _ok(good)  # the other client is still served, by the same session
    good._ws.close()


def test_oversized_request_is_refused(server):
    good = WebsocketClientPolicy("127.0.0.1", server.port)
    bad = _raw(server.port)
    bad.send(codec.packb({"blob": np.zeros(2 << 20, np.uint8)}))  # 2 MiB > the 1 MiB limit
    with pytest.raises(ConnectionClosed) as exc:
        bad.recv(timeout=30)
    assert exc.value.rcvd.code == 1009
    _ok(good)
    good._ws.close()


def test_disconnect_mid_request_and_parallel_clients(server):
    before = server.stats["disconnects"]
    for _ in range(2):
        c = _raw(server.port)
        c.send(codec.packb(droid_request(HOME_Q)))
        c.close()  # gone before the plan is ready
    results, errors = {}, []

    def worker(i):
        try:
            c = WebsocketClientPolicy("127.0.0.1", server.port)
            if i == 0:
                c.infer({"endpoint": "reset"})
            results[i] = [c.infer(droid_request(HOME_Q, seed=i))["info"] for _ in range(3)]
            c._ws.close()
        except Exception as e:  # surfaced below
            errors.append(repr(e))

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors and len(results) == 3
    # One session per connection: client 0's reset did not touch the others' episodes.
    assert [r["episode"] for r in results[0]] == [1, 1, 1]
    assert all([r["episode"] for r in results[i]] == [0, 0, 0] for i in (1, 2))
    assert all([r["step"] for r in results[i]] == [0, 1, 2] for i in range(3))
    deadline = time.time() + 30
    while server.stats["disconnects"] < before + 2 and time.time() < deadline:
        time.sleep(0.1)
    assert server.stats["disconnects"] >= before + 2


def test_busy_server_refuses_extra_clients():
    policy = analytic_policy(_goal(), samples=16, max_connections=1)
    with OpenPIServer(policy, port=0) as srv:
        first = WebsocketClientPolicy("127.0.0.1", srv.port)
        extra = ws_client.connect(f"ws://127.0.0.1:{srv.port}")
        msg = extra.recv(timeout=10)
        assert isinstance(msg, str) and "server busy" in msg
        _ok(first)


def test_healthz_answers_200_without_a_websocket():
    """Load balancers probe GET /healthz over plain HTTP: 200 without a websocket or the API key."""
    import urllib.error
    import urllib.request

    policy = analytic_policy(_goal(), samples=16)
    with OpenPIServer(policy, port=0, api_key="s3cret") as srv:
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=10) as resp:
            assert resp.status == 200 and resp.read() == b"ok\n"
        with pytest.raises(urllib.error.HTTPError) as exc:  # any other plain HTTP request is no websocket
            urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/", timeout=10)
        assert exc.value.code == 426
        client = WebsocketClientPolicy("127.0.0.1", srv.port, api_key="s3cret")  # websockets still served
        _ok(client)
        client._ws.close()
        assert srv.stats["connections"] == 1


def test_stopped_episode_is_told_in_every_reply_until_reset_or_a_new_connection():
    """openpi-client 0.1.2's reset() sends nothing; a stop lasts until an `endpoint: reset` request
    (what RoboArena's client sends, with its session id) or a new connection, which starts afresh."""
    policy = analytic_policy(_goal(), samples=16, safety={"table_height": 0.3})  # every target below the table
    with OpenPIServer(policy, port=0) as srv:
        client = WebsocketClientPolicy("127.0.0.1", srv.port)
        replies = [client.infer(droid_request(HOME_Q)) for _ in range(3)]
        assert [r["status"] for r in replies] == ["hold", "hold", "stopped"]
        client.reset()  # local only: nothing reaches the server
        for _ in range(2):
            r = client.infer(droid_request(HOME_Q))
            assert r["status"] == "stopped" and r["stop"] is True and "below_table" in r["reason"]
            np.testing.assert_allclose(r["actions"][:, :7], np.tile(HOME_Q, (4, 1)))  # hold the joints
            assert set(r["server_timing"]) >= {"encode_ms", "plan_ms", "safety_ms", "ik_ms", "infer_ms"}
        fresh = WebsocketClientPolicy("127.0.0.1", srv.port)  # a new connection is a new episode
        r = fresh.infer(droid_request(HOME_Q))
        assert r["status"] == "hold" and (r["info"]["episode"], r["info"]["step"]) == (0, 0)
        reply = client.infer({"endpoint": "reset", "session_id": "abc-A"})  # RoboArena's reset(reset_info)
        assert reply["status"] == "reset" and reply["episode"] == 1
        assert client.infer(droid_request(HOME_Q))["status"] == "hold"
        client._ws.close()
        fresh._ws.close()
