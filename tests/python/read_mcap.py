"""Reads a piggyback recording with the ecosystem's own tools (PyPI `mcap` +
`mcap-protobuf-support`) and decodes every message from the schemas inside the file.

    python tests/python/read_mcap.py out/recordings/run.mcap

Prints one JSON line: messages per topic, schema per topic, and the number of failures.
"""

import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(path):
    topics, schemas, errors = {}, {}, 0
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            if decoded is None:
                errors += 1
                continue
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
    indexed = summary is not None and len(summary.chunk_indexes) > 0
    print(json.dumps({"topics": topics, "schemas": schemas, "errors": errors, "indexed": indexed}))
    return 0 if errors == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
