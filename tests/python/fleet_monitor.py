"""A foreign monitor on the fleet router (issue 14): connects over mutual TLS with a monitor's
certificate, counts the live poses of every robot it hears under `piggyback/**`, then asks every
robot's map (`piggyback/*/*/map`) and store map (`piggyback/*/*/store-map?item=ITEM`, the items
matching ITEM) and says which answers came from a router's store. Decodes with the `piggyback.v1`
FileDescriptorSet given as a file. Prints one JSON line.

    python tests/python/fleet_monitor.py --connect tls/localhost:7447 --certs DIR --name ops.monitor.piggyback --schema FDS --seconds 6
"""

import argparse
import json
import sys
import time

import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--certs", required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--schema", required=True)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--item", default="oat")
    a = ap.parse_args()

    fds = descriptor_pb2.FileDescriptorSet.FromString(open(a.schema, "rb").read())
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    cls = lambda n: message_factory.GetMessageClass(pool.FindMessageTypeByName(n))
    Pose2D, ObjectMap = cls("piggyback.v1.Pose2D"), cls("piggyback.v1.ObjectMap")
    StoreMap = cls("piggyback.v1.StoreMap")

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(f"{a.certs}/ca.pem"))
    conf.insert_json5("transport/link/tls/enable_mtls", "true")
    conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(f"{a.certs}/{a.name}.pem"))
    conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(f"{a.certs}/{a.name}-key.pem"))
    session = zenoh.open(conf)

    poses, errors = {}, []

    def on_sample(sample):
        key = str(sample.key_expr)
        if not key.endswith("/pose"):
            return
        try:
            p = Pose2D.FromString(sample.payload.to_bytes())
            robot = "/".join(key.split("/")[1:3])
            poses[robot] = poses.get(robot, 0) + 1
            _ = p.x
        except Exception as e:
            errors.append(f"{key}: {e}")

    sub = session.declare_subscriber("piggyback/**", on_sample)
    time.sleep(a.seconds)
    sub.undeclare()
    maps = []
    for reply in session.get("piggyback/*/*/map", timeout=3.0):
        if reply.ok is None:
            continue
        s = reply.ok
        m = ObjectMap.FromString(s.payload.to_bytes())
        stored = s.attachment is not None and s.attachment.to_bytes() == b"piggyback-stored"
        maps.append({"key": str(s.key_expr), "items": len(m.items), "stored": stored})
    store_maps = []
    for reply in session.get(f"piggyback/*/*/store-map?item={a.item}", timeout=3.0):
        if reply.ok is None:
            continue
        s = reply.ok
        m = StoreMap.FromString(s.payload.to_bytes())
        stored = s.attachment is not None and s.attachment.to_bytes() == b"piggyback-stored"
        store_maps.append(
            {
                "key": str(s.key_expr),
                "stored": stored,
                "runs": m.runs,
                "items": [{"name": i.name, "status": i.status, "runs_seen": i.runs_seen} for i in m.items],
            }
        )
    session.close()
    print(json.dumps({"poses": poses, "maps": maps, "store_maps": store_maps, "errors": errors}))
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
