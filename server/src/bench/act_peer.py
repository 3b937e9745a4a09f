#!/usr/bin/env python3
"""The Python reference of `server bench-act`: the act path written the
plain way, to measure Tether's server against.

An eclipse-zenoh queryable on tether/policy/*/act that decodes the request,
runs the same exported ONNX model in onnxruntime (one thread, as the server),
projects its action onto the ball of the card's eps_max around the expert's
and into the robot's velocity box (alternating projections, exact for the
ball alone), and replies with Tether's ActReply. One query at a time, in the
callback: what a 40-line Python server does.

    act_peer.py --listen tcp/127.0.0.1:7450 --model model.onnx --name bench
"""
import argparse
import math
import signal
import struct
import sys
import threading

import numpy as np
import onnxruntime as ort
import zenoh

MAGIC, VERSION = b"TTHR", 2
ACT_REQUEST, ACT_REPLY, ERROR_REPLY = 1, 2, 6
LOW, HIGH = (-0.2, -1.5), (1.0, 1.5)  # protocol::VelocityLimits::PAPER


def header(kind):
    return MAGIC + struct.pack("<HBB", VERSION, kind, 0)


def string(s):
    b = s.encode()
    return struct.pack("<H", len(b)) + b


def project(raw, e, eps):
    a = list(raw)
    for _ in range(50):
        d = math.dist(a, e)
        if d > eps:
            a = [e[i] + (a[i] - e[i]) * eps / d for i in range(2)]
        a = [min(max(a[i], LOW[i]), HIGH[i]) for i in range(2)]
        if math.dist(a, e) <= eps + 1e-12:
            break
    return a


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--name", default="bench")
    args = ap.parse_args()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(args.model, opts, providers=["CPUExecutionProvider"])
    eps = float(sess.get_modelmeta().custom_metadata_map["eps_max"])
    wants_expert = any(i.name == "expert" for i in sess.get_inputs())

    def on_query(query):
        buf = query.payload.to_bytes()
        if buf[:4] != MAGIC or buf[6] != ACT_REQUEST:
            query.reply_err(b"not an ActRequest")
            return
        (request_id,) = struct.unpack_from("<Q", buf, 8)
        (robot_len,) = struct.unpack_from("<H", buf, 16)
        off = 18 + robot_len
        (n,) = struct.unpack_from("<I", buf, off)
        off += 4
        obs = np.frombuffer(buf, dtype="<f4", count=n, offset=off).reshape(1, n)
        expert = struct.unpack_from("<2f", buf, off + 4 * n)
        feeds = {"obs": obs}
        if wants_expert:
            feeds["expert"] = np.array([expert], dtype=np.float32)
        raw = [float(x) for x in sess.run(["action"], feeds)[0][0]]
        a = project(raw, expert, eps)
        dev = math.dist(a, expert)
        status = 0 if a == raw else 1
        body = struct.pack("<QB", request_id, status) + string("") + string(args.name)
        body += struct.pack("<I6d", 1, a[0], a[1], raw[0], raw[1], dev, eps)
        query.reply(query.key_expr, header(ACT_REPLY) + body)

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", f'["{args.listen}"]')
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with zenoh.open(conf) as session:
        q = session.declare_queryable(f"tether/policy/{args.name}/act", on_query)
        print("ready", flush=True)
        done.wait()
        q.undeclare()
    sys.exit(0)


if __name__ == "__main__":
    main()
