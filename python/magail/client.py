"""A small client of the learner's gRPC service (`magail.v1.Learner`, `proto/magail.proto`):
`status()`, `evaluate(...)` and `snapshot()`, the current policy's weights as numpy arrays.

Needs the `client` extra: grpcio, protobuf and safetensors.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlparse

import grpc
from google.protobuf.descriptor import FieldDescriptor
from safetensors.numpy import load as _load_safetensors

from ._proto import magail_pb2 as pb
from ._proto import magail_pb2_grpc as pb_grpc

# The learner's own limits (proto/magail.proto: SnapshotChunk).
CHUNK_BYTES = 1 << 20
MAX_SNAPSHOT_BYTES = 1 << 30


class LearnerError(RuntimeError):
    """A call the learner refused or could not answer; `code` is the grpc.StatusCode."""

    def __init__(self, method: str, code: grpc.StatusCode, details: str):
        super().__init__(f"{method} failed: {code.name}: {details}")
        self.method, self.code, self.details = method, code, details


class SnapshotError(ValueError):
    """The snapshot stream broke the protocol (order, count, size or checksum)."""


@dataclass(frozen=True)
class Snapshot:
    """A policy snapshot: its version, tensors (name -> numpy array, F32 or F64 as stored),
    the safetensors metadata (format, kind, config JSON, crc32, ...) and the raw bytes, which
    are a file `magail eval --checkpoint` reads."""

    version: int
    tensors: dict[str, Any]
    metadata: dict[str, str]
    raw: bytes


def _to_dict(msg) -> dict[str, Any]:
    """A message as plain Python values: enums by name, absent optional fields as None,
    64-bit integers as ints (protobuf's JSON mapping would make them strings)."""
    out: dict[str, Any] = {}
    for f in msg.DESCRIPTOR.fields:
        v = getattr(msg, f.name)
        # protobuf >= 7 has `is_repeated`; `label` is gone there.
        repeated = (
            f.is_repeated if hasattr(f, "is_repeated") else f.label == FieldDescriptor.LABEL_REPEATED
        )
        if f.has_presence and not repeated and not msg.HasField(f.name):
            out[f.name] = None
        elif f.type == FieldDescriptor.TYPE_MESSAGE:
            out[f.name] = [_to_dict(x) for x in v] if repeated else _to_dict(v)
        elif f.type == FieldDescriptor.TYPE_ENUM:
            name = f.enum_type.values_by_number
            conv = lambda x: name[x].name if x in name else x  # noqa: E731
            out[f.name] = [conv(x) for x in v] if repeated else conv(v)
        else:
            out[f.name] = list(v) if repeated else v
    return out


def parse_snapshot(raw: bytes, version: int) -> Snapshot:
    """Tensors and metadata of safetensors bytes."""
    if len(raw) < 8:
        raise SnapshotError(f"snapshot of {len(raw)} bytes is not a safetensors file")
    (n,) = struct.unpack("<Q", raw[:8])
    if n > len(raw) - 8:
        raise SnapshotError(f"safetensors header of {n} bytes exceeds the snapshot")
    try:
        header = json.loads(raw[8 : 8 + n])
    except ValueError as e:
        raise SnapshotError(f"safetensors header is not JSON: {e}") from None
    return Snapshot(version, _load_safetensors(raw), dict(header.get("__metadata__", {})), raw)


class LearnerClient:
    """`LearnerClient("http://127.0.0.1:50051", token=None, tls_ca=None)`.

    `token` is the learner's shared token (`--auth-token` / MAGAIL_TOKEN), sent as
    `authorization: Bearer ...` on every call. `https://` URLs use TLS, trusting the PEM CA
    file `tls_ca` (or the system's roots without it). Every call takes a `timeout` (s).
    """

    def __init__(self, url: str, token: str | None = None, tls_ca: str | None = None):
        u = urlparse(url if "://" in url else f"http://{url}")
        if u.scheme not in ("http", "https") or not u.hostname or u.port is None:
            raise ValueError(f"learner URL must be http(s)://HOST:PORT, got {url!r}")
        if tls_ca is not None and u.scheme != "https":
            raise ValueError("tls_ca given but the URL is not https://")
        if token is not None and (not token or any(c in token for c in "\r\n")):
            raise ValueError("token must be a non-empty single-line string")
        target = f"{u.hostname}:{u.port}" if ":" not in u.hostname else f"[{u.hostname}]:{u.port}"
        options = [("grpc.max_receive_message_length", 4 * CHUNK_BYTES)]
        if u.scheme == "https":
            roots = None
            if tls_ca is not None:
                with open(tls_ca, "rb") as f:
                    roots = f.read()
            creds = grpc.ssl_channel_credentials(root_certificates=roots)
            self._channel = grpc.secure_channel(target, creds, options=options)
        else:
            self._channel = grpc.insecure_channel(target, options=options)
        self._metadata = [("authorization", f"Bearer {token}")] if token else []
        self._stub = pb_grpc.LearnerStub(self._channel)
        self.url = url

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> LearnerClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method: str, request, timeout: float):
        try:
            return getattr(self._stub, method)(request, timeout=timeout, metadata=self._metadata)
        except grpc.RpcError as e:
            raise LearnerError(method, e.code(), e.details()) from None

    def status(self, timeout: float = 10.0) -> dict[str, Any]:
        """Iteration, policy version, phase, actors and trajectory counters."""
        return _to_dict(self._call("Status", pb.StatusRequest(), timeout))

    def evaluate(
        self,
        episodes: int = 20,
        seed: int = 0,
        *,
        version: int | None = None,
        checkpoint: str | None = None,
        scenario: str = "",
        layout: str = "",
        traffic_cars: int | None = None,
        speed_limit: float | None = None,
        frames: int = 0,
        expert: str = "",
        start: str = "",
        timeout: float = 600.0,
    ) -> dict[str, Any]:
        """Evaluates the current policy (or `version`, or a `checkpoint` path under the
        learner's run directory) on `episodes` seeds from `seed`, against the experts on the
        same seeds, in the world `scenario` ("default", "oval", "technical", "dense",
        "fast-traffic", as `magail eval --scenario`) with `layout`, `traffic_cars` and
        `speed_limit` overriding it, episodes starting `start` ("before-merge", the protocol
        and the default, "near-merge" or "anywhere"): `{policy_version, episodes, frames, kl, policy, expert,
        seconds, world}` (`world` describes what was driven)."""
        if version is not None and checkpoint is not None:
            raise ValueError("give version or checkpoint, not both")
        req = pb.EvaluateRequest(
            episodes=episodes,
            seed=seed,
            scenario=scenario,
            layout=layout,
            frames=frames,
            expert=expert,
            start=start,
        )
        if traffic_cars is not None:
            req.traffic_cars = traffic_cars
        if speed_limit is not None:
            req.speed_limit = speed_limit
        if version is not None:
            req.version = version
        if checkpoint is not None:
            req.checkpoint = checkpoint
        return _to_dict(self._call("Evaluate", req, timeout))

    def snapshot(self, have_version: int = 0, timeout: float = 60.0) -> Snapshot:
        """Downloads the learner's newest snapshot newer than `have_version`, checking chunk
        order, count, length and CRC-32 as the actors do, and decodes it with safetensors."""
        req = pb.WatchSnapshotsRequest(actor_id=0, have_version=have_version)
        stream = self._stub.WatchSnapshots(req, timeout=timeout, metadata=self._metadata)
        parts: list[bytes] = []
        head = None
        try:
            for event in stream:
                if event.HasField("goodbye"):
                    g = event.goodbye
                    raise LearnerError(
                        "WatchSnapshots",
                        grpc.StatusCode.UNAVAILABLE,
                        f"the learner said goodbye ({pb.GoodbyeReason.Name(g.reason)}): {g.message}",
                    )
                c = event.chunk
                if c.index == 0:
                    # A newer snapshot can start before the last one finished (slow watcher).
                    parts, head = [], (c.version, c.count, c.total_bytes, c.crc32)
                    want = max(1, -(-c.total_bytes // CHUNK_BYTES))
                    if c.total_bytes > MAX_SNAPSHOT_BYTES or c.count != want:
                        raise SnapshotError(
                            f"snapshot v{c.version}: {c.count} chunks for {c.total_bytes} bytes"
                        )
                elif head is None or (c.version, c.count, c.total_bytes, c.crc32) != head:
                    raise SnapshotError(f"chunk {c.index} of v{c.version} out of sequence")
                if c.index != len(parts) or len(c.data) > CHUNK_BYTES:
                    raise SnapshotError(f"chunk {c.index} of v{c.version} out of order or too big")
                parts.append(c.data)
                if len(parts) == head[1]:
                    raw = b"".join(parts)
                    if len(raw) != head[2]:
                        raise SnapshotError(f"v{head[0]}: {len(raw)} bytes, {head[2]} announced")
                    if zlib.crc32(raw) != head[3]:
                        raise SnapshotError(f"v{head[0]}: CRC-32 mismatch")
                    return parse_snapshot(raw, head[0])
        except grpc.RpcError as e:
            raise LearnerError("WatchSnapshots", e.code(), e.details()) from None
        finally:
            stream.cancel()
        raise SnapshotError("the snapshot stream ended before a snapshot was complete")
