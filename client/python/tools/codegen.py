"""Generates ``grl_client/_gen/grl_pb2.py`` from ``proto/grl/v1/grl.proto`` (a development tool:
it is not part of the installed package).

The generated module is committed; ``tests/test_proto_drift.py`` regenerates it into a
temporary directory with this same function and fails when it differs, so the Python code
cannot drift from the wire contract. Regenerate after editing the proto with::

    python tools/codegen.py            # from client/python, with grpcio-tools installed

No gRPC stub module is generated: ``grl_client.client.GrpcClient`` calls each method by the
path and message types the descriptor names, so a new RPC changes this one file only.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

#: The proto file, relative to the proto root (it is registered under this name).
PROTO_FILE = "grl/v1/grl.proto"
#: The generated files, relative to the output directory.
GENERATED = ("grl_pb2.py",)


#: ``client/python``, found from this file inside ``client/python/tools``.
PACKAGE_ROOT = Path(__file__).resolve().parents[1]


def default_proto_root() -> Path:
    """``<repo>/proto``."""
    return PACKAGE_ROOT.parents[1] / "proto"


def default_out_dir() -> Path:
    """``client/python/src/grl_client/_gen``, where the committed modules live."""
    return PACKAGE_ROOT / "src" / "grl_client" / "_gen"


def generate(proto_root: Path, out_dir: Path) -> list[Path]:
    """Runs grpcio-tools' protoc on ``proto_root/grl/v1/grl.proto`` and writes the generated
    module into ``out_dir``. Returns its path in a list. Raises ``RuntimeError`` when protoc fails."""
    from grpc_tools import protoc  # only needed for generation
    import grpc_tools

    proto_root = Path(proto_root)
    out_dir = Path(out_dir)
    if not (proto_root / PROTO_FILE).is_file():
        raise FileNotFoundError(f"{proto_root / PROTO_FILE} does not exist")
    include = Path(grpc_tools.__file__).resolve().parent / "_proto"
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{proto_root}",
            f"-I{include}",
            f"--python_out={tmp}",
            PROTO_FILE,
        ]
        rc = protoc.main(args)
        if rc != 0:
            raise RuntimeError(f"protoc failed with exit code {rc}: {' '.join(args)}")
        out_dir.mkdir(parents=True, exist_ok=True)
        written = []
        for name in GENERATED:
            src = Path(tmp) / "grl" / "v1" / name
            dst = out_dir / name
            dst.write_text(src.read_text())
            written.append(dst)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--proto-root", type=Path, default=default_proto_root())
    parser.add_argument("--out", type=Path, default=default_out_dir())
    args = parser.parse_args(argv)
    for path in generate(args.proto_root, args.out):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
