"""The persistent model store: bit-exact round trips, verification of every file, atomic saves."""

from __future__ import annotations

import hashlib
import logging
import os
import random
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from laif.common.dmp import DMP
from laif.common.errors import InvalidMessage, LaifError
from laif.common.fusion import fit_residual_covariance
from laif.common.messages import ModelRecord
from laif.services.fusion.store import (
    FORMAT,
    VERSION,
    MissingModel,
    ModelStore,
    StoreError,
    decode_file,
    encode_file,
    file_name,
)
from support.models import DT, assert_bit_exact, bits, make_record


@pytest.fixture()
def store(tmp_path: Path) -> ModelStore:
    return ModelStore(tmp_path / "models")


# -- round trip and persistence ----------------------------------------------------------------------


def test_save_load_round_trip_is_bit_exact(store: ModelStore) -> None:
    record = make_record()
    # Floats that a sloppy encoder would not round-trip: subnormal, huge, signed zero, 0.1 + 0.2.
    awkward = [(5e-324, -0.0, 0.1 + 0.2), (1.7976931348623157e308, -2.2250738585072014e-308, 1 / 3)]
    record = record.model_copy(update={"fit_residual_m": awkward + record.fit_residual_m[2:]})
    path = store.save(record)
    assert path == store.root / "table_curve" / "rep_0001.json"
    loaded = store.load("table_curve", 1)
    assert_bit_exact(loaded, record)
    assert np.signbit(loaded.fit_residual_m[0][1])
    rebuilt = DMP.from_record(loaded.dmp)
    original = DMP.from_record(record.dmp)
    assert bits(rebuilt.rollout(np.arange(50) * DT)) == bits(original.rollout(np.arange(50) * DT))
    # The consistent model covariance Q = P + Q_fit of the next repetition rebuilds from the record alone.
    # (Without the two awkward rows, whose 1e308 would overflow r r^T.)
    q = np.asarray(loaded.covariances_m2[2:]) + fit_residual_covariance(np.asarray(loaded.fit_residual_m[2:]))
    assert np.all(np.linalg.eigvalsh(q) > 0)


def test_a_record_is_decoded_once_while_its_file_is_unchanged_and_again_after(store: ModelStore) -> None:
    path = store.save(make_record(seed=1))
    assert store.load("table_curve", 1) is store.load("table_curve", 1)  # kept since the save
    assert store.latest("table_curve") is store.load("table_curve", 1)
    # Another writer replaces the file (a record of other values, the same size): it is read again.
    other = ModelStore(path.parent.parent.parent / "other")
    replacement = other.save(make_record(seed=2))
    stat = path.stat()
    os.replace(replacement, path)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))
    reloaded = store.load("table_curve", 1)
    assert_bit_exact(reloaded, make_record(seed=2))
    # A file damaged in place is refused, not served from memory.
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 2_000_000))
    with pytest.raises(StoreError):
        store.load("table_curve", 1)


def test_file_is_the_documented_json_with_a_checksum_of_the_record_bytes(store: ModelStore) -> None:
    import json

    record = make_record(ticks=20)
    data = store.save(record).read_bytes()
    document = json.loads(data)
    assert document["format"] == FORMAT and document["version"] == VERSION == 3
    assert document["sha256"] == hashlib.sha256(record.encode()).hexdigest()
    assert ModelRecord.model_validate(document["record"]) == record
    assert set(document["record"]) >= {"dmp", "covariances_m2", "fit_residual_m", "stats"}  # no raw data
    assert data == encode_file(record)


def test_a_model_stored_before_the_dmp_options_had_unit_suffixes_still_loads(tmp_path: Path) -> None:
    record = make_record()
    options = {
        "goal_threshold" if name == "goal_threshold_m" else name: value for name, value in record.dmp["config"].items()
    }
    old = record.model_copy(update={"dmp": {**record.dmp, "version": 1, "config": options}})
    path = tmp_path / "models" / old.skill / file_name(old.repetition)
    path.parent.mkdir(parents=True)
    path.write_bytes(encode_file(old))
    loaded = ModelStore(tmp_path / "models").load(old.skill, old.repetition)
    assert loaded == old
    assert DMP.from_record(loaded.dmp).config == DMP.from_record(record.dmp).config


def test_records_persist_across_store_instances(tmp_path: Path) -> None:
    first = ModelStore(tmp_path / "models")
    records = [make_record("curve", rep, seed=rep) for rep in (1, 2, 3)] + [make_record("wave", 1, seed=9)]
    for record in records:
        first.save(record)
    second = ModelStore(tmp_path / "models")
    assert second.skills() == ["curve", "wave"]
    assert second.repetitions("curve") == [1, 2, 3]
    assert second.repetitions("unknown") == []
    assert second.latest("unknown") is None
    assert second.next_repetition("curve") == 4 and second.next_repetition("new") == 1
    assert_bit_exact(second.latest("curve"), records[2])  # type: ignore[arg-type]
    for record in records:
        assert_bit_exact(second.load(record.skill, record.repetition), record)
    index = second.index()
    assert [(e.skill, e.repetition) for e in index.entries] == [("curve", 1), ("curve", 2), ("curve", 3), ("wave", 1)]
    assert index.entries[1].stats == records[1].stats
    assert abs(index.stamp_ns - time.time_ns()) < 60e9
    assert second.problems == []


def test_overwrite_policy_and_repetition_numbering(store: ModelStore, caplog: pytest.LogCaptureFixture) -> None:
    store.save(make_record(repetition=1))
    with pytest.raises(StoreError, match="already exists") as info:
        store.save(make_record(repetition=1, seed=5))
    assert info.value.path == store.path("table_curve", 1)
    replacement = make_record(repetition=1, seed=5)
    store.save(replacement, overwrite=True)
    assert_bit_exact(store.load("table_curve", 1), replacement)
    with caplog.at_level(logging.WARNING, logger="laif.fusion.store"):
        store.save(make_record(repetition=4))  # a gap: accepted, with a warning
    assert "saving repetition 4, expected 2" in caplog.text
    assert store.repetitions("table_curve") == [1, 4]
    with pytest.raises(MissingModel, match="no repetition 2"):
        store.load("table_curve", 2)
    with pytest.raises(MissingModel):
        store.load("other", 1)


@pytest.mark.parametrize("skill", ["..", ".", ".hidden", "a/b", "../escape", "", "-x", "a b", "x" * 129])
def test_skill_names_are_validated(store: ModelStore, skill: str) -> None:
    with pytest.raises(StoreError, match="invalid skill name"):
        store.repetitions(skill)
    with pytest.raises(StoreError, match="invalid skill name"):
        store.load(skill, 1)


def test_a_record_that_would_escape_the_root_or_not_load_back_is_not_written(store: ModelStore) -> None:
    escaping = make_record(ticks=10).model_copy(update={"skill": ".."})
    with pytest.raises(StoreError, match="invalid skill name"):
        store.save(escaping)
    bad_dmp = make_record(ticks=10).model_copy(update={"dmp": {"schema": "laif.dmp", "version": 1}})
    with pytest.raises(StoreError, match="DMP record"):
        store.save(bad_dmp)
    assert list(store.root.rglob("*")) == []
    assert isinstance(StoreError("x"), LaifError)


# -- verification -------------------------------------------------------------------------------------


def _flip_a_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    position = data.index(b'"covariances_m2":[[[') + 25  # inside a number of P(t)
    data[position] ^= 0x01
    path.write_bytes(bytes(data))


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _wrong_checksum(path: Path) -> None:
    data = path.read_bytes()
    start = data.index(b'"sha256":"') + len(b'"sha256":"')
    path.write_bytes(data[:start] + b"0" * 64 + data[start + 64 :])


# The fields version 3 added, as they encode when empty (a record without the person's spread).
_VERSION_3_FIELDS = (
    b',"model":null,"spread_dt_s":null,"person_spread_m2":[],"person_spread_dof":[],'
    b'"skill_covariances_m2":[],"observed_information_m2":[],"observed_information_vector":[]'
)


@pytest.mark.parametrize("version", [1, 2])
def test_a_file_of_an_earlier_version_still_loads(tmp_path: Path, version: int) -> None:
    """Version 1 (before alignment: no phase map) and version 2 (before the person's spread)."""
    record = make_record(ticks=20)
    body = record.encode()
    assert _VERSION_3_FIELDS in body
    old_body = body.replace(_VERSION_3_FIELDS, b"")
    if version == 1:
        assert b"phase_map_s" in old_body  # version 2 writes the (empty) phase map; version 1 had no such field
        old_body = old_body.replace(b',"phase_map_s":[]', b"")
    path = tmp_path / "models" / record.skill / file_name(record.repetition)
    path.parent.mkdir(parents=True)
    path.write_bytes(
        f'{{"format":"{FORMAT}","version":{version},"sha256":"{hashlib.sha256(old_body).hexdigest()}",'
        f'"record":'.encode()
        + old_body
        + b"}\n"
    )
    store = ModelStore(tmp_path / "models")
    assert store.problems == []
    assert store.load(record.skill, record.repetition) == record


def test_an_aligned_record_keeps_its_phase_map_and_refuses_one_that_goes_back(store: ModelStore) -> None:
    record = make_record(ticks=20).model_copy(update={"phase_map_s": [0.0, 0.001, 0.001, 0.003]})
    store.save(record)
    assert store.load(record.skill, record.repetition).phase_map_s == [0.0, 0.001, 0.001, 0.003]
    with pytest.raises(InvalidMessage, match="phase_map_s must be non-decreasing"):
        ModelRecord.decode(record.model_copy(update={"phase_map_s": [0.0, 0.002, 0.001]}).encode())


def _not_json(path: Path) -> None:
    path.write_bytes(b"\x00\x01 this is not JSON")


def _wrong_version(path: Path) -> None:
    path.write_bytes(path.read_bytes().replace(b'"version":3,"sha256"', b'"version":4,"sha256"', 1))


def _empty(path: Path) -> None:
    path.write_bytes(b"")


def _re_encoded(path: Path) -> None:
    import json

    path.write_text(json.dumps(json.loads(path.read_bytes()), indent=2))


def _deeply_nested(path: Path) -> None:
    # Python's json parser recurses per level: this raised RecursionError and stopped fusion from starting.
    path.write_bytes(b"[" * 100_000 + b"]" * 100_000)


def _deeply_nested_record(path: Path) -> None:
    body = b'{"skill":' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    header = f'{{"format":"{FORMAT}","version":3,"sha256":"{hashlib.sha256(body).hexdigest()}","record":'
    path.write_bytes(header.encode() + body + b"}\n")


def _a_directory(path: Path) -> None:
    path.unlink()
    path.mkdir()


def _a_fifo(path: Path) -> None:
    # Reading it would block the store's opening for ever.
    path.unlink()
    os.mkfifo(path)


CORRUPTIONS = {
    "flipped byte": (_flip_a_byte, "checksum mismatch"),
    "truncated": (_truncate, "not valid JSON"),
    "wrong checksum": (_wrong_checksum, "checksum mismatch"),
    "not JSON": (_not_json, "not valid JSON"),
    "wrong version": (_wrong_version, "unsupported laif.model-store version 4"),
    "empty": (_empty, "file is empty"),
    "edited by hand": (_re_encoded, "exact layout"),
    "deeply nested JSON": (_deeply_nested, "nested too deeply"),
    "deeply nested record": (_deeply_nested_record, "record does not decode"),
    "a directory": (_a_directory, "not a regular file"),
    "a FIFO": (_a_fifo, "not a regular file"),
}


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_a_corrupt_file_is_refused_naming_the_file_while_the_others_load(
    tmp_path: Path, corruption: str, caplog: pytest.LogCaptureFixture
) -> None:
    damage, reason = CORRUPTIONS[corruption]
    writer = ModelStore(tmp_path / "models")
    records = [make_record(repetition=rep, ticks=50, seed=rep) for rep in (1, 2, 3)]
    for record in records:
        writer.save(record)
    bad = writer.path("table_curve", 2)
    damage(bad)

    with caplog.at_level(logging.ERROR, logger="laif.fusion.store"):
        store = ModelStore(tmp_path / "models")
    assert [(p.path, reason in p.reason) for p in store.problems] == [(bad, True)], store.problems
    assert str(bad) in caplog.text and reason in caplog.text
    assert store.repetitions("table_curve") == [1, 3]
    with pytest.raises(StoreError) as info:
        store.load("table_curve", 2)
    assert str(bad) in str(info.value) and reason in str(info.value)
    assert info.value.path == bad
    assert_bit_exact(store.load("table_curve", 1), records[0])
    assert_bit_exact(store.load("table_curve", 3), records[2])
    assert [(e.repetition) for e in store.index().entries] == [1, 3]
    assert store.next_repetition("table_curve") == 4
    assert bad.exists(), "a refused file is left for inspection"


def test_a_file_renamed_to_another_repetition_is_refused(tmp_path: Path) -> None:
    writer = ModelStore(tmp_path / "models")
    for rep in (1, 2):
        writer.save(make_record(repetition=rep, ticks=30, seed=rep))
    renamed = writer.path("table_curve", 7)
    writer.path("table_curve", 2).rename(renamed)
    moved = tmp_path / "models" / "other_skill" / "rep_0001.json"
    moved.parent.mkdir()
    writer.path("table_curve", 1).rename(moved)
    writer.save(make_record(repetition=1, ticks=30, seed=1))
    odd_name = tmp_path / "models" / "table_curve" / "rep_1.json"
    odd_name.write_bytes(writer.path("table_curve", 1).read_bytes())

    store = ModelStore(tmp_path / "models")
    reasons = {p.path: p.reason for p in store.problems}
    assert set(reasons) == {renamed, moved, odd_name}
    assert "record is repetition 2 but the file name says 7" in reasons[renamed]
    assert "skill 'table_curve'" in reasons[moved] and "'other_skill'" in reasons[moved]
    assert "rep_0001.json" in reasons[odd_name]
    with pytest.raises(StoreError, match="rep_0007.json.*file name says 7"):
        store.load("table_curve", 7)
    assert store.repetitions("table_curve") == [1]
    assert store.skills() == ["table_curve"]


def test_every_single_bit_flip_is_detected() -> None:
    data = encode_file(make_record(ticks=3))
    decode_file(data, "table_curve", 1)
    rng = random.Random(1)
    positions = sorted(set(range(120)) | set(range(len(data) - 40, len(data))) | set(rng.sample(range(len(data)), 300)))
    for position in positions:
        for bit in (0x01, 0x20):
            damaged = bytearray(data)
            damaged[position] ^= bit
            with pytest.raises(ValueError):
                decode_file(bytes(damaged), "table_curve", 1)


def test_corruption_after_opening_is_caught_on_load_and_latest_falls_back(store: ModelStore) -> None:
    older, newer = make_record(repetition=1, ticks=40), make_record(repetition=2, ticks=40, seed=3)
    store.save(older)
    store.save(newer)
    _flip_a_byte(store.path("table_curve", 2))
    assert_bit_exact(store.latest("table_curve"), older)  # type: ignore[arg-type]
    assert [p.path for p in store.problems] == [store.path("table_curve", 2)]
    with pytest.raises(StoreError, match="checksum mismatch"):
        store.load("table_curve", 2)
    assert store.next_repetition("table_curve") == 3
    with pytest.raises(StoreError, match="already exists"):
        store.save(newer)
    store.save(newer, overwrite=True)  # an operator may replace a corrupt file deliberately
    assert store.problems == []
    assert_bit_exact(store.latest("table_curve"), newer)  # type: ignore[arg-type]


# -- atomicity ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("failing", ["replace", "fsync"])
def test_a_crash_before_the_rename_leaves_the_previous_content(
    store: ModelStore, monkeypatch: pytest.MonkeyPatch, failing: str
) -> None:
    previous = make_record(repetition=1, ticks=40)
    store.save(previous)
    before = store.path("table_curve", 1).read_bytes()

    class Crash(BaseException):
        pass

    def crash(*_args: object) -> None:
        raise Crash()

    monkeypatch.setattr(os, failing, crash)
    with pytest.raises(Crash):
        store.save(make_record(repetition=1, ticks=40, seed=8), overwrite=True)
    with pytest.raises(Crash):
        store.save(make_record(repetition=2, ticks=40, seed=9))
    monkeypatch.undo()

    assert store.path("table_curve", 1).read_bytes() == before
    assert_bit_exact(store.load("table_curve", 1), previous)
    assert store.repetitions("table_curve") == [1]
    assert not store.path("table_curve", 2).exists()
    reopened = ModelStore(store.root)
    assert reopened.repetitions("table_curve") == [1] and reopened.problems == []
    assert sorted(p.name for p in (store.root / "table_curve").iterdir()) == ["rep_0001.json"]


def test_saving_the_same_record_again_succeeds_a_different_one_is_refused(store: ModelStore) -> None:
    record = make_record(ticks=20)
    path = store.save(record)
    assert store.save(record) == path  # a retry whose first attempt landed
    with pytest.raises(StoreError, match="already exists"):
        store.save(make_record(ticks=20, seed=3))
    assert_bit_exact(store.load("table_curve", 1), record)


def test_an_os_error_while_writing_is_a_store_error(store: ModelStore, monkeypatch: pytest.MonkeyPatch) -> None:
    def full(*_args: object) -> None:
        raise OSError(28, "No space left on device")

    store.save(make_record(ticks=20))
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(StoreError, match="No space left"):
        store.save(make_record(repetition=2, ticks=20))
    monkeypatch.undo()
    assert store.repetitions("table_curve") == [1]


# -- threads -----------------------------------------------------------------------------------------


def test_concurrent_saves_and_loads_from_threads(store: ModelStore) -> None:
    template = make_record(ticks=100)
    store.save(template)
    count = 25
    errors: list[BaseException] = []
    done = threading.Event()

    def write(skill: str) -> None:
        try:
            for rep in range(1, count + 1):
                if skill == template.skill and rep == 1:
                    continue
                store.save(template.model_copy(update={"skill": skill, "repetition": rep}))
        except BaseException as exc:  # noqa: BLE001 - report any failure of the thread
            errors.append(exc)

    def read() -> None:
        try:
            while not done.is_set():
                latest = store.latest(template.skill)
                assert latest is not None and latest.covariances_m2 == template.covariances_m2
                for entry in store.index().entries:
                    assert store.load(entry.skill, entry.repetition).repetition == entry.repetition
                assert store.problems == []
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    writers = [threading.Thread(target=write, args=(skill,)) for skill in (template.skill, "second")]
    readers = [threading.Thread(target=read) for _ in range(3)]
    for thread in readers + writers:
        thread.start()
    for thread in writers:
        thread.join(timeout=60)
    done.set()
    for thread in readers:
        thread.join(timeout=60)
    assert errors == []
    assert store.repetitions(template.skill) == list(range(1, count + 1))
    assert store.repetitions("second") == list(range(1, count + 1))
    assert ModelStore(store.root).problems == []


def test_file_name_format() -> None:
    assert file_name(1) == "rep_0001.json" and file_name(12345) == "rep_12345.json"
