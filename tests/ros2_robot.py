"""A ROS 2 robot as rmw_zenoh puts it on zenoh, in plain Python (eclipse-zenoh
and rosbags from PyPI, no Tether code): it publishes a 360-beam LaserScan,
odometry, a global plan in the map frame with the map -> odom transform on
/tf, and Nav2's controller output on cmd_vel_nav at
--rate Hz, with rmw_zenoh's attachment on every sample, and executes the
Twist it gets back on cmd_vel. It also sends the bad inputs a robot can
produce (a scan with no beams, one whose angles do not describe its beams,
a truncated odometry, a scan of another type version, a sample without an
attachment) and reads the ROS graph and /diagnostics. One JSON document out.
"""

import argparse
import json
import math
import os
import queue
import struct
import time

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types


def dds(name):
    pkg, _, msg = name.split("/")
    return f"{pkg}::msg::dds_::{msg}_"


def key(domain, topic, name):
    return f"{domain}/{topic.strip('/')}/{dds(name)}/{TS.hash_rihs01(name)}"


class Publisher:
    def __init__(self, session, k):
        self.pub = session.declare_publisher(k)
        self.seq = 1
        self.gid = os.urandom(16)

    def put(self, payload, attachment=True):
        payload = bytes(payload)
        att = struct.pack("<qqB", self.seq, time.time_ns(), 16) + self.gid
        self.seq += 1
        if attachment:
            self.pub.put(payload, attachment=att)
        else:
            self.pub.put(payload)


def header(frame, now):
    sec = int(now)
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int((now - sec) * 1e9)),
        frame_id=frame,
    )


def laser(now, n=360, wrong_angles=False):
    ranges = np.full(n, 2.0, dtype=np.float32)
    ranges[::10] = np.inf  # no return
    ranges[5::50] = np.nan
    inc = 2 * math.pi / n if n else 0.0
    return T["sensor_msgs/msg/LaserScan"](
        header=header("base_scan", now),
        angle_min=-math.pi,
        angle_max=-math.pi + (n - 1) * inc * (3 if wrong_angles else 1) if n else -math.pi,
        angle_increment=inc,
        time_increment=0.0,
        scan_time=0.1,
        range_min=0.12,
        range_max=12.0,
        ranges=ranges,
        intensities=np.array([], dtype=np.float32),
    )


def odometry(now, x, y, yaw, v, w):
    V = T["geometry_msgs/msg/Vector3"]
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
        ),
    )
    cov = np.zeros(36, dtype=np.float64)
    return T["nav_msgs/msg/Odometry"](
        header=header("odom", now),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=V(x=v, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=w)),
            covariance=cov,
        ),
    )


# The odometry frame's pose in the map, as localisation would publish it on
# /tf: Nav2 plans in "map", and the agent must bring the plan into "odom".
MAP_ODOM = (5.0, -3.0, 0.3)


def to_map(x, y):
    ox, oy, oyaw = MAP_ODOM
    return (ox + math.cos(oyaw) * x - math.sin(oyaw) * y, oy + math.sin(oyaw) * x + math.cos(oyaw) * y)


def tf_map_odom(now):
    ox, oy, oyaw = MAP_ODOM
    t = T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=ox, y=oy, z=0.0),
        rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(oyaw / 2), w=math.cos(oyaw / 2)),
    )
    return T["tf2_msgs/msg/TFMessage"](
        transforms=[T["geometry_msgs/msg/TransformStamped"](header=header("map", now), child_frame_id="odom", transform=t)]
    )


def plan(now, x, y):
    """200 points straight along odom's +x from (x, y), in the map frame."""
    poses = []
    for i in range(200):
        mx, my = to_map(x + 0.05 * i, y)
        p = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=mx, y=my, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )
        poses.append(T["geometry_msgs/msg/PoseStamped"](header=header("map", now), pose=p))
    return T["nav_msgs/msg/Path"](header=header("map", now), poses=poses)


def twist(v, w):
    V = T["geometry_msgs/msg/Vector3"]
    return T["geometry_msgs/msg/Twist"](linear=V(x=v, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=w))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", required=True)
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([args.listen]))
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    d = args.domain
    SCAN, ODOM, PATH, TWIST = (
        "sensor_msgs/msg/LaserScan",
        "nav_msgs/msg/Odometry",
        "nav_msgs/msg/Path",
        "geometry_msgs/msg/Twist",
    )
    scan_pub = Publisher(session, key(d, "scan", SCAN))
    odom_pub = Publisher(session, key(d, "odom", ODOM))
    plan_pub = Publisher(session, key(d, "plan", PATH))
    tf_pub = Publisher(session, key(d, "tf", "tf2_msgs/msg/TFMessage"))
    expert_pub = Publisher(session, key(d, "cmd_vel_nav", TWIST))
    other_version = Publisher(
        session, f"{d}/scan/{dds(SCAN)}/RIHS01_" + "0" * 64
    )

    commands = queue.Queue()

    def on_cmd(sample):
        att = sample.attachment
        ok = att is not None and len(att.to_bytes()) == 33
        m = TS.deserialize_cdr(sample.payload.to_bytes(), TWIST)
        commands.put((time.monotonic(), m.linear.x, m.angular.z, ok))

    cmd_sub = session.declare_subscriber(key(d, "cmd_vel", TWIST), on_cmd)
    diagnostics = {}

    def on_diag(sample):
        m = TS.deserialize_cdr(sample.payload.to_bytes(), "diagnostic_msgs/msg/DiagnosticArray")
        if m.status:
            st = m.status[0]
            diagnostics.clear()
            diagnostics.update({kv.key: kv.value for kv in st.values})
            diagnostics["level"] = int(st.level)
            diagnostics["message"] = st.message

    diag_sub = session.declare_subscriber(
        key(d, "diagnostics", "diagnostic_msgs/msg/DiagnosticArray"), on_diag
    )

    period = 1.0 / args.rate
    x = y = yaw = 0.0
    v = w = 0.0
    steps = []
    graph = []
    bad_sent = False
    t_start = time.monotonic()
    next_plan = t_start
    k = 0
    while time.monotonic() - t_start < args.seconds:
        t0 = time.monotonic()
        now = time.time()
        elapsed = t0 - t_start
        if not bad_sent and elapsed > 1.0:
            # The bad inputs, once, between good steps.
            scan_pub.put(TS.serialize_cdr(laser(now, n=0), SCAN))
            scan_pub.put(TS.serialize_cdr(laser(now, wrong_angles=True), SCAN))
            good = TS.serialize_cdr(odometry(now, x, y, yaw, v, w), ODOM)
            odom_pub.put(good[: len(good) // 2])
            other_version.put(TS.serialize_cdr(laser(now), SCAN))
            scan_pub.put(TS.serialize_cdr(laser(now), SCAN), attachment=False)
            bad_sent = True
        if not graph and elapsed > 2.0:
            graph = [str(r.ok.key_expr) for r in session.liveliness().get(f"@ros2_lv/{d}/**") if r.ok]
        scan_pub.put(TS.serialize_cdr(laser(now), SCAN))
        odom_pub.put(TS.serialize_cdr(odometry(now, x, y, yaw, v, w), ODOM))
        tf_pub.put(TS.serialize_cdr(tf_map_odom(now), "tf2_msgs/msg/TFMessage"))
        if t0 >= next_plan:
            plan_pub.put(TS.serialize_cdr(plan(now, x, y), PATH))
            next_plan += 1.0
        ev = 0.5
        ew = 0.3 * math.sin(0.5 * elapsed)
        while not commands.empty():
            commands.get_nowait()  # late answers to earlier steps
        sent = time.monotonic()
        expert_pub.put(TS.serialize_cdr(twist(ev, ew), TWIST))
        cmd = None
        try:
            at, cv, cw, ok = commands.get(timeout=max(0.0, t0 + period - time.monotonic()))
            cmd = [cv, cw]
            latency_ms = (at - sent) * 1000.0
        except queue.Empty:
            ok, latency_ms = True, None
        steps.append(
            {
                "unix_ms": int(now * 1000),
                "expert": [ev, ew],
                "cmd": cmd,
                "attachment": ok,
                "latency_ms": latency_ms,
            }
        )
        if cmd is not None:
            v, w = cmd
        x += v * math.cos(yaw) * period
        y += v * math.sin(yaw) * period
        yaw += w * period
        k += 1
        time.sleep(max(0.0, t0 + period - time.monotonic()))
    time.sleep(1.5)  # one more diagnostics message
    out = {"steps": steps, "graph": graph, "diagnostics": dict(diagnostics)}
    with open(args.out, "w") as f:
        json.dump(out, f)
    cmd_sub.undeclare()
    diag_sub.undeclare()
    session.close()


if __name__ == "__main__":
    main()
