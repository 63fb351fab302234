"""The committed gRPC stubs are exactly what grpcio-tools generates from proto/magail.proto."""

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "python"))
from gen_proto import generate  # noqa: E402


def test_committed_stubs_match_the_proto(tmp_path):
    for fresh in generate(tmp_path):
        committed = REPO / "python" / "magail" / "_proto" / fresh.name
        assert committed.read_bytes() == fresh.read_bytes(), (
            f"{committed} is stale: run `python3 python/gen_proto.py` (grpcio-tools as pinned "
            "in python/requirements-test.txt) and commit the result"
        )
