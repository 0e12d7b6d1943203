"""Scenario protos from TFRecord files, with errors that name the file, record and offset."""

from __future__ import annotations

import os
from collections.abc import Iterator

from google.protobuf.message import DecodeError

from data_prep.proto import scenario_pb2
from data_prep.tfrecord import Record, TFRecordError, iter_records

SPLITS = ("train", "val", "test")


def parse_scenario(path: str | os.PathLike, record: Record, split: str | None = None) -> scenario_pb2.Scenario:
    """Parse one record's payload as a Scenario and check it suits `split`."""
    try:
        scenario = scenario_pb2.Scenario.FromString(record.data)
    except DecodeError as exc:
        raise TFRecordError(path, record.index, record.offset, f"payload is not a Scenario proto: {exc}") from exc
    check_scenario(path, record, scenario, split)
    return scenario


def check_scenario(
    path: str | os.PathLike, record: Record, scenario: scenario_pb2.Scenario, split: str | None,
    num_tracks: int | None = None,
) -> None:
    """TFRecordError unless a parsed payload is a Scenario that suits `split`; `num_tracks` stands for
    len(scenario.tracks) when its tracks were decoded apart (`data_prep.wire_scenario`)."""
    has_tracks = bool(scenario.tracks) if num_tracks is None else num_tracks > 0
    # a payload of another message type may still decode (unknown fields are kept); these
    # are the fields every WOMD scenario has
    if not scenario.scenario_id or not has_tracks or not scenario.timestamps_seconds:
        missing = [
            name
            for name, present in (
                ("scenario_id", bool(scenario.scenario_id)),
                ("tracks", has_tracks),
                ("timestamps_seconds", bool(scenario.timestamps_seconds)),
            )
            if not present
        ]
        raise TFRecordError(
            path, record.index, record.offset,
            f"payload is not a Scenario proto ({len(record.data)} bytes; lacks {', '.join(missing)})",
        )
    if split is not None:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if split in ("val", "test") and not scenario.tracks_to_predict:
            raise TFRecordError(
                path, record.index, record.offset,
                f"scenario {scenario.scenario_id!r} has no tracks_to_predict (required for the {split} split)",
            )


def iter_scenarios(
    path: str | os.PathLike, split: str | None = None, verify: bool = True
) -> Iterator[tuple[Record, scenario_pb2.Scenario]]:
    """Yield (record, Scenario) for every record of a TFRecord file, lazily."""
    for record in iter_records(path, verify=verify):
        yield record, parse_scenario(path, record, split)
