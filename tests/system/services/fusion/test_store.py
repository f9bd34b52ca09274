"""The persistent model store under real faults: temp files of a dead writer, a writer killed with SIGKILL, a
folder that refuses writes (chattr)."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from laif.bench.store_faults import unwritable, unwritable_unavailable_reason
from laif.services.fusion.store import (
    ModelStore,
    StoreError,
    encode_file,
)
from support.models import assert_bit_exact, make_record
from support.waiting import wait_for


@pytest.fixture()
def store(tmp_path: Path) -> ModelStore:
    return ModelStore(tmp_path / "models")


def test_leftover_temp_files_are_ignored_and_cleaned_up(tmp_path: Path) -> None:
    writer = ModelStore(tmp_path / "models")
    writer.save(make_record(ticks=20))
    directory = tmp_path / "models" / "table_curve"
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True
    )
    crashed = directory / f".rep_0002.json.{int(dead.stdout)}.abc123.tmp"
    crashed.write_bytes(encode_file(make_record(repetition=2, ticks=20))[:100])
    in_progress = directory / f".rep_0003.json.{os.getppid()}.def456.tmp"  # a writer that still runs
    in_progress.write_bytes(b"{")
    store = ModelStore(tmp_path / "models")
    assert store.repetitions("table_curve") == [1]
    assert store.problems == []
    assert not crashed.exists()
    assert in_progress.exists()


def test_check_writable_leaves_nothing_behind_and_a_dead_probe_is_removed(store: ModelStore) -> None:
    store.check_writable("table_curve")
    assert sorted(p.name for p in store.root.rglob("*")) == ["table_curve"]
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True
    )
    left = store.root / f".write-probe.{int(dead.stdout)}.x1y2.tmp"
    left.write_bytes(b"probe")
    ModelStore(store.root)
    assert not left.exists()


WRITER = """
import sys
from pathlib import Path
sys.path.insert(0, sys.argv[2])
from support.models import DT, assert_bit_exact, bits, make_record
from laif.services.fusion.store import ModelStore
store = ModelStore(Path(sys.argv[1]))
template = make_record(ticks=int(sys.argv[3]))
while True:
    repetition = store.next_repetition(template.skill)
    path = store.save(template.model_copy(update={"repetition": repetition}))
    print(path, flush=True)
"""


def _kill_while_a_temp_file_exists(writer: subprocess.Popen[str], directory: Path, timeout_s: float) -> None:
    """SIGKILL ``writer`` as soon as a save's temporary file is seen (or after ``timeout_s``)."""
    wait_for(lambda: any(name.endswith(".tmp") for name in os.listdir(directory)), timeout_s, poll_s=0.0005)
    writer.send_signal(signal.SIGKILL)


def test_a_writer_killed_with_sigkill_never_leaves_a_corrupt_visible_entry(tmp_path: Path) -> None:
    root = tmp_path / "models"
    reported = 0
    for round_ in range(2):
        writer = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(root), str(Path(__file__).resolve().parents[3]), "10000"],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert writer.stdout is not None
            assert writer.stdout.readline(), "the writer saved nothing"
            if round_ == 0:
                _kill_while_a_temp_file_exists(writer, root / "table_curve", timeout_s=2.0)
            else:
                time.sleep(random.Random(7).uniform(0.1, 0.4))  # a kill at some moment of the writes is the test
                writer.send_signal(signal.SIGKILL)
            assert writer.wait(timeout=10) == -signal.SIGKILL
            reported += 1 + len(writer.stdout.read().splitlines())
        finally:
            if writer.poll() is None:
                writer.kill()
                writer.wait()
        store = ModelStore(root)
        assert store.problems == []
        reps = store.repetitions("table_curve")
        assert reps == list(range(1, len(reps) + 1))
        assert len(reps) >= reported  # every reported save is durable (one more may have landed)
        for rep in reps:
            assert store.load("table_curve", rep).repetition == rep
        assert not [p for p in (root / "table_curve").iterdir() if p.name.endswith(".tmp")]


def test_a_folder_that_refuses_writes_gives_a_store_error_and_saving_works_once_it_accepts_them(
    store: ModelStore,
) -> None:
    """A real unwritable folder (immutable as root, read-only otherwise): StoreError, never a bare OSError."""
    reason = unwritable_unavailable_reason(store.root)
    if reason is not None:
        pytest.skip(reason)
    first, second = make_record(repetition=1, ticks=30), make_record(repetition=2, ticks=30, seed=4)
    store.save(first)
    directory = store.root / "table_curve"
    with unwritable(directory):
        with pytest.raises(StoreError, match="cannot write") as info:
            store.save(second)
        assert info.value.path == store.path("table_curve", 2)
        with pytest.raises(StoreError, match="cannot create a file in it") as probe:
            store.check_writable("table_curve")
        assert probe.value.path == directory
        store.check_writable()  # the root itself still takes files
        assert_bit_exact(store.load("table_curve", 1), first)  # reading is unaffected
        assert store.repetitions("table_curve") == [1]
    store.check_writable("table_curve")
    store.save(second)
    assert_bit_exact(ModelStore(store.root).load("table_curve", 2), second)
    assert not [p for p in directory.iterdir() if p.name.endswith(".tmp")]


def test_a_store_under_a_file_or_in_an_unwritable_root_is_refused(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the store's parent should be")
    with pytest.raises(StoreError, match="cannot create the store directory") as info:
        ModelStore(blocker / "models")
    assert info.value.path == blocker / "models"
    reason = unwritable_unavailable_reason(tmp_path)
    if reason is not None:
        pytest.skip(reason)
    root = tmp_path / "models"
    root.mkdir()
    with unwritable(root):
        store = ModelStore(root)  # reading an unwritable store is fine
        with pytest.raises(StoreError, match="cannot create a file in it"):
            store.check_writable()
        with pytest.raises(StoreError, match="cannot create a file in it") as info:
            store.check_writable("new_skill")
        assert info.value.path == root
        with pytest.raises(StoreError, match="cannot create the directory") as info:
            store.save(make_record(skill="new_skill", ticks=20))
        assert info.value.path == root / "new_skill"
