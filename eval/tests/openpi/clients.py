"""Clients of an `h2r serve` server, written with the unmodified openpi-client from PyPI
(`WebsocketClientPolicy`, `msgpack_numpy`) and, for the misbehaving ones, the `websockets` package
or a raw socket. Each check prints `ok NAME` or `FAIL NAME: why`; the last line is
`N passed, M failed`, and the exit code is 1 when any failed.

  replay     --server URL --records DIR      the recorded requests in order, the recorded replies back
  learned    --server URL                    a learned policy answers a made-up observation
  concurrent --server URL --records DIR      --clients N connections replaying at once, within --seconds
  bad        --server URL --records DIR      wrong API key, garbage, text frames, oversized and cut
                                             requests; the server still answers afterwards
"""

import argparse
import glob
import os
import socket
import sys
import threading
import time
import urllib.request

import numpy as np
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy

parser = argparse.ArgumentParser()
parser.add_argument("what")
parser.add_argument("--server", required=True)
parser.add_argument("--records")
parser.add_argument("--api-key")
parser.add_argument("--clients", type=int, default=50)
parser.add_argument("--seconds", type=float, default=120.0)
parser.add_argument("--requests", type=int, default=20)
parser.add_argument("--max-message", type=int, default=1 << 20)
args = parser.parse_args()

results = []


def check(name, fn):
    try:
        fn()
        results.append(True)
        print(f"ok {name}", flush=True)
    except Exception as e:  # noqa: BLE001 - every failure is reported by name
        results.append(False)
        print(f"FAIL {name}: {type(e).__name__}: {e}", flush=True)


def records(n=None):
    reqs = sorted(glob.glob(os.path.join(args.records, "request_*.msgpack")))[:n]
    out = []
    for r in reqs:
        with open(r, "rb") as f:
            req = msgpack_numpy.unpackb(f.read())
        with open(r.replace("request_", "reply_"), "rb") as f:
            rep = msgpack_numpy.unpackb(f.read())
        out.append((req, rep))
    if not out:
        raise RuntimeError(f"no recorded requests in {args.records}")
    return out


def replay(n=None, client=None):
    client = client or WebsocketClientPolicy(host=args.server, api_key=args.api_key)
    meta = client.get_server_metadata()
    assert "h2r/inputs" in meta, f"metadata {meta}"
    for i, (req, rep) in enumerate(records(n)):
        got = client.infer(req)
        assert "server_timing" in got, "no server_timing"
        a, b = np.asarray(got["actions"]), np.asarray(rep["actions"])
        assert a.shape == b.shape and np.array_equal(a, b), f"request {i + 1}: actions differ: {a[:1]} vs {b[:1]}"
    client._ws.close()


def health():
    base = args.server.replace("ws://", "http://").rstrip("/")
    with urllib.request.urlopen(base + "/healthz", timeout=10) as r:
        body = r.read()
        assert r.status == 200 and body == b"OK\n", (r.status, body)


def learned():
    client = WebsocketClientPolicy(host=args.server, api_key=args.api_key)
    meta = client.get_server_metadata()
    inputs = meta["h2r/inputs"]
    rng = np.random.default_rng(0)
    for start in (True, False):
        obs = {"h2r/episode_start": start, "h2r/frame": 0 if start else 8, "h2r/noise_seed": 7}
        if "robot_rgb" in inputs:
            obs["observation/image"] = rng.integers(0, 256, (240, 424, 3), dtype=np.uint8)
        if "proprio" in inputs:
            obs["observation/state"] = np.array([0.45, 0.0, 0.25, 0.0, 1.0, 0.0, 0.0, 0.0])
            obs["observation/joint_position"] = np.zeros(7)
            obs["observation/joint_velocity"] = np.zeros(7)
        if "instruction" in inputs:
            obs["prompt"] = "push the plate forward"
        reply = client.infer(obs)
        a = np.asarray(reply["actions"])
        assert a.ndim == 2 and a.shape[1] == 8 and a.shape[0] >= 1, a.shape
        assert np.isfinite(a).all() and (a[:, 7] >= 0).all() and (a[:, 7] <= 1).all(), a
        assert abs(np.linalg.norm(a[0, 3:7]) - 1) < 1e-3, a[0]
        print(f"  {meta.get('h2r/policy')}: actions {a.shape}, first x {a[0, :3].round(3).tolist()}", flush=True)


def concurrent():
    errors = []
    deadline = time.monotonic() + args.seconds

    def one(k):
        try:
            replay(args.requests)
        except Exception as e:  # noqa: BLE001
            errors.append(f"client {k}: {type(e).__name__}: {e}")

    threads = [threading.Thread(target=one, args=(k,), daemon=True) for k in range(args.clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))
    alive = sum(t.is_alive() for t in threads)
    assert alive == 0, f"{alive} of {args.clients} clients still running after {args.seconds} s"
    assert not errors, "; ".join(errors[:3])


def raw_exchange(payload, read=4096):
    s = socket.create_connection(("127.0.0.1", int(args.server.rsplit(":", 1)[1])), timeout=10)
    s.sendall(payload)
    data = b""
    try:
        while len(data) < read:
            chunk = s.recv(read)
            if not chunk:
                break
            data += chunk
    except socket.timeout:
        pass
    s.close()
    return data


def handshake():
    """A raw socket past the websocket handshake and the metadata frame."""
    s = socket.create_connection(("127.0.0.1", int(args.server.rsplit(":", 1)[1])), timeout=10)
    auth = f"Authorization: Api-Key {args.api_key}\r\n" if args.api_key else ""
    s.sendall(
        (
            "GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n{auth}\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    first = s.recv(2)  # the metadata frame: binary, under 126 bytes
    assert first[:1] == b"\x82" and first[1] < 126, first
    left = first[1]
    while left:
        left -= len(s.recv(left))
    return s


def ws(headers=None):
    h = {"Authorization": f"Api-Key {args.api_key}"} if args.api_key else None
    conn = websockets.sync.client.connect(args.server, compression=None, max_size=None, additional_headers=headers or h)
    msgpack_numpy.unpackb(conn.recv())  # the metadata
    return conn


def refused_with_text(conn, code):
    text = conn.recv(timeout=10)
    assert isinstance(text, str) and text, f"expected a text frame, got {text!r:.80}"
    try:
        conn.recv(timeout=10)
        raise AssertionError("the connection stayed open")
    except websockets.ConnectionClosed as e:
        assert e.rcvd is not None and e.rcvd.code == code, f"close code {e.rcvd}, expected {code}"
    return text


def bad():
    def wrong_key():
        try:
            WebsocketClientPolicy(host=args.server, api_key="not-the-key")
        except websockets.InvalidStatus as e:
            assert e.response.status_code == 401, e.response.status_code
            return
        raise AssertionError("a wrong API key was accepted")

    def no_key():
        try:
            WebsocketClientPolicy(host=args.server)
        except websockets.InvalidStatus as e:
            assert e.response.status_code == 401
            return
        raise AssertionError("a missing API key was accepted")

    def garbage_bytes():
        reply = raw_exchange(b"\x16\x03\x01 this is not HTTP\r\n\r\n")
        assert reply.startswith(b"HTTP/1.1 400"), reply[:60]

    def garbage_frame():
        conn = ws()
        conn.send(b"\xc1\xc1 not msgpack at all")
        text = refused_with_text(conn, 1011)
        assert "msgpack" in text, text

    def text_frame():
        conn = ws()
        conn.send("hello")
        text = refused_with_text(conn, 1011)
        assert "binary" in text, text

    def wrong_observation():
        conn = ws()
        conn.send(msgpack_numpy.packb({"h2r/episode_start": True, "observation/state": np.zeros(3)}))
        text = refused_with_text(conn, 1011)
        assert "observation/state" in text or "h2r/" in text, text

    def oversized():
        # On a raw socket: the websockets package drops a text frame that arrives while its own
        # long send is still going, so it cannot show what the server sent.
        s = handshake()
        n = args.max_message + 1
        s.sendall(bytes([0x82, 0xFF]) + n.to_bytes(8, "big") + b"\x00" * 4 + b"\x00" * 4096)
        data = b""
        s.settimeout(5)
        try:
            while True:
                chunk = s.recv(65536)
                if not chunk:
                    break
                data += chunk
        except (socket.timeout, ConnectionResetError):
            pass
        s.close()
        # A text frame (0x81) naming the fault, then a close frame (0x88) with code 1009.
        assert data[:1] == b"\x81" and b"too large" in data, data[:120]
        close = data.index(b"\x88", 2 + data[1])
        assert data[close + 2 : close + 4] == (1009).to_bytes(2, "big"), data[close : close + 8]

    def cut_mid_request():
        # A frame header announcing 1 MB, a few bytes of it, then the socket goes.
        s = handshake()
        s.sendall(bytes([0x82, 0xFF]) + (1 << 20).to_bytes(8, "big") + b"\x00\x00\x00\x00" + b"abc")
        s.close()

    check("a wrong API key is refused (HTTP 401)", wrong_key)
    check("a missing API key is refused (HTTP 401)", no_key)
    check("garbage bytes get HTTP 400", garbage_bytes)
    check("a frame that is not msgpack gets a text frame and close 1011", garbage_frame)
    check("a text frame gets a text frame and close 1011", text_frame)
    check("a malformed observation is named in the text frame", wrong_observation)
    check("an oversized request gets a text frame and close 1009", oversized)
    check("a client that disconnects mid-request", cut_mid_request)
    check("the server still answers /healthz", health)
    check("the server still serves a fresh client", lambda: replay(5))


if args.what == "replay":
    check("openpi-client replays the recorded episode", replay)
    check("/healthz answers OK", health)
elif args.what == "learned":
    check("openpi-client gets actions from the learned policy", learned)
elif args.what == "concurrent":
    check(f"{args.clients} concurrent openpi clients", concurrent)
elif args.what == "bad":
    bad()
else:
    sys.exit(f"unknown check {args.what}")
failed = results.count(False)
print(f"{results.count(True)} passed, {failed} failed", flush=True)
sys.exit(1 if failed else 0)
