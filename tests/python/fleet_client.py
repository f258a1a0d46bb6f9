"""A foreign fleet client: subscribes to a piggyback daemon's zenoh keys and decodes them.

It fetches the daemon's schema (the `piggyback.v1` FileDescriptorSet) from
`piggyback/<store>/<robot>/schema`, builds message classes from it, subscribes to
`piggyback/<store>/<robot>/**`, decodes every sample by the schema named in its encoding, and
queries `.../status`. Prints one JSON line: the status and per-topic counts of decoded samples.

    python tests/python/fleet_client.py --connect tcp/127.0.0.1:7447 --store demo-store --robot robot-1
"""

import argparse
import json
import sys
import time

import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory


def classes_from(fds_bytes):
    fds = descriptor_pb2.FileDescriptorSet.FromString(fds_bytes)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)

    def cls(name):
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))

    return cls


def get_one(session, key, timeout=2.0):
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            return reply.ok
    return None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--store", required=True)
    ap.add_argument("--robot", required=True)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--min-samples", type=int, default=0, help="wait for this many decoded samples")
    a = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    prefix = f"piggyback/{a.store}/{a.robot}"

    deadline = time.time() + a.seconds
    session = None
    while session is None:
        try:
            session = zenoh.open(conf)
        except Exception as e:  # the daemon may not be listening yet
            if time.time() > deadline:
                print(f"cannot connect to {a.connect}: {e}", file=sys.stderr)
                return 2
            time.sleep(0.2)

    schema = None
    while schema is None and time.time() < deadline:
        schema = get_one(session, f"{prefix}/schema")
        if schema is None:
            time.sleep(0.2)
    if schema is None:
        print(f"no answer on {prefix}/schema", file=sys.stderr)
        return 3
    cls = classes_from(schema.payload.to_bytes())

    counts, errors, last = {}, [], {}

    def on_sample(sample):
        enc = str(sample.encoding)
        name = enc.split(";", 1)[1] if ";" in enc else ""
        topic = str(sample.key_expr)[len(prefix) + 1 :]
        try:
            msg = cls(name).FromString(sample.payload.to_bytes())
            counts[topic] = counts.get(topic, 0) + 1
            last[topic] = json_format.MessageToDict(msg)
        except Exception as e:
            errors.append(f"{topic} ({enc}): {e}")

    sub = session.declare_subscriber(f"{prefix}/**", on_sample)
    status = None
    while time.time() < deadline:
        r = get_one(session, f"{prefix}/status")
        if r is not None:
            status = json_format.MessageToDict(cls("piggyback.v1.DaemonStatus").FromString(r.payload.to_bytes()))
        if status is not None and sum(counts.values()) >= a.min_samples:
            break
        time.sleep(0.5)
    sub.undeclare()
    session.close()
    print(json.dumps({"status": status, "received": counts, "last": last, "errors": errors}))
    if status is None or errors:
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
