"""The persistent model store: one verified file per skill and repetition.

What is kept
------------
Per repetition only the learned model, never the raw observations (the
paper's memory argument): a :class:`~laif.common.messages.ModelRecord` with
the DMP record (weights ``W``, start, goal, duration, options), the fused
covariance trajectory ``P(t)``, the DMP fit residual (so the next
repetition's consistent model covariance ``Q = P + Q_fit`` can be rebuilt
with :func:`laif.common.fusion.fit_residual_covariance`) and the repetition's
statistics.

Layout
------
``<root>/<skill>/rep_0001.json``, ``rep_0002.json``, ... (``rep_%04d.json``;
numbers above 9999 simply get more digits). Other files are ignored; files
named ``.rep_NNNN.json.<pid>.<random>.tmp`` are temporary files of a save in
progress: they are never read, and the store deletes the ones whose writer
process no longer exists (left by a crash) when it opens.

File format (``laif.model-store`` version 3)
---------------------------------------------
Each file is one JSON document, written in exactly this layout::

    {"format":"laif.model-store","version":3,"sha256":"<64 hex>","record":<RECORD>}\\n

where ``<RECORD>`` is the canonical JSON encoding of the record
(:meth:`ModelRecord.encode`, the same bytes as on the wire) and ``sha256`` is
the SHA-256 of exactly those bytes. Any JSON tool reads the file; the store
itself checks, for every file: the layout and the JSON, the format name and
version, the checksum of the record bytes, that the record decodes through
:meth:`ModelRecord.decode` (finite numbers, SPD covariances), that its DMP
record rebuilds a :class:`~laif.common.dmp.DMP`, and that the record's skill
and repetition match the directory and file name. Floats round-trip
bit-exactly (shortest round-trip decimal representation).

Version 3 records carry the model settings the next repetition's covariance
is built with (``model``) and, with the person's spread estimated, the spread,
the skill's covariance and the repetition's data-only information on a phase
grid (:mod:`laif.common.spread`). Version 2 records may carry an aligned
repetition's phase map (``phase_map_s``; the DMP's duration is then the
repetition's own). Version 1 and 2 files still load: they have neither.

Durability
----------
:meth:`ModelStore.save` writes a temporary file in the target directory,
flushes and ``fsync``s it, renames it over the final name with
:func:`os.replace` (atomic on POSIX) and ``fsync``s the directory. A crash
at any moment leaves either the previous file or the new one, never a partial
file under a visible name.

Failures
--------
A file that fails verification is never served: it is listed in
:attr:`ModelStore.problems` (path and reason), logged as an error, left on
disk untouched for inspection, and fetching it raises :class:`StoreError`
naming the file and the reason. Files are verified when the store opens and
again every time they are loaded, so corruption after opening is caught too.
Any bad file is refused this way -- not only damaged bytes but also JSON
nested too deeply to parse, a directory or a FIFO under a model's name --
so one bad file never stops the store from opening.

A save that cannot write (read-only or full file system, permissions, an
immutable directory) raises :class:`StoreError` naming the file and the
operating system's reason, never a bare :class:`OSError`; the record is then
not stored and the caller may save it again later. Saving a record whose
file already holds exactly its bytes succeeds (a retry after a save whose
last step failed). :meth:`ModelStore.check_writable` tries a real write, so
a writer can refuse to start on a store it could not save to.

Concurrency
-----------
A store object is thread-safe (the fusion service saves from its worker
thread while queryables read from Zenoh threads). One process writes a store
directory at a time (the fusion service); other processes may read it.

Repetition numbers
------------------
:meth:`ModelStore.save` refuses to overwrite an existing file unless
``overwrite=True``. Any repetition number is accepted, but one that is not
:meth:`ModelStore.next_repetition` (gaps, going back) is logged as a warning.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import tempfile
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from laif.common.dmp import DMP
from laif.common.errors import InvalidMessage, LaifError
from laif.common.messages import ModelIndex, ModelRecord, ModelSummary, RepetitionStats

FORMAT = "laif.model-store"
VERSION = 3
READABLE_VERSIONS = (1, 2, 3)  # version 1: records without a phase map; 2: without the person's spread
# The first field each version added to the record, as its encoding writes it.
_FIELDS_SINCE = ((2, b'"phase_map_s":'), (3, b'"person_spread_m2":'))

LOGGER = logging.getLogger("laif.fusion.store")
#: Decoded records kept while their files are unchanged (the newest ones read or written).
DECODED_RECORDS = 64

# Same characters as messages.Name; "." and ".." and hidden names are refused on top.
_SKILL = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,127}$")
_REPETITION_FILE = re.compile(r"^rep_(\d+)\.json$")
# .rep_0001.json.<writer pid>.<random>.tmp (a save) or .write-probe.<writer pid>.<random>.tmp (check_writable)
_TEMP_FILE = re.compile(r"^\.(?:rep_[0-9]+\.json|write-probe)\.(?P<pid>[0-9]+)\.[^/]*\.tmp$")
_HEADER = re.compile(
    rb'^\{"format":"(?P<format>[^"\\]*)","version":(?P<version>-?[0-9]+),'
    rb'"sha256":"(?P<sha256>[0-9a-f]{64})","record":'
)
_TRAILER = b"}\n"


class StoreError(LaifError):
    """A model store entry that is missing, corrupt or cannot be written.

    ``path`` is the file concerned (``None`` when there is none) and
    ``reason`` says what is wrong with it.
    """

    def __init__(self, reason: str, path: Path | None = None) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"model store file {path}: {reason}" if path is not None else f"model store: {reason}")


class MissingModel(StoreError):
    """The requested skill or repetition is not in the store."""


@dataclass(frozen=True)
class StoreProblem:
    """A file the store refused to serve, and why."""

    path: Path
    reason: str

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"


@dataclass(frozen=True)
class _Entry:
    path: Path
    stats: RepetitionStats


def file_name(repetition: int) -> str:
    """The file name of ``repetition`` (``rep_0001.json``)."""
    return f"rep_{repetition:04d}.json"


def validate_skill(skill: str) -> str:
    """``skill`` if it is a usable skill (and directory) name, else :class:`StoreError`.

    Skill names use the characters of :data:`laif.common.messages.Name`
    (letters, digits, ``_ . -``, at most 128) and may not start with ``.``
    or ``-``, so no name escapes the store root or hides itself.
    """
    if not isinstance(skill, str) or not _SKILL.match(skill):
        raise StoreError(f"invalid skill name {skill!r}: use 1-128 of A-Z a-z 0-9 _ . - and do not start with . or -")
    return skill


def encode_file(record: ModelRecord) -> bytes:
    """The bytes of a store file holding ``record`` (see the module docstring)."""
    body = record.encode()
    digest = hashlib.sha256(body).hexdigest()
    header = f'{{"format":"{FORMAT}","version":{VERSION},"sha256":"{digest}","record":'.encode()
    return header + body + _TRAILER


def decode_file(data: bytes, skill: str | None = None, repetition: int | None = None) -> ModelRecord:
    """Verify the bytes of a store file and return its record.

    Parameters
    ----------
    data : the file's bytes.
    skill, repetition : what the file's location says it holds (checked when given).

    Raises
    ------
    ValueError
        With the reason: invalid JSON or layout, wrong format or version,
        checksum mismatch, a record that does not decode or does not match
        ``skill``/``repetition``, a DMP record that does not rebuild.
    """
    try:
        return _decode_file(data, skill, repetition)
    except RecursionError:
        # Python's json parser (used to diagnose a file not in the store's layout) recurses per nesting level.
        raise ValueError("JSON nested too deeply to parse (not a model store file)") from None


def _decode_file(data: bytes, skill: str | None, repetition: int | None) -> ModelRecord:
    if not data:
        raise ValueError("file is empty")
    header = _HEADER.match(data)
    if header is None or not data.endswith(_TRAILER):
        raise ValueError(_diagnose_layout(data))
    if header["format"] != FORMAT.encode():
        raise ValueError(f"not a {FORMAT} file (format {header['format'].decode(errors='replace')!r})")
    version = int(header["version"])
    if version not in READABLE_VERSIONS:
        raise ValueError(
            f"unsupported {FORMAT} version {version}; this build reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
        )
    body = data[header.end() : -len(_TRAILER)]
    expected = header["sha256"].decode()
    actual = hashlib.sha256(body).hexdigest()
    if actual != expected:
        raise ValueError(f"checksum mismatch: the file records sha256 {expected}, its record hashes to {actual}")
    # The checksum does not cover the header: a record holds the fields of its version's writer, so a changed
    # version number shows as a record too new for it.
    newer = next((field for since, field in _FIELDS_SINCE if version < since and field in body), None)
    if newer is not None:
        raise ValueError(f"a {FORMAT} version {version} record cannot hold {newer.decode()} (damaged header?)")
    try:
        record = ModelRecord.decode(body)
    except InvalidMessage as exc:
        raise ValueError(f"record does not decode: {exc}") from None
    if skill is not None and record.skill != skill:
        raise ValueError(f"record is of skill {record.skill!r} but the file is in the directory of {skill!r}")
    if repetition is not None and record.repetition != repetition:
        raise ValueError(f"record is repetition {record.repetition} but the file name says {repetition} (renamed?)")
    try:
        DMP.from_record(record.dmp)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"DMP record does not rebuild a DMP: {exc}") from None
    return record


def _diagnose_layout(data: bytes) -> str:
    """Why bytes that do not have the store's exact layout were refused."""
    try:
        document = json.loads(data)
    except (UnicodeDecodeError, ValueError) as exc:
        return f"not valid JSON (truncated or damaged?): {exc}"
    if not isinstance(document, dict) or "format" not in document:
        return f"not a {FORMAT} file (no format field)"
    if document["format"] != FORMAT:
        return f"not a {FORMAT} file (format {document['format']!r})"
    if document.get("version") not in READABLE_VERSIONS:
        return (
            f"unsupported {FORMAT} version {document.get('version')!r}; this build reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
        )
    if set(document) != {"format", "version", "sha256", "record"}:
        return f"fields must be format, version, sha256, record; got {sorted(document)}"
    return "valid JSON but not in the store's exact layout (edited by hand?); the checksum cannot be verified"


def _process_exists(pid: int) -> bool:
    if pid == os.getpid():
        return False  # a file of ours from a previous process with the same pid: no save of ours is running
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):
        return False
    except PermissionError:
        return True  # someone else's process
    return True


def _sync_or_raise(directory: Path) -> None:
    """:func:`_fsync_directory`, an OSError becoming a :class:`StoreError` naming the directory."""
    try:
        _fsync_directory(directory)
    except OSError as exc:
        raise StoreError(f"cannot sync the directory: {exc}", directory) from exc


def _fsync_directory(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class ModelStore:
    """Per-skill store of completed repetitions' :class:`ModelRecord` under ``root``.

    Opening the store creates ``root`` if needed, deletes temporary files of
    interrupted saves and verifies every stored file; the ones that fail are
    listed in :attr:`problems` and never served. See the module docstring for
    the layout, file format and guarantees.

    Parameters
    ----------
    root : directory of the store.
    """

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self._lock = threading.RLock()
        self._entries: dict[str, dict[int, _Entry]] = {}
        self._problems: dict[Path, StoreProblem] = {}
        self._decoded: OrderedDict[Path, tuple[tuple[int, int], ModelRecord]] = OrderedDict()
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"cannot create the store directory: {exc}", self.root) from None
        if not self.root.is_dir():
            raise StoreError("is not a directory", self.root)
        try:
            self.rescan()
        except OSError as exc:  # e.g. a folder that cannot be listed
            raise StoreError(f"cannot read the store: {exc}", self.root) from None

    # -- reading -----------------------------------------------------------------------------------

    def rescan(self) -> None:
        """Forget what is known and verify every file under :attr:`root` again."""
        with self._lock:
            self._rescan()

    def _rescan(self) -> None:
        entries: dict[str, dict[int, _Entry]] = {}
        problems: dict[Path, StoreProblem] = {}
        for directory in sorted(self.root.iterdir()):
            if not directory.is_dir():
                self._remove_if_orphan(directory)
                continue
            if not _SKILL.match(directory.name):
                LOGGER.warning("ignoring %s: not a valid skill name", directory)
                continue
            for path in sorted(directory.iterdir()):
                if self._remove_if_orphan(path) is not None:
                    continue
                match = _REPETITION_FILE.match(path.name)
                if match is None:
                    continue
                repetition = int(match[1])
                if repetition < 1 or path.name != file_name(repetition):
                    problems[path] = StoreProblem(path, f"file name is not {file_name(max(repetition, 1))}")
                    continue
                if not path.is_file():
                    # Reading a FIFO would block the start for ever; a directory cannot be a model.
                    problems[path] = StoreProblem(path, "not a regular file")
                    continue
                try:
                    record = decode_file(path.read_bytes(), directory.name, repetition)
                except (OSError, ValueError) as exc:
                    problems[path] = StoreProblem(path, str(exc))
                    continue
                entries.setdefault(directory.name, {})[repetition] = _Entry(path, record.stats)
        for problem in problems.values():
            LOGGER.error("refusing model store file %s", problem)
        self._entries = entries
        self._problems = problems

    @property
    def problems(self) -> list[StoreProblem]:
        """Files refused because they failed verification (path and reason), sorted by path."""
        with self._lock:
            return [self._problems[path] for path in sorted(self._problems)]

    def skills(self) -> list[str]:
        """Skills with at least one valid repetition, sorted."""
        with self._lock:
            return sorted(skill for skill, reps in self._entries.items() if reps)

    def repetitions(self, skill: str) -> list[int]:
        """The valid stored repetitions of ``skill``, ascending (empty for an unknown skill)."""
        validate_skill(skill)
        with self._lock:
            return sorted(self._entries.get(skill, {}))

    def next_repetition(self, skill: str) -> int:
        """One more than the highest repetition number on disk for ``skill``, refused files included."""
        validate_skill(skill)
        with self._lock:
            numbers = list(self._entries.get(skill, {}))
            numbers += [rep for path in self._problems if (rep := self._number_of(path, skill)) is not None]
        return max(numbers, default=0) + 1

    def path(self, skill: str, repetition: int) -> Path:
        """Where ``repetition`` of ``skill`` is (or would be) stored."""
        validate_skill(skill)
        if isinstance(repetition, bool) or not isinstance(repetition, int) or repetition < 1:
            raise StoreError(f"invalid repetition number {repetition!r}: must be an integer >= 1")
        return self.root / skill / file_name(repetition)

    def load(self, skill: str, repetition: int) -> ModelRecord:
        """The stored record of ``repetition`` of ``skill``, verified again on reading.

        Raises
        ------
        MissingModel
            No such skill or repetition.
        StoreError
            The file is corrupt (naming the file and the reason); it is then
            listed in :attr:`problems`.
        """
        path = self.path(skill, repetition)
        with self._lock:
            problem = self._problems.get(path)
            known = repetition in self._entries.get(skill, {})
        if problem is not None:
            raise StoreError(problem.reason, path)
        if not known:
            raise MissingModel(f"no repetition {repetition} of skill {skill!r} in {self.root}")
        try:
            stat = path.stat()
            with self._lock:
                cached = self._decoded.get(path)
            if cached is not None and cached[0] == (stat.st_mtime_ns, stat.st_size):
                return cached[1]
            record = decode_file(path.read_bytes(), skill, repetition)
        except (OSError, ValueError) as exc:
            with self._lock:
                self._refuse(StoreProblem(path, str(exc)), skill, repetition)
            raise StoreError(str(exc), path) from None
        self._remember(path, stat, record)
        return record

    def _remember(self, path: Path, stat: os.stat_result, record: ModelRecord) -> None:
        """Keep a decoded record for as long as its file is unchanged (size and modification time): the next
        repetition's start reads the newest model, which must not wait for a file to be parsed again."""
        with self._lock:
            self._decoded[path] = ((stat.st_mtime_ns, stat.st_size), record)
            self._decoded.move_to_end(path)
            while len(self._decoded) > DECODED_RECORDS:
                self._decoded.popitem(last=False)

    def history(self, skill: str, before: int) -> list[ModelRecord]:
        """The valid stored records of ``skill`` below repetition ``before``, ascending (a file that fails
        verification is left out, and listed in :attr:`problems`)."""
        records = []
        for repetition in self.repetitions(skill):
            if repetition >= before:
                break
            try:
                records.append(self.load(skill, repetition))
            except StoreError:
                continue
        return records

    def latest(self, skill: str) -> ModelRecord | None:
        """The newest valid repetition of ``skill``, or ``None`` when it has none.

        A newer file that fails verification is skipped (with a warning): the
        newest model that can be trusted is returned, never a corrupt one.
        """
        while True:
            reps = self.repetitions(skill)
            if not reps:
                return None
            newest = reps[-1]
            skipped = [rep for p in self.problems if (rep := self._number_of(p.path, skill)) and rep > newest]
            try:
                record = self.load(skill, newest)
            except MissingModel:
                continue  # overwritten or refused meanwhile: look again
            except StoreError:
                continue  # now listed in problems (and logged): try the next older one
            if skipped:
                LOGGER.warning(
                    "skill %r: serving repetition %d; newer repetitions %s are corrupt", skill, newest, skipped
                )
            return record

    def index(self) -> ModelIndex:
        """Listing of every valid stored repetition (stamped now)."""
        with self._lock:
            entries = [
                ModelSummary(skill=skill, repetition=rep, stats=self._entries[skill][rep].stats)
                for skill in sorted(self._entries)
                for rep in sorted(self._entries[skill])
            ]
        return ModelIndex(stamp_ns=time.time_ns(), entries=entries)

    # -- writing -----------------------------------------------------------------------------------

    def save(self, record: ModelRecord, overwrite: bool = False) -> Path:
        """Store ``record`` atomically as ``<root>/<skill>/rep_NNNN.json`` and return the path.

        Refuses (:class:`StoreError`) to replace an existing file, valid or
        corrupt, unless ``overwrite`` is true, and a record that would not
        load back (invalid record or DMP record). A repetition number other
        than :meth:`next_repetition` is accepted with a warning.
        """
        skill = validate_skill(record.skill)
        path = self.path(skill, record.repetition)
        data = encode_file(record)
        try:
            stored = decode_file(data, skill, record.repetition)  # never write what could not be read back
        except ValueError as exc:
            raise StoreError(f"refusing to save an invalid record: {exc}", path) from None
        with self._lock:
            if path.exists() and not overwrite:
                if not self._holds(path, data):
                    raise StoreError("already exists; pass overwrite=True to replace it", path)
                # A retry of a save whose file landed but whose last step (the directory sync) failed.
                _sync_or_raise(path.parent)
                self._problems.pop(path, None)
                self._entries.setdefault(skill, {})[record.repetition] = _Entry(path, record.stats)
                LOGGER.info("%s already holds this record", path)
                return path
            expected = self.next_repetition(skill)
            if record.repetition != expected and not (overwrite and path.exists()):
                LOGGER.warning("skill %r: saving repetition %d, expected %d", skill, record.repetition, expected)
            self._write_atomically(path, data)
            self._problems.pop(path, None)
            self._entries.setdefault(skill, {})[record.repetition] = _Entry(path, record.stats)
        self._remember(path, path.stat(), stored)
        LOGGER.info("saved %s (%d bytes)", path, len(data))
        return path

    def check_writable(self, skill: str | None = None) -> None:
        """Raise :class:`StoreError` unless a file can be written, synced and removed in the store.

        Tries it for real in :attr:`root` and, when ``skill`` is given, in the
        skill's directory (created if missing): permission bits say nothing
        for root, an immutable directory or a read-only mount, whereas a write
        tells. The probe file is removed at once (and, if the process dies in
        between, the next opening of the store removes it).

        Parameters
        ----------
        skill : also check (and create) this skill's directory.

        Raises
        ------
        StoreError
            Naming the directory that refused and the operating system's reason.
        """
        self._probe(self.root)
        if skill is not None:
            self._probe(self._skill_directory(validate_skill(skill)))

    @staticmethod
    def _probe(directory: Path) -> None:
        """A real write, sync and removal of a probe file in ``directory`` (see :meth:`check_writable`)."""
        try:
            fd, name = tempfile.mkstemp(prefix=f".write-probe.{os.getpid()}.", suffix=".tmp", dir=directory)
        except OSError as exc:
            raise StoreError(f"cannot create a file in it: {exc.strerror or exc}", directory) from None
        try:
            with os.fdopen(fd, "wb") as handle:
                handle.write(b"probe")
                handle.flush()
                os.fsync(handle.fileno())
            os.unlink(name)
            _fsync_directory(directory)
        except OSError as exc:
            raise StoreError(f"cannot write and remove a file in it: {exc.strerror or exc}", directory) from None
        finally:
            try:
                os.unlink(name)
            except OSError:
                pass

    def _skill_directory(self, skill: str) -> Path:
        """``root/skill``, created (and the creation made durable) if missing."""
        directory = self.root / skill
        if directory.is_dir():
            return directory
        try:
            directory.mkdir()
        except FileExistsError:
            if not directory.is_dir():
                raise StoreError("is not a directory", directory) from None
        except OSError as exc:
            raise StoreError(f"cannot create the directory: {exc.strerror or exc}", directory) from None
        _sync_or_raise(self.root)
        return directory

    def _write_atomically(self, path: Path, data: bytes) -> None:
        # Every OSError (EPERM, EROFS, ENOSPC, EIO...) becomes a StoreError naming the file: a caller that
        # handles StoreError never sees a failed write as a crash.
        directory = self._skill_directory(path.parent.name)
        try:
            fd, temp_name = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=directory)
        except OSError as exc:
            raise StoreError(f"cannot write: {exc}", path) from exc
        temp = Path(temp_name)
        try:
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(temp, path)
        except BaseException as exc:
            try:
                temp.unlink()
            except OSError:
                pass
            if isinstance(exc, OSError):
                raise StoreError(f"cannot write: {exc}", path) from exc
            raise
        _sync_or_raise(directory)

    # -- helpers -----------------------------------------------------------------------------------

    @staticmethod
    def _remove_if_orphan(path: Path) -> re.Match[str] | None:
        """The temp-file match of ``path`` (removing the file if its writer is gone), or None if not one."""
        temp = _TEMP_FILE.match(path.name)
        if temp is not None and not _process_exists(int(temp["pid"])):
            LOGGER.warning("removing %s, left by an interrupted save", path)
            try:
                path.unlink()
            except OSError as exc:
                LOGGER.warning("cannot remove %s: %s", path, exc)
        return temp

    @staticmethod
    def _holds(path: Path, data: bytes) -> bool:
        try:
            return path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data
        except OSError:
            return False

    def _refuse(self, problem: StoreProblem, skill: str, repetition: int) -> None:
        LOGGER.error("refusing model store file %s", problem)
        self._problems[problem.path] = problem
        self._entries.get(skill, {}).pop(repetition, None)

    def _number_of(self, path: Path, skill: str) -> int | None:
        if path.parent != self.root / skill:
            return None
        match = _REPETITION_FILE.match(path.name)
        return int(match[1]) if match else None
