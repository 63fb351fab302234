"""TensorBoard event files written by `magail_learner::tensorboard` (through the
`tensorboard_from_metrics` example, from a real run's metrics.jsonl), read back twice: by a
pure-Python TFRecord reader that checks both masked CRC-32Cs of every record, and by
TensorBoard's own event-file loader."""

import json
import struct

import pytest

from conftest import run


def _crc32c_table():
    t = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        t.append(c)
    return t


_T = _crc32c_table()


def crc32c(data: bytes) -> int:
    c = 0xFFFFFFFF
    for b in data:
        c = _T[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def masked(data: bytes) -> int:
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def records(raw: bytes):
    off = 0
    while off < len(raw):
        (n,) = struct.unpack_from("<Q", raw, off)
        (lcrc,) = struct.unpack_from("<I", raw, off + 8)
        assert lcrc == masked(raw[off : off + 8]), f"length CRC at byte {off}"
        data = raw[off + 12 : off + 12 + n]
        assert len(data) == n, "truncated record"
        (dcrc,) = struct.unpack_from("<I", raw, off + 12 + n)
        assert dcrc == masked(data), f"payload CRC at byte {off}"
        yield data
        off += 16 + n


def test_crc32c_check_value():
    assert crc32c(b"123456789") == 0xE3069283


def test_event_file_of_a_real_run(tiny_run, tb_example, tmp_path):
    lines = [json.loads(l) for l in (tiny_run / "metrics.jsonl").read_text().splitlines() if l]
    assert lines, "the tiny run logged no iteration"
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.jsonl").write_text((tiny_run / "metrics.jsonl").read_text())
    out = run([tb_example, run_dir]).stdout.strip()
    files = list(run_dir.glob("events.out.tfevents.*"))
    assert [str(f) for f in files] == [out]
    raw = files[0].read_bytes()
    recs = list(records(raw))
    assert len(recs) == 1 + len(lines)
    assert b"brain.Event:2" in recs[0]

    # TensorBoard's own reader: the accumulator behind its scalar dashboard.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run_dir))
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    want = {k for k, v in lines[0].items() if k not in ("iteration", "trpo")}
    want |= {f"trpo/{k}" for k in lines[0]["trpo"]}
    assert tags == want
    for tag in tags:
        series = ea.Scalars(tag)
        assert [e.step for e in series] == [line["iteration"] for line in lines]
        for e, line in zip(series, lines):
            v = line["trpo"][tag[5:]] if tag.startswith("trpo/") else line[tag]
            # Stored as float32, TensorBoard's simple_value.
            assert e.value == pytest.approx(float(v), rel=1e-6, abs=1e-30), (tag, e.step)


def test_corrupt_event_file_is_detected(tiny_run, tb_example, tmp_path):
    (tmp_path / "metrics.jsonl").write_text((tiny_run / "metrics.jsonl").read_text())
    run([tb_example, tmp_path])
    f = next(tmp_path.glob("events.out.tfevents.*"))
    raw = bytearray(f.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    with pytest.raises(AssertionError, match="CRC"):
        list(records(bytes(raw)))
