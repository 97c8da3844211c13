#!/usr/bin/env python3
"""Decode G-RL MCAP recordings with the reference Python reader.

Reads each file with `mcap` (CRCs validated) and `mcap-protobuf-support`, decoding every message
with the protobuf schema stored in the file itself, and prints per-topic message counts as JSON:

    {"files": {"<path>": {"/grl/act": 120, ...}, ...}, "topics": {"/grl/act": 120, ...},
     "messages": 260, "truncated": []}

Exits 1 if a message fails to decode (or decodes with unknown top-level fields, i.e. with a
schema that does not match the data), if a file cannot be read to its end, or if a file has no
messages; 2 if the Python packages are missing.

With --allow-truncated, files are read sequentially (mcap's NonSeekingReader, without log-time
ordering) so that a file cut by a crash is read up to its last complete chunk: a read error
there ends that file, which is listed under "truncated", and is not a failure. Decode errors and
files without messages still are.

Needs: pip install mcap mcap-protobuf-support
"""

import argparse
import json
import sys
from collections import Counter


def unknown_field_count(message):
    """The number of unknown top-level fields (0 where the protobuf runtime cannot tell)."""
    try:
        from google.protobuf.unknown_fields import UnknownFieldSet
    except ImportError:  # protobuf < 4.22
        return 0
    return len(UnknownFieldSet(message))


def check_decoded(path, schema, channel, message, decoded, counts, problems):
    full_name = decoded.DESCRIPTOR.full_name
    if schema is None or full_name != schema.name:
        problems.append(
            f"{path}: {channel.topic} message {message.sequence} decoded as {full_name}, "
            f"schema {schema.name if schema else None}"
        )
        return
    unknown = unknown_field_count(decoded)
    if unknown:
        problems.append(f"{path}: {channel.topic} message {message.sequence} has {unknown} unknown fields")
        return
    counts[channel.topic] += 1


def check_complete(path, counts, problems):
    """Reads a complete file through its summary, as most tools do."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            check_decoded(path, schema, channel, message, decoded, counts, problems)


def check_sequential(path, counts, problems):
    """Reads a possibly-truncated file from the start; returns the read error at the cut, if any."""
    from mcap.reader import NonSeekingReader
    from mcap_protobuf.decoder import DecoderFactory

    factory = DecoderFactory()
    decoders = {}
    with open(path, "rb") as f:
        messages = NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False)
        while True:
            try:
                schema, channel, message = next(messages)
            except StopIteration:
                return None
            except Exception as e:  # the cut: a record that runs past the end of the file
                return f"{type(e).__name__}: {e}"
            try:
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                decoder = decoders[channel.id]
                if decoder is None:
                    raise ValueError(f"no protobuf decoder for {channel.message_encoding!r}")
                decoded = decoder(message.data)
            except Exception as e:
                problems.append(f"{path}: {channel.topic} message {message.sequence}: {type(e).__name__}: {e}")
                continue
            check_decoded(path, schema, channel, message, decoded, counts, problems)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+", metavar="FILE.mcap", help="MCAP files to check")
    parser.add_argument(
        "--allow-truncated",
        action="store_true",
        help="read sequentially and accept a file cut by a crash (up to its last complete chunk)",
    )
    args = parser.parse_args(argv)

    try:
        import mcap.reader  # noqa: F401
        import mcap_protobuf.decoder  # noqa: F401
    except ImportError as e:
        print(f"check_mcap: {e} (pip install mcap mcap-protobuf-support)", file=sys.stderr)
        return 2

    files = {}
    topics = Counter()
    truncated = []
    failed = False
    for path in args.paths:
        counts, problems = Counter(), []
        try:
            if args.allow_truncated:
                cut = check_sequential(path, counts, problems)
                if cut is not None:
                    truncated.append(path)
                    print(f"check_mcap: {path}: truncated after {sum(counts.values())} messages ({cut})", file=sys.stderr)
            else:
                check_complete(path, counts, problems)
        except Exception as e:  # a read or decode error anywhere in the file
            problems.append(f"{path}: {type(e).__name__}: {e}")
        if not counts and not problems:
            problems.append(f"{path}: no messages")
        for problem in problems:
            print(f"check_mcap: {problem}", file=sys.stderr)
        failed |= bool(problems)
        files[path] = dict(sorted(counts.items()))
        topics.update(counts)

    report = {
        "files": files,
        "topics": dict(sorted(topics.items())),
        "messages": sum(topics.values()),
        "truncated": truncated,
    }
    print(json.dumps(report))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
