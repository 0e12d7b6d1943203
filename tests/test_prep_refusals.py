"""Issue 13, prep: nothing wrong is reported as success; stale or mixed data is redone, never trusted.

Tiny inputs: variants of the real one-scenario WOMD sample (each prep of one file takes ~0.1 s).
"""

from __future__ import annotations

import errno
import gzip
import json

import numpy as np
import pytest

from data_prep import shards as shards_mod
from data_prep.prep import MergePending, PrepError, job_lock, merge_manifests, run_prep
from data_prep.proto import scenario_pb2
from data_prep.shards import ShardError, open_split, write_manifest
from data_prep.tfrecord import encode_record, iter_records, write_records
from flows.cli import main as flows_main


@pytest.fixture(scope="module")
def scenario(womd_sample_file):
    return scenario_pb2.Scenario.FromString(next(iter_records(womd_sample_file)).data)


def _variant(scenario, sid: str, heading_nan: bool = False) -> bytes:
    s = scenario_pb2.Scenario()
    s.CopyFrom(scenario)
    s.scenario_id = sid
    if heading_nan:
        target = s.tracks[s.tracks_to_predict[0].track_index]
        for state in target.states[:11]:
            if state.valid:
                state.heading = float("nan")
                break
    return s.SerializeToString()


def _ids(out) -> list[str]:
    return open_split(out).scenario_ids


def test_merge_failure_is_an_error_not_success(scenario, tmp_path, capsys):
    src = tmp_path / "in"
    src.mkdir()
    write_records(src / "a.tfrecord", [_variant(scenario, "same")])
    write_records(src / "b.tfrecord", [_variant(scenario, "same")])
    with pytest.raises(PrepError, match="'same' appears in") as info:
        run_prep(str(src / "*"), tmp_path / "out", "val", progress=False)
    assert not isinstance(info.value, MergePending)
    assert not (tmp_path / "out" / "manifest.json").exists()
    rc = flows_main(["prep", "--input", str(src / "*"), "--output", str(tmp_path / "cli"), "--split", "val",
                     "--no-progress"])
    assert rc == 1 and "'same' appears in" in capsys.readouterr().err


def test_skip_after_a_bad_length_goes_on_with_the_next_record(scenario, tmp_path):
    records = [encode_record(_variant(scenario, f"r{k}")) for k in range(6)]
    offset = sum(len(r) for r in records[:2])
    bad = bytearray(records[2])
    bad[3] ^= 0x40  # the length field of record 2: its length CRC fails, the framing is lost
    path = tmp_path / "bad.tfrecord"
    path.write_bytes(b"".join(records[:2]) + bytes(bad) + b"".join(records[3:]))
    man = run_prep(str(path), tmp_path / "out", "val", on_error="skip", progress=False)["manifest"]
    assert _ids(tmp_path / "out") == ["r0", "r1", "r3", "r4", "r5"]  # records 3-5 are not lost
    (sk,) = man["skipped"]
    assert sk["record"] == 2 and sk["offset"] == offset and "bad length CRC" in sk["error"]
    assert f"next valid record found at byte offset {offset + len(bad)}" in sk["error"]
    # the last record's length damaged: nothing follows, and the entry says so
    tail = tmp_path / "tail.tfrecord"
    tail.write_bytes(b"".join(records[:5]) + bytes([records[5][0] ^ 1]) + records[5][1:])
    man = run_prep(str(tail), tmp_path / "tail", "val", on_error="skip", progress=False)["manifest"]
    assert man["num_scenes"] == 5 and "unreadable" in man["skipped"][0]["error"]


@pytest.mark.parametrize("kind", ["gzip", "text"])
def test_gzip_or_text_input_is_named(scenario, tmp_path, kind):
    path = tmp_path / f"in.{kind}"
    raw = encode_record(_variant(scenario, "g"))
    path.write_bytes(gzip.compress(raw) if kind == "gzip" else b"scenario_id,x,y\n1,2,3\n" * 50)
    with pytest.raises(PrepError, match="not a TFRecord file: " + ("gzip-compressed" if kind == "gzip" else "it starts with text")):
        run_prep(str(path), tmp_path / "out", "val", progress=False)
    with pytest.raises(Exception, match="not a TFRecord file"):
        next(iter_records(path))


def test_resume_redoes_a_changed_input_or_setting(scenario, tmp_path):
    src = tmp_path / "in.tfrecord"
    write_records(src, [_variant(scenario, "old")])
    out = tmp_path / "out"
    run_prep(str(src), out, "val", progress=False)
    write_records(src, [_variant(scenario, "new")])  # same path, new content
    again = run_prep(str(src), out, "val", progress=False)
    assert again["files_skipped_as_done"] == 0 and _ids(out) == ["new"]
    before = open_split(out)[0]["map_types"].shape[0]
    fewer = run_prep(str(src), out, "val", max_map_segments=7, progress=False)
    assert fewer["files_skipped_as_done"] == 0
    assert fewer["manifest"]["created_by"]["max_map_segments"] == 7
    assert open_split(out)[0]["map_types"].shape[0] == 7 < before
    assert run_prep(str(src), out, "val", max_map_segments=7, progress=False)["files_skipped_as_done"] == 1


def test_array_job_never_merges_an_older_runs_record(scenario, tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    for f in range(2):
        write_records(src / f"p{f}.tfrecord", [_variant(scenario, f"old{f}")])
    out = tmp_path / "out"
    run_prep(str(src / "*"), out, "val", shard_index=0, num_shards=2, progress=False)
    assert "manifest" in run_prep(str(src / "*"), out, "val", shard_index=1, num_shards=2, progress=False)
    for f in range(2):  # new inputs: job 0 re-runs, job 1 has not yet
        write_records(src / f"p{f}.tfrecord", [_variant(scenario, f"new{f}")])
    write_records(src / "p2.tfrecord", [_variant(scenario, "new2")])
    first = run_prep(str(src / "*"), out, "val", shard_index=0, num_shards=2, progress=False)
    assert "other inputs or settings" in first["merge_pending"] and "manifest" not in first
    assert not (out / "manifest.json").exists()  # the old one no longer describes the directory
    with pytest.raises(MergePending):
        merge_manifests(out, 2)
    second = run_prep(str(src / "*"), out, "val", shard_index=1, num_shards=2, progress=False)
    assert _ids(out) == ["new0", "new1", "new2"] and second["manifest"]["num_scenes"] == 3
    # an input changed after its job finished: the merge refuses it (size/mtime differ)
    write_records(src / "p1.tfrecord", [_variant(scenario, "newer1"), _variant(scenario, "x")])
    with pytest.raises(MergePending, match="p1.tfrecord: changed since it was prepared"):
        merge_manifests(out, 2)


def test_foreign_files_are_refused_and_never_deleted(scenario, tmp_path, capsys):
    src = tmp_path / "in.tfrecord"
    write_records(src, [_variant(scenario, "a")])
    out = tmp_path / "out"
    out.mkdir()
    mine = out / "shard-00000-backup.txt"
    mine.write_text("a user's notes")
    rc = flows_main(["prep", "--input", str(src), "--output", str(out), "--split", "val", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "shard-00000-backup.txt" in err and "--overwrite" in err
    assert not (out / "manifest.json").exists()
    assert flows_main(["prep", "--input", str(src), "--output", str(out), "--split", "val", "--no-progress",
                       "--overwrite"]) == 0
    assert mine.read_text() == "a user's notes" and _ids(out) == ["a"]
    write_records(src, [_variant(scenario, "b")])  # a redo deletes the old shard, not the user's file
    assert flows_main(["prep", "--input", str(src), "--output", str(out), "--split", "val", "--no-progress",
                       "--overwrite"]) == 0
    assert mine.read_text() == "a user's notes" and _ids(out) == ["b"]
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert flows_main(["prep", "--input", str(src), "--output", str(afile), "--split", "val", "--no-progress"]) == 1
    assert "is a file, expected a directory" in capsys.readouterr().err


def test_a_second_prep_of_the_same_job_is_refused(scenario, tmp_path):
    src = tmp_path / "in.tfrecord"
    write_records(src, [_variant(scenario, "a")])
    out = tmp_path / "out"
    (out / ".prep").mkdir(parents=True)
    with job_lock(out, 0, 1), pytest.raises(PrepError, match="another `flows prep` is running"):
        run_prep(str(src), out, "val", progress=False)
    assert not (out / "manifest.json").exists()
    run_prep(str(src), out, "val", progress=False)  # the lock is gone with its holder
    assert _ids(out) == ["a"]


def test_full_disk_leaves_no_truncated_or_hidden_file(tmp_path, monkeypatch):
    target = tmp_path / "manifest.json"
    target.write_text('{"old": true}')

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(shards_mod.os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        write_manifest(tmp_path, {"new": True})
    assert json.loads(target.read_text()) == {"old": True}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]


def test_nan_heading_is_refused_where_it_enters(scenario, tmp_path):
    src = tmp_path / "in.tfrecord"
    write_records(src, [_variant(scenario, "ok"), _variant(scenario, "nanhead", heading_nan=True)])
    with pytest.raises(PrepError, match=r"'nanhead': field 'history' has a non-finite value nan .*column 'heading'"):
        run_prep(str(src), tmp_path / "fail", "val", progress=False)
    man = run_prep(str(src), tmp_path / "skip", "val", on_error="skip", progress=False)["manifest"]
    assert _ids(tmp_path / "skip") == ["ok"] and "heading" in man["skipped"][0]["error"]


@pytest.mark.parametrize("value", [0.0, float("nan")])
def test_bad_normalisation_std_names_the_manifest(scenario, tmp_path, value):
    src = tmp_path / "in.tfrecord"
    write_records(src, [_variant(scenario, "a")])
    out = tmp_path / "out"
    man = run_prep(str(src), out, "val", progress=False)["manifest"]
    std = np.asarray(man["normalization"]["std"])
    std[1, 5, 0] = value
    man["normalization"]["std"] = std.tolist()
    (out / "manifest.json").write_text(json.dumps(man))  # json writes NaN as NaN
    with pytest.raises(ShardError, match=r"manifest.json: normalization.std\[1\]\[5\]\[0\] is .*expected a finite value > 0"):
        open_split(out)
