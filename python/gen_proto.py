#!/usr/bin/env python3
"""Regenerates the committed gRPC stubs `magail/_proto/magail_pb2{,_grpc}.py` from
`proto/magail.proto` with grpcio-tools (pinned in `python/test.sh`, whose tests check that the
committed files equal a fresh generation byte for byte).

Why committed rather than generated at build time: maturin has no Python build hook, so a
build-time step would make `cargo`/`maturin` depend on grpcio-tools (a protoc inside a wheel)
on every machine that builds the package; committed stubs need only the grpcio and protobuf
runtimes, and the test makes a stale stub fail CI.

Usage: python3 python/gen_proto.py [OUT_DIR]   (default: python/, i.e. in place)
"""

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO = HERE.parent / "proto"


def generate(out: Path) -> list[Path]:
    from grpc_tools import protoc  # noqa: PLC0415

    out.mkdir(parents=True, exist_ok=True)
    # The virtual include path places the file inside the package, so the generated service
    # module imports `magail._proto.magail_pb2` instead of a top-level `magail_pb2`.
    args = [
        "protoc",
        f"-Imagail/_proto={PROTO}",
        f"--python_out={out}",
        f"--grpc_python_out={out}",
        "magail/_proto/magail.proto",
    ]
    if protoc.main(args) != 0:
        raise RuntimeError("protoc failed: " + " ".join(args))
    return [out / "magail" / "_proto" / n for n in ("magail_pb2.py", "magail_pb2_grpc.py")]


if __name__ == "__main__":
    for p in generate(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE):
        print(p)
