"""Generates ``grl_client/_gen/grl_pb2.py`` and ``grl_pb2_grpc.py`` from ``proto/grl/v1/grl.proto``
(a development tool: it is not part of the installed package).

The generated modules are committed; ``tests/test_proto_drift.py`` regenerates them into a
temporary directory with this same function and fails when they differ, so the Python code
cannot drift from the wire contract. Regenerate after editing the proto with::

    python tools/codegen.py            # from client/python, with grpcio-tools installed

protoc names the gRPC module's import of the messages after the proto's package path
(``from grl.v1 import grl_pb2``); that line is rewritten into a relative import so that the
code lives inside ``grl_client._gen`` instead of claiming a top-level ``grl`` package.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

#: The proto file, relative to the proto root (it is registered under this name).
PROTO_FILE = "grl/v1/grl.proto"
#: The generated files, relative to the output directory.
GENERATED = ("grl_pb2.py", "grl_pb2_grpc.py")

_ABSOLUTE_IMPORT = "from grl.v1 import grl_pb2 as grl_dot_v1_dot_grl__pb2"
_RELATIVE_IMPORT = "from . import grl_pb2 as grl_dot_v1_dot_grl__pb2"


#: ``client/python``, found from this file inside ``client/python/tools``.
PACKAGE_ROOT = Path(__file__).resolve().parents[1]


def default_proto_root() -> Path:
    """``<repo>/proto``."""
    return PACKAGE_ROOT.parents[1] / "proto"


def default_out_dir() -> Path:
    """``client/python/src/grl_client/_gen``, where the committed modules live."""
    return PACKAGE_ROOT / "src" / "grl_client" / "_gen"


def generate(proto_root: Path, out_dir: Path) -> list[Path]:
    """Runs grpcio-tools' protoc on ``proto_root/grl/v1/grl.proto`` and writes the two modules
    into ``out_dir``. Returns their paths. Raises ``RuntimeError`` when protoc fails."""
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
            f"--grpc_python_out={tmp}",
            PROTO_FILE,
        ]
        rc = protoc.main(args)
        if rc != 0:
            raise RuntimeError(f"protoc failed with exit code {rc}: {' '.join(args)}")
        out_dir.mkdir(parents=True, exist_ok=True)
        written = []
        for name in GENERATED:
            src = Path(tmp) / "grl" / "v1" / name
            text = src.read_text()
            if name == "grl_pb2_grpc.py":
                if _ABSOLUTE_IMPORT not in text:
                    raise RuntimeError(f"unexpected import line in generated {name}")
                text = text.replace(_ABSOLUTE_IMPORT, _RELATIVE_IMPORT)
            dst = out_dir / name
            dst.write_text(text)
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
