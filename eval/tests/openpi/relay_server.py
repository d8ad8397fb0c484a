"""A policy server in Python, built as openpi's own is: the `websockets` package and openpi-client's
`msgpack_numpy`. It relays every request to an upstream server through openpi-client's unmodified
`WebsocketClientPolicy` (for the tests: `h2r serve`), so an `h2r eval --policy ws://…` run through
it must equal the in-process run of the policy `h2r serve` serves.

With `--mode`, it misbehaves once, at request number `--at` (counted over the whole process):
  silent     never answers that request
  late       answers it after `--delay` seconds
  close      closes the connection instead of answering
  nan        answers with a NaN in the actions
  shape      answers with actions of shape [H, 7]
  oversized  answers with a message of `--size` bytes
  traceback  sends a Python traceback as a text frame and closes with 1011, as openpi's server does
  garbage    answers with bytes that are not msgpack

Prints `listening on PORT` once it listens. `--record DIR` keeps the first `--keep` requests and
replies as msgpack files (request_NNN.msgpack, reply_NNN.msgpack) for the client tests.
"""

import argparse
import os
import threading
import time
import traceback

import numpy as np
import websockets.sync.server
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy

parser = argparse.ArgumentParser()
parser.add_argument("--upstream", required=True, help="ws://HOST:PORT of the server to relay to")
parser.add_argument("--port", type=int, default=0)
parser.add_argument("--mode", default="relay")
parser.add_argument("--at", type=int, default=5)
parser.add_argument("--delay", type=float, default=5.0)
parser.add_argument("--size", type=int, default=8 << 20)
parser.add_argument("--record", default=None)
parser.add_argument("--keep", type=int, default=40)
args = parser.parse_args()

lock = threading.Lock()
count = [0]
packer = msgpack_numpy.Packer()


def handler(conn):
    upstream = WebsocketClientPolicy(host=args.upstream)
    conn.send(packer.pack(upstream.get_server_metadata()))
    try:
        while True:
            try:
                message = conn.recv()
            except websockets.ConnectionClosed:
                return
            with lock:
                count[0] += 1
                n = count[0]
            obs = msgpack_numpy.unpackb(message)
            reply = upstream.infer(obs)
            reply.pop("server_timing", None)
            if args.record and n <= args.keep:
                os.makedirs(args.record, exist_ok=True)
                with open(os.path.join(args.record, f"request_{n:03d}.msgpack"), "wb") as f:
                    f.write(message)
                with open(os.path.join(args.record, f"reply_{n:03d}.msgpack"), "wb") as f:
                    f.write(packer.pack(reply))
            if n == args.at and args.mode != "relay":
                if args.mode == "silent":
                    time.sleep(3600)
                elif args.mode == "late":
                    time.sleep(args.delay)
                elif args.mode == "close":
                    conn.close()
                    return
                elif args.mode == "nan":
                    actions = np.array(reply["actions"], dtype=np.float64)
                    actions[0, 2] = np.nan
                    reply["actions"] = actions
                elif args.mode == "shape":
                    reply["actions"] = np.array(reply["actions"])[:, :7].copy()
                elif args.mode == "oversized":
                    conn.send(b"\x00" * args.size)
                    continue
                elif args.mode == "traceback":
                    try:
                        raise RuntimeError("the policy fell over")
                    except RuntimeError:
                        conn.send(traceback.format_exc())
                    conn.close(1011, "Internal server error. Traceback included in previous frame.")
                    return
                elif args.mode == "garbage":
                    conn.send(b"\xc1\xc1 not msgpack")
                    continue
            conn.send(packer.pack(reply))
    finally:
        upstream._ws.close()


with websockets.sync.server.serve(handler, "127.0.0.1", args.port, compression=None, max_size=None) as server:
    print(f"listening on {server.socket.getsockname()[1]}", flush=True)
    server.serve_forever()
