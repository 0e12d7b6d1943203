"""`flows prep` on the real WOMD sample: shards, manifest, dump round trip, re-runs, corrupt records."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from data_prep import scenario_features as sf
from data_prep.prep import PrepError, merge_manifests, run_prep
from data_prep.proto import scenario_pb2
from data_prep.shards import ShardError, ShardReader, ShardWriter, open_split, sha256_file
from data_prep.tfrecord import encode_record, iter_records, write_records
from flows.cli import main as flows_main

SID = "637f20cafde22ff8"
POS_TOL = 1e-6  # m, issue 2: dumped global positions vs the raw proto values

CONTRACT = {  # key: (dtype, trailing shape), contracts section 2
    "origin": ("float64", ()), "track_ids": ("int64", ()), "object_types": ("int8", ()),
    "is_sdc": ("bool", ()), "is_interest": ("bool", ()), "history": ("float32", (11, 9)),
    "history_valid": ("bool", (11,)), "target_index": ("int64", ()), "target_difficulty": ("int8", ()),
    "future": ("float32", (80, 5)), "future_valid": ("bool", (80,)), "box_future": ("float32", (16, 5)),
    "box_future_valid": ("bool", (16,)), "map_points": ("float32", (20, 3)),
    "map_point_valid": ("bool", (20,)), "map_types": ("int8", ()), "map_feature_ids": ("int64", ()),
    "map_tl_state": ("int8", ()),
}


@pytest.fixture(scope="module")
def scenario(womd_sample_file):
    return scenario_pb2.Scenario.FromString(next(iter_records(womd_sample_file)).data)


@pytest.fixture(scope="module")
def val_dir(womd_sample_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("prep") / "val"
    run_prep(str(womd_sample_file), out, "val", progress=False)
    return out


def _variant(scenario, sid: str) -> bytes:
    s = scenario_pb2.Scenario()
    s.CopyFrom(scenario)
    s.scenario_id = sid
    return s.SerializeToString()


def test_scene_record_matches_contract(val_dir):
    scene = open_split(val_dir)[0]
    assert scene["scenario_id"] == SID
    assert set(scene) == set(CONTRACT) | {"scenario_id"}
    a, n, m = len(scene["track_ids"]), len(scene["target_index"]), len(scene["map_types"])
    lead = {"origin": 3, "target_index": n, "target_difficulty": n, "future": n, "future_valid": n}
    for key, (dtype, trailing) in CONTRACT.items():
        arr = scene[key]
        assert arr.dtype == np.dtype(dtype), key
        first = lead.get(key, m if key.startswith("map_") else a)
        assert arr.shape == (first, *trailing), key
    assert not scene["history_valid"].flags.writeable  # a read-only view into the memory map
    assert not scene["history"].flags.writeable  # rebuilt from fixed point, read-only too


def test_manifest_contents(val_dir, womd_sample_file):
    manifest = json.loads((val_dir / "manifest.json").read_text())
    assert manifest["schema_version"] == 2  # 2: fixed-point scene-frame x, y
    assert manifest["split"] == "val"
    assert manifest["num_scenes"] == 1 and manifest["num_targets"] == 3
    assert manifest["num_skipped_records"] == 0 and manifest["skipped"] == []
    (shard,) = manifest["shards"]
    path = val_dir / shard["name"]
    assert shard["num_scenes"] == 1
    assert shard["sha256"] == sha256_file(path) and shard["bytes"] == path.stat().st_size
    assert shard["bytes"] <= 300_000  # the per-scene budget on disk
    norm = manifest["normalization"]
    assert norm["types"] == ["VEHICLE", "PEDESTRIAN", "CYCLIST"]
    assert np.array(norm["mean"]).shape == (3, 80, 2) and np.array(norm["std"]).shape == (3, 80, 2)
    assert norm["count"] == [2, 1, 0]
    assert np.all(np.array(norm["std"]) >= 1e-3)
    assert str(womd_sample_file) in manifest["created_by"]["inputs"][0]


def _own_frame_future(scenario, track_index):
    """Future xy of a track in its own frame, from the proto's float64 values (independent path)."""
    st = scenario.tracks[track_index].states
    x0, y0, h = st[10].center_x, st[10].center_y, st[10].heading
    c, s = np.cos(h), np.sin(h)
    xy = np.array([(q.center_x - x0, q.center_y - y0) for q in st[11:]])
    valid = np.array([q.valid for q in st[11:]])
    return np.stack([c * xy[:, 0] + s * xy[:, 1], -s * xy[:, 0] + c * xy[:, 1]], -1), valid


def test_normalization_statistics_from_raw_proto(val_dir, scenario):
    norm = json.loads((val_dir / "manifest.json").read_text())["normalization"]
    mean, std = np.array(norm["mean"]), np.array(norm["std"])
    veh = [_own_frame_future(scenario, 43), _own_frame_future(scenario, 42)]
    xs = np.stack([v[0] for v in veh])  # [2, 80, 2]
    vs = np.stack([v[1] for v in veh])  # [2, 80]
    n = vs.sum(0)
    ref_mean = (xs * vs[..., None]).sum(0) / n[:, None]
    ref_std = np.sqrt(np.maximum(((xs - ref_mean) ** 2 * vs[..., None]).sum(0) / n[:, None], 0.0))
    np.testing.assert_allclose(mean[0], ref_mean, atol=2e-4)
    np.testing.assert_allclose(std[0], np.maximum(ref_std, 1e-3), atol=2e-4)
    ped, pv = _own_frame_future(scenario, 72)
    assert pv.all()
    np.testing.assert_allclose(mean[1], ped, atol=2e-4)  # one pedestrian: mean = its future
    np.testing.assert_allclose(std[1], 1e-3)  # ... and its std is floored
    # no cyclist target: pooled statistics over all three targets
    allx = np.concatenate([xs, ped[None]])
    allv = np.concatenate([vs, pv[None]])
    pooled = (allx * allv[..., None]).sum(0) / allv.sum(0)[:, None]
    np.testing.assert_allclose(mean[2], pooled, atol=2e-4)


def test_dump_round_trip_against_raw_proto(val_dir, scenario, tmp_path):
    out = tmp_path / "scene.npz"
    assert flows_main(["prep", "dump", "--data", str(val_dir), "--scenario-id", SID, "--out", str(out)]) == 0
    d = np.load(out)
    assert str(d["scenario_id"]) == SID
    x0, y0, h0 = d["origin"]
    sdc = scenario.tracks[82].states[10]
    assert (x0, y0) == (sdc.center_x, sdc.center_y)
    id_to_track = {t.id: t for t in scenario.tracks}
    for r, tid in enumerate(d["track_ids"]):
        st = id_to_track[int(tid)].states
        raw = np.array([(q.center_x, q.center_y) for q in st[:11]])
        valid = np.array([q.valid for q in st[:11]])
        np.testing.assert_array_equal(d["history_valid"][r], valid)
        got = d["history_xy"][r][valid]
        assert np.linalg.norm(got - raw[valid], axis=-1).max(initial=0.0) <= POS_TOL
        np.testing.assert_array_equal(d["history_xy"][r][~valid], 0.0)
        np.testing.assert_allclose(
            d["history_heading"][r][valid],
            np.angle(np.exp(1j * np.array([q.heading for q in st[:11]])[valid])), atol=1e-5)
    np.testing.assert_array_equal(d["target_track_ids"], [2320, 1676, 1675])
    for k, ti in enumerate([72, 43, 42]):
        st = scenario.tracks[ti].states[11:]
        raw = np.array([(q.center_x, q.center_y) for q in st])
        valid = np.array([q.valid for q in st])
        np.testing.assert_array_equal(d["future_valid"][k], valid)
        assert np.linalg.norm(d["future_xy"][k][valid] - raw[valid], axis=-1).max(initial=0.0) <= POS_TOL
    # map: every dumped point is one of its feature's raw points (to 1e-6 m), ends included
    raw_pts = {}
    for m in scenario.map_features:
        kind = m.WhichOneof("feature_data")
        sub = getattr(m, kind)
        pts = [sub.position] if kind == "stop_sign" else (
            sub.polyline if kind in ("lane", "road_line", "road_edge") else sub.polygon)
        raw_pts[m.id] = np.array([(q.x, q.y) for q in pts])
    used_ends = set()
    for j, fid in enumerate(d["map_feature_ids"]):
        raw = raw_pts[int(fid)]
        got = d["map_points_xy"][j][d["map_point_valid"][j]]
        dist = np.linalg.norm(got[:, None] - raw[None], axis=-1)
        assert dist.min(axis=1).max() <= POS_TOL, (j, fid)
        match = dist <= POS_TOL
        first_hit = match.argmax(axis=1)
        last_hit = match.shape[1] - 1 - match[:, ::-1].argmax(axis=1)
        if d["map_types"][j] < 18:  # polylines keep their point order (a closed loop ends on its start)
            order = np.append(first_hit[:-1], last_hit[-1])
            assert (np.diff(order) >= 0).all(), (j, fid)
        used_ends.update((int(fid), int(h)) for h in np.concatenate([first_hit, last_hit]))
    for fid, raw in raw_pts.items():
        assert (fid, 0) in used_ends and (fid, len(raw) - 1) in used_ends
    # ~1 m spacing inside lane segments (raw points are ~0.5 m apart)
    lane = d["map_types"] <= 3
    steps = np.linalg.norm(np.diff(d["map_points_xy"][lane], axis=1), axis=-1)
    both = d["map_point_valid"][lane][:, 1:] & d["map_point_valid"][lane][:, :-1]
    assert 0.85 < np.median(steps[both]) < 1.15


def test_test_split_has_no_future(womd_sample_file, tmp_path, val_dir):
    out = tmp_path / "test"
    summary = run_prep(str(womd_sample_file), out, "test", progress=False)
    assert summary["manifest"]["split"] == "test"
    test_scene, val_scene = open_split(out)[0], open_split(val_dir)[0]
    assert not test_scene["future_valid"].any() and not test_scene["future"].any()
    assert not test_scene["box_future_valid"].any()
    for key in ("history", "history_valid", "map_points", "target_index", "track_ids"):
        np.testing.assert_array_equal(test_scene[key], val_scene[key])
    # a real test-split file has only the 11 history states per track
    s = scenario_pb2.Scenario.FromString(next(iter_records(womd_sample_file)).data)
    for t in s.tracks:
        del t.states[11:]
    scene = sf.extract_scene(s, "test")
    np.testing.assert_array_equal(scene["history"], val_scene["history"])
    with pytest.raises(sf.SceneError, match="at least 91"):
        sf.extract_scene(s, "val")


def test_rerun_skips_complete_and_redoes_partial(womd_sample_file, tmp_path):
    out = tmp_path / "val"
    run_prep(str(womd_sample_file), out, "val", progress=False)
    shard = out / "shard-00000-000.shard"
    mtime = shard.stat().st_mtime_ns
    again = run_prep(str(womd_sample_file), out, "val", progress=False)
    assert again["files_skipped_as_done"] == 1 and again["new_scenes"] == 0
    assert shard.stat().st_mtime_ns == mtime
    # an interrupted run: the file's record is gone and a partial temp shard is left behind
    (out / ".prep" / "file-00000.json").unlink()
    shard.unlink()
    (out / "shard-00000-000.shard.tmp").write_bytes(b"FLOWSHD1 partial")
    redo = run_prep(str(womd_sample_file), out, "val", progress=False)
    assert redo["new_scenes"] == 1
    assert not list(out.glob("*.tmp"))
    assert open_split(out)[0]["scenario_id"] == SID
    # a listed shard whose bytes changed is redone too
    raw = bytearray(shard.read_bytes())
    raw[100] ^= 0xFF
    shard.write_bytes(bytes(raw))
    assert run_prep(str(womd_sample_file), out, "val", progress=False)["new_scenes"] == 1
    open_split(out, verify=True)


def test_sha256_mismatch_is_a_clear_error(val_dir, tmp_path):
    import shutil

    copy = tmp_path / "val"
    shutil.copytree(val_dir, copy)
    shard = copy / "shard-00000-000.shard"
    raw = bytearray(shard.read_bytes())
    raw[200] ^= 0x01
    shard.write_bytes(bytes(raw))
    expected = json.loads((copy / "manifest.json").read_text())["shards"][0]["sha256"]
    with pytest.raises(ShardError) as info:
        open_split(copy)
    text = str(info.value)
    assert "shard-00000-000.shard" in text and "sha256 mismatch" in text
    assert expected in text and sha256_file(shard) in text
    open_split(copy, verify=False)  # still opens when asked not to check


def _corrupt_file(scenario, path):
    a, b = _variant(scenario, "scene-a"), _variant(scenario, "scene-b")
    bad = bytearray(encode_record(b))
    bad[40] ^= 0x10  # damage the payload: bad data CRC
    c = _variant(scenario, "scene-c")
    path.write_bytes(encode_record(a) + bytes(bad) + encode_record(c))
    return len(encode_record(a))


def test_corrupt_record_skip_or_fail(scenario, tmp_path):
    src = tmp_path / "in" / "bad.tfrecord"
    src.parent.mkdir()
    offset = _corrupt_file(scenario, src)
    with pytest.raises(PrepError) as info:
        run_prep(str(src), tmp_path / "fail", "val", on_error="fail", progress=False)
    text = str(info.value)
    assert str(src) in text and "record 1" in text and f"offset {offset}" in text
    assert not (tmp_path / "fail" / "manifest.json").exists()
    assert not list((tmp_path / "fail").glob("*.shard*"))  # nothing half-written
    summary = run_prep(str(src), tmp_path / "skip", "val", on_error="skip", progress=False)
    man = summary["manifest"]
    assert man["num_scenes"] == 2 and man["num_skipped_records"] == 1
    (sk,) = man["skipped"]
    assert sk["file"] == str(src) and sk["record"] == 1 and sk["offset"] == offset
    assert "data CRC" in sk["error"]
    split = open_split(tmp_path / "skip")
    assert [split[i]["scenario_id"] for i in range(len(split))] == ["scene-a", "scene-c"]
    assert split.index_of("scene-c") == 1


def test_cli_exit_code_on_corrupt_record(scenario, tmp_path, capsys):
    src = tmp_path / "bad.tfrecord"
    _corrupt_file(scenario, src)
    rc = flows_main(["prep", "--input", str(src), "--output", str(tmp_path / "o"), "--split", "val",
                     "--no-progress"])
    assert rc == 1
    assert "record 1" in capsys.readouterr().err


def test_sharded_jobs_merge_and_chunks(scenario, tmp_path):
    inputs = tmp_path / "in"
    inputs.mkdir()
    for f in range(3):
        write_records(inputs / f"part-{f}.tfrecord", [_variant(scenario, f"s{f}-{k}") for k in range(2)])
    out = tmp_path / "train"
    first = run_prep(str(inputs / "*.tfrecord"), out, "train", shard_index=0, num_shards=2,
                     scenes_per_shard=1, progress=False)
    assert "merge_pending" in first and not (out / "manifest.json").exists()
    with pytest.raises(PrepError, match="shard-index 1"):
        merge_manifests(out, 2)
    second = run_prep(str(inputs / "*.tfrecord"), out, "train", shard_index=1, num_shards=2,
                      scenes_per_shard=1, progress=False)
    man = second["manifest"]
    assert man["num_scenes"] == 6 and man["num_targets"] == 18
    # files 0 and 2 went to job 0, file 1 to job 1; one scene per shard; input order kept
    assert [s["name"] for s in man["shards"]] == [f"shard-{f:05d}-{c:03d}.shard" for f in range(3) for c in range(2)]
    split = open_split(out)
    assert split.scenario_ids == [f"s{f}-{k}" for f in range(3) for k in range(2)]
    assert man["normalization"]["count"] == [12, 6, 0]
    before = (out / "manifest.json").read_bytes()
    merge_manifests(out, 2)
    assert json.loads((out / "manifest.json").read_bytes()) == json.loads(before)


def test_workers_give_the_same_shards(scenario, tmp_path):
    inputs = tmp_path / "in"
    inputs.mkdir()
    for f in range(2):
        write_records(inputs / f"p{f}.tfrecord", [_variant(scenario, f"w{f}")])
    one = run_prep(str(inputs / "*"), tmp_path / "one", "val", workers=1, progress=False)["manifest"]
    two = run_prep(str(inputs / "*"), tmp_path / "two", "val", workers=2, progress=False)["manifest"]
    assert [s["sha256"] for s in one["shards"]] == [s["sha256"] for s in two["shards"]]


def test_shard_writer_reader_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    scenes = []
    path = tmp_path / "x.shard"
    with ShardWriter(path) as w:
        for i in range(4):
            scene = {"scenario_id": f"ü-{i}", "a": rng.normal(size=(i, 11, 9)).astype(np.float32),
                     "b": rng.integers(0, 9, size=(i + 2,)).astype(np.int8), "c": rng.random((3,)) > 0.5}
            scenes.append(scene)
            w.add(scene)
        assert not path.exists()  # only the temp name exists until close
    r = ShardReader(path)
    assert len(r) == 4 and r.scenario_ids == [s["scenario_id"] for s in scenes]
    for i in (3, 0, 2, 1):
        for k, v in scenes[i].items():
            if k == "scenario_id":
                assert r[i][k] == v
            else:
                assert r[i][k].dtype == v.dtype and r[i][k].shape == v.shape
                np.testing.assert_array_equal(r[i][k], v)
    with pytest.raises(ShardError, match="field 'a'"):
        w2 = ShardWriter(tmp_path / "y.shard")
        w2.add(scenes[1])
        w2.add({**scenes[2], "a": np.zeros((1, 11, 8), np.float32)})
    w2.abort()
    assert sorted(os.listdir(tmp_path)) == ["x.shard"]


def test_empty_shard_and_scene_without_map(tmp_path):
    s = scenario_pb2.Scenario(scenario_id="bare", current_time_index=10, sdc_track_index=0)
    t = s.tracks.add(id=5, object_type=1)
    for k in range(91):
        t.states.add(center_x=float(k), valid=True)
    scene = sf.extract_scene(s, "train")  # no map, no tracks_to_predict: allowed for train
    assert scene["map_points"].shape == (0, 20, 3) and scene["future"].shape == (0, 80, 5)
    with ShardWriter(tmp_path / "one.shard") as w:
        w.add(scene)
    back = ShardReader(tmp_path / "one.shard")[0]
    assert back["map_points"].shape == (0, 20, 3)
    np.testing.assert_array_equal(back["history"], scene["history"])
    ShardWriter(tmp_path / "empty.shard").close()
    assert len(ShardReader(tmp_path / "empty.shard")) == 0


def test_fixed_point_positions_from_raw_proto(scenario, val_dir):
    """Scene-frame x, y are whole micrometres of the float64 value; shards give back the same arrays."""
    scene = sf.extract_scene(scenario, "val")
    x0, y0, h0 = scene["origin"]
    c, s = np.cos(h0), np.sin(h0)
    tracks = [scenario.tracks[int(i)] for i in range(len(scenario.tracks))]
    kept = {t.id: t for t in tracks}
    raw = np.array([[(q.center_x, q.center_y) for q in kept[int(tid)].states[:11]] for tid in scene["track_ids"]])
    valid = scene["history_valid"]
    rel = raw - [x0, y0]
    want = np.stack([c * rel[..., 0] + s * rel[..., 1], c * rel[..., 1] - s * rel[..., 0]], -1) * 1e6
    um = scene["history_xy_um"]
    assert um.dtype == np.int32 and um.shape == scene["history"].shape[:2] + (2,)
    assert np.abs(um[valid] - want[valid]).max() <= 0.5 + 1e-6 and not um[~valid].any()
    for name in ("history", "future", "box_future", "map_points"):
        xy_um = scene[name + "_xy_um"]
        np.testing.assert_array_equal(scene[name][..., :2], (xy_um * 1e-6).astype(np.float32))
    stored = open_split(val_dir)
    assert stored.manifest["schema_version"] == 2
    back, exact = stored[0], stored.get(0, exact=True)
    for key, value in back.items():
        if key != "scenario_id":
            assert value.dtype == scene[key].dtype and np.array_equal(value, scene[key]), key
    for name in ("history", "future", "box_future", "map_points"):
        assert exact[name].dtype == np.float64
        np.testing.assert_array_equal(exact[name][..., :2], scene[name + "_xy_um"] / 1e6)
        np.testing.assert_array_equal(exact[name][..., 2:], back[name][..., 2:])
    assert stored.shards[0].footer["xy_fixed_point_um"] == ["box_future", "future", "history", "map_points"]


def test_position_out_of_fixed_point_range_is_a_scene_error():
    s = scenario_pb2.Scenario(scenario_id="far", current_time_index=10, sdc_track_index=0)
    for tid, x in ((1, 100.0), (2, 100.0 + 2148.0)):
        t = s.tracks.add(id=tid, object_type=1)
        for _ in range(91):
            t.states.add(center_x=x, valid=True)
    with pytest.raises(sf.SceneError, match=r"'far'.*'history'.*2148\.0 m is outside"):
        sf.extract_scene(s, "train")
    s.tracks[1].states[3].valid = False  # only the future is far now
    for k in range(11):
        s.tracks[1].states[k].center_x = 150.0
    s.tracks_to_predict.add(track_index=1)
    with pytest.raises(sf.SceneError, match=r"'far'.*'future'"):
        sf.extract_scene(s, "val")
    for k in range(91):
        s.tracks[1].states[k].center_x = 150.0
    lane = s.map_features.add(id=7).lane
    lane.polyline.add(x=100.0, y=-2200.0)
    with pytest.raises(sf.SceneError, match=r"'far'.*'map_points'.*-2200\.0 m"):
        sf.extract_scene(s, "val")


def test_writer_refuses_positions_edited_after_extraction(scenario, tmp_path):
    scene = sf.extract_scene(scenario, "val")
    edited = {**scene, "history": scene["history"] + np.float32(0.25)}
    with pytest.raises(ShardError, match=r"'history'.*history_xy_um"):
        with ShardWriter(tmp_path / "bad.shard") as w:
            w.add(edited)
    assert not (tmp_path / "bad.shard").exists()
    # without the _xy_um keys the float32 arrays are stored as given
    hand = {k: v for k, v in edited.items() if not k.endswith("_xy_um")}
    with ShardWriter(tmp_path / "hand.shard") as w:
        w.add(hand)
    r = ShardReader(tmp_path / "hand.shard")
    assert r.footer["xy_fixed_point_um"] == []
    np.testing.assert_array_equal(r[0]["history"], edited["history"])
    assert r.get(0, exact=True)["history"].dtype == np.float64
