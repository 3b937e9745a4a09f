#!/usr/bin/env python3
"""Ask a Tether policy server for a certified action, from Python.

    pip install eclipse-zenoh
    python3 examples/act_client.py --connect tcp/127.0.0.1:7447 --model rl_oe

The message layout is protocol/README.md (little-endian, header "TTHR", version 2).
"""
import argparse
import math
import random
import struct
import sys

import zenoh

MAGIC, VERSION = b"TTHR", 2
STATUSES = ["policy", "projected", "expert", "shielded", "shielded_outside", "brake"]
ACT_REQUEST, ACT_REPLY, ERROR_REPLY = 1, 2, 6


def header(kind):
    return MAGIC + struct.pack("<HBB", VERSION, kind, 0)


def string(s):
    b = s.encode("utf-8")
    return struct.pack("<H", len(b)) + b


def act_request(request_id, robot, observation, expert, velocity):
    body = struct.pack("<Q", request_id) + string(robot)
    body += struct.pack("<I", len(observation))
    body += struct.pack(f"<{len(observation)}f", *observation)
    body += struct.pack("<4f", *expert, *velocity)
    return header(ACT_REQUEST) + body


def read_string(buf, off):
    (n,) = struct.unpack_from("<H", buf, off)
    return buf[off + 2 : off + 2 + n].decode("utf-8"), off + 2 + n


def decode_reply(buf):
    if buf[:4] != MAGIC:
        raise ValueError("not a Tether message")
    version, kind, _ = struct.unpack_from("<HBB", buf, 4)
    if version != VERSION:
        raise ValueError(f"protocol version {version}, this client speaks {VERSION}")
    off = 8
    if kind == ERROR_REPLY:
        request_id, code = struct.unpack_from("<QH", buf, off)
        message, _ = read_string(buf, off + 10)
        return {"error": code, "message": message, "request_id": request_id}
    if kind != ACT_REPLY:
        raise ValueError(f"unexpected message kind {kind}")
    request_id, status = struct.unpack_from("<QB", buf, off)
    off += 9
    reason, off = read_string(buf, off)
    model, off = read_string(buf, off)
    (model_version,) = struct.unpack_from("<I", buf, off)
    off += 4
    cv, cw, rv, rw, deviation, eps_max = struct.unpack_from("<6d", buf, off)
    return {
        "request_id": request_id,
        "status": STATUSES[status],
        "reason": reason,
        "model": model,
        "model_version": model_version,
        "certified": (cv, cw),
        "raw": (rv, rw),
        "deviation": deviation,
        "eps_max": eps_max,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447")
    ap.add_argument("--model", default="rl_oe")
    ap.add_argument("--beams", type=int, default=720)
    ap.add_argument("--history", type=int, default=4)
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["{args.connect}"]')
    rng = random.Random(1)
    scans = [rng.uniform(0.3, 3.5) for _ in range(args.history * args.beams)]
    bearing = 0.3
    obs = scans + [0.2, 0.0, math.sin(bearing), math.cos(bearing), 3.0]
    expert = (0.4, 0.1)
    answered = False
    with zenoh.open(conf) as session:
        replies = session.get(
            f"tether/policy/{args.model}/act",
            payload=act_request(1, "py1", obs, expert, (0.2, 0.0)),
            timeout=5.0,
        )
        for reply in replies:
            if reply.ok is None:
                print("error:", reply.err.payload.to_bytes())
                continue
            r = decode_reply(reply.ok.payload.to_bytes())
            print(r)
            if "certified" in r:
                d = math.dist(r["certified"], expert)
                # Only the safety layer may leave the trust region, and says so.
                if r["status"] not in ("shielded_outside", "brake"):
                    assert d <= r["eps_max"] + 1e-9, d
                answered = True
    if not answered:
        sys.exit(f"no certified action from tether/policy/{args.model}/act at {args.connect}")


if __name__ == "__main__":
    main()
