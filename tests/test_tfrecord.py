"""TFRecord framing: CRC definition, round trip, and every corruption case names file, record, offset."""

from __future__ import annotations

import hashlib
import struct

import google_crc32c
import pytest

from data_prep.proto import scenario_pb2
from data_prep.scenarios import iter_scenarios
from data_prep.tfrecord import (
    Record,
    TFRecordError,
    encode_record,
    iter_records,
    masked_crc32c,
    write_records,
)

PAYLOADS = [b"first record", b"", b"\x00\xff" * 300, b"last"]


def _mask(crc: int) -> int:
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def test_crc32c_check_value_and_mask():
    assert google_crc32c.value(b"123456789") == 0xE3069283
    assert masked_crc32c(b"123456789") == _mask(0xE3069283)


def test_round_trip_offsets_and_layout(tmp_path):
    path = tmp_path / "a.tfrecord"
    assert write_records(path, PAYLOADS) == len(PAYLOADS)
    records = list(iter_records(path))
    assert [r.data for r in records] == PAYLOADS
    assert [r.index for r in records] == list(range(len(PAYLOADS)))
    expected_offsets, off = [], 0
    for p in PAYLOADS:
        expected_offsets.append(off)
        off += 16 + len(p)
    assert [r.offset for r in records] == expected_offsets
    raw = path.read_bytes()
    assert len(raw) == off
    # the framing written is exactly the documented layout
    p0 = PAYLOADS[0]
    assert raw[:8] == struct.pack("<Q", len(p0))
    assert raw[8:12] == struct.pack("<I", _mask(google_crc32c.value(raw[:8])))
    assert raw[12 : 12 + len(p0)] == p0
    assert raw[12 + len(p0) : 16 + len(p0)] == struct.pack("<I", _mask(google_crc32c.value(p0)))
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*tmp"))


def test_real_sample_framing_and_byte_identical_rewrite(womd_sample_file, tmp_path):
    raw = womd_sample_file.read_bytes()
    assert len(raw) == 952_963
    records = list(iter_records(womd_sample_file))
    assert len(records) == 1
    assert len(records[0].data) == 952_947 == len(raw) - 16
    out = tmp_path / "copy.tfrecord"
    write_records(out, [records[0].data])
    assert out.read_bytes() == raw  # our CRCs equal the ones in the official file
    digest = hashlib.sha256(out.read_bytes()).hexdigest()
    assert digest.startswith("953f907b") and digest.endswith("6510be3")


def test_reader_is_lazy(tmp_path):
    path = tmp_path / "a.tfrecord"
    write_records(path, PAYLOADS)
    raw = bytearray(path.read_bytes())
    raw[-1] ^= 0xFF  # last record's data CRC
    path.write_bytes(bytes(raw))
    it = iter_records(path)
    assert next(it).data == PAYLOADS[0]  # earlier records come out before the bad one is reached
    with pytest.raises(TFRecordError):
        list(it)


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    path = tmp_path / "a.tfrecord"

    def gen():
        yield b"one"
        raise RuntimeError("producer failed")

    with pytest.raises(RuntimeError):
        write_records(path, gen())
    assert list(tmp_path.iterdir()) == []


def _two_records(tmp_path):
    first = encode_record(b"good payload")
    second = encode_record(b"second payload, 32 bytes long...")
    return first, second


def _assert_error(exc: TFRecordError, path, record: int, offset: int, words: str):
    assert exc.path == str(path) and exc.record_index == record and exc.offset == offset
    text = str(exc)
    assert str(path) in text and f"record {record}" in text and f"offset {offset}" in text
    assert words in text, text


@pytest.mark.parametrize(
    "case, cut, words",
    [
        ("truncated_in_length", 5, "length field"),
        ("truncated_in_length_crc", 10, "length CRC"),
        ("truncated_in_data", 12 + 7, "truncated in the data"),
        ("truncated_in_data_crc", 12 + 32 + 2, "data CRC"),
    ],
)
def test_truncation_cases(tmp_path, case, cut, words):
    first, second = _two_records(tmp_path)
    path = tmp_path / f"{case}.tfrecord"
    path.write_bytes(first + second[:cut])
    with pytest.raises(TFRecordError) as info:
        list(iter_records(path))
    _assert_error(info.value, path, 1, len(first), words)
    assert "truncated" in str(info.value)


def test_bad_length_crc(tmp_path):
    first, second = _two_records(tmp_path)
    bad = bytearray(second)
    bad[9] ^= 0x01
    path = tmp_path / "badlen.tfrecord"
    path.write_bytes(first + bytes(bad))
    with pytest.raises(TFRecordError) as info:
        list(iter_records(path))
    _assert_error(info.value, path, 1, len(first), "bad length CRC")


def test_bad_data_crc(tmp_path):
    first, second = _two_records(tmp_path)
    bad = bytearray(second)
    bad[12 + 3] ^= 0x40  # flip a payload bit
    path = tmp_path / "baddata.tfrecord"
    path.write_bytes(first + bytes(bad))
    with pytest.raises(TFRecordError) as info:
        list(iter_records(path))
    _assert_error(info.value, path, 1, len(first), "bad data CRC")
    # verify=False reads the damaged payload as it is
    assert [r.data for r in iter_records(path, verify=False)][1] == bytes(bad[12:-4])


def test_empty_file(tmp_path):
    path = tmp_path / "empty.tfrecord"
    path.write_bytes(b"")
    with pytest.raises(TFRecordError) as info:
        list(iter_records(path))
    _assert_error(info.value, path, 0, 0, "empty file")


def test_missing_file(tmp_path):
    with pytest.raises(TFRecordError) as info:
        list(iter_records(tmp_path / "nope.tfrecord"))
    assert "nope.tfrecord" in str(info.value)


def _scenario_bytes(sid: str = "abc", with_targets: bool = True) -> bytes:
    s = scenario_pb2.Scenario(scenario_id=sid, current_time_index=10, timestamps_seconds=[0.0, 0.1])
    s.tracks.add(id=1, object_type=1).states.add(center_x=1.0, valid=True)
    if with_targets:
        s.tracks_to_predict.add(track_index=0)
    return s.SerializeToString()


def test_payload_not_a_scenario(tmp_path):
    path = tmp_path / "notscen.tfrecord"
    good = _scenario_bytes()
    write_records(path, [good, b"\xff\xff\xff garbage", b"\x08\x01"])
    it = iter_scenarios(path)
    record, scenario = next(it)
    assert isinstance(record, Record) and scenario.scenario_id == "abc"
    with pytest.raises(TFRecordError) as info:
        next(it)
    _assert_error(info.value, path, 1, 16 + len(good), "not a Scenario")
    # a payload that decodes as protobuf but is no Scenario (another message) is caught too
    path2 = tmp_path / "other.tfrecord"
    write_records(path2, [b"\x08\x01"])
    with pytest.raises(TFRecordError) as info:
        list(iter_scenarios(path2))
    _assert_error(info.value, path2, 0, 0, "not a Scenario")


@pytest.mark.parametrize("split", ["val", "test"])
def test_missing_tracks_to_predict(tmp_path, split):
    path = tmp_path / "nott.tfrecord"
    first = _scenario_bytes("a")
    write_records(path, [first, _scenario_bytes("b", with_targets=False)])
    with pytest.raises(TFRecordError) as info:
        list(iter_scenarios(path, split=split))
    _assert_error(info.value, path, 1, 16 + len(first), "tracks_to_predict")
    # the train split does not need them
    assert [s.scenario_id for _, s in iter_scenarios(path, split="train")] == ["a", "b"]
