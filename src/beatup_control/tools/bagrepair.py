"""Recover a rosbag2 MCAP bag whose recorder was killed before it could close the bag.

A recorder stopped by SIGKILL (or a crash) leaves a bag folder without
``metadata.yaml`` and an MCAP file without its summary and footer: the rosbags reader (and so
``beatup_report``) refuses it. The file itself is a sequence of records (MCAP spec,
https://mcap.dev/spec): the header, then chunks, each a self-contained block holding the
schemas, channels and messages written since the previous one, each followed by its message
index. Everything up to the last chunk that reached the file is intact.

:func:`scan_mcap` reads such a file record by record from the start and yields the schemas,
channels and messages in file order, flattening the chunks. It stops at the first record that
is incomplete or malformed (the tail the writer was writing when it died) and says where
and why in :class:`Scan`. Of a chunk cut short, the complete messages are taken if it is
uncompressed (as ``beatup_record`` writes it); a compressed chunk cut short, or one whose
size or checksum (when set) does not match, ends the scan.

:func:`reindex` rewrites the bag folder from that scan with the rosbags writer, so that it
holds a whole bag again (MCAP summary and indexes, ``metadata.yaml``) with every recovered
message, its original receive stamp, topic, type and offered QoS. It is what
``ros2 bag reindex`` (which writes ``metadata.yaml`` only) and ``mcap recover`` (which
rewrites the MCAP file only) do together. The original file is kept beside the new one as
``<name>.mcap.truncated``.

This module does not import rclpy: it runs (and is tested) without ROS.
"""

from __future__ import annotations

from binascii import crc32
from collections.abc import Iterator
import dataclasses
import functools
from pathlib import Path
import shutil
import struct
from typing import BinaryIO, NamedTuple

try:
    import fcntl
except ImportError:  # not POSIX: no recording lock
    fcntl = None

from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import (
    Stores,
    TypesysError,
    get_types_from_idl,
    get_types_from_msg,
    get_typestore,
)

__all__ = [
    'BagRepairError', 'Channel', 'Message', 'ReindexResult', 'Scan', 'Schema', 'bag_opens',
    'lock_recording', 'reindex', 'scan_mcap',
]

#: First (and last) eight bytes of an MCAP file.
MAGIC = b'\x89MCAP0\r\n'
#: Suffix given to the original MCAP file when :func:`reindex` rewrites it.
ORIGINAL_SUFFIX = '.truncated'

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_DATA_END = 0x0F
_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')
_RECORD_HEAD = struct.Struct('<BQ')        # opcode, record length
_MESSAGE_HEAD = struct.Struct('<HIQQ')     # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct('<QQQI')       # start time, end time, uncompressed size, crc


class BagRepairError(Exception):
    """The bag cannot be reindexed (not an MCAP bag, nothing written, ambiguous files)."""


class Schema(NamedTuple):
    """An MCAP schema record: a message type and its definition."""

    id: int
    name: str
    encoding: str
    data: bytes


class Channel(NamedTuple):
    """An MCAP channel record: a topic, its schema and metadata (the offered QoS)."""

    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


class Message(NamedTuple):
    """An MCAP message record; ``log_time`` is the receive stamp [ns since the epoch]."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


@dataclasses.dataclass
class Scan:
    """What :func:`scan_mcap` found; complete once its iterator is exhausted."""

    size: int = 0
    """File size [bytes]."""
    kept: int = 0
    """Offset after the last record taken [bytes]: ``size - kept`` bytes were dropped."""
    chunks: int = 0
    """Complete chunks taken."""
    partial: int = 0
    """Messages taken from the chunk cut short by the end of the file, if there is one."""
    closed: bool = False
    """The file ends properly (data end or footer reached): nothing was missing."""
    stop: str = ''
    """Why the scan stopped."""


class _Truncated(Exception):
    """A record runs past the end of its buffer."""


class _Cursor:
    """Bounds-checked little-endian reads from a byte buffer."""

    def __init__(self, data: bytes | memoryview, pos: int = 0) -> None:
        self.data = memoryview(data)
        self.pos = pos

    def take(self, size: int) -> memoryview:
        if self.pos + size > len(self.data):
            raise _Truncated
        out = self.data[self.pos:self.pos + size]
        self.pos += size
        return out

    def unpack(self, fmt: struct.Struct) -> tuple:
        return fmt.unpack(self.take(fmt.size))

    def u16(self) -> int:
        return self.unpack(_U16)[0]

    def u32(self) -> int:
        return self.unpack(_U32)[0]

    def u64(self) -> int:
        return self.unpack(_U64)[0]

    def string(self) -> str:
        return bytes(self.take(self.u32())).decode()

    def prefixed(self) -> bytes:
        return bytes(self.take(self.u32()))


def _parse(opcode: int, body: memoryview) -> Schema | Channel | Message | None:
    """Decode one schema, channel or message record body (``None`` for other records)."""
    cur = _Cursor(body)
    if opcode == _OP_MESSAGE:
        channel_id, sequence, log_time, publish_time = cur.unpack(_MESSAGE_HEAD)
        return Message(channel_id, sequence, log_time, publish_time, bytes(body[cur.pos:]))
    if opcode == _OP_SCHEMA:
        return Schema(cur.u16(), cur.string(), cur.string(), cur.prefixed())
    if opcode == _OP_CHANNEL:
        channel_id, schema_id, topic, encoding = cur.u16(), cur.u16(), cur.string(), cur.string()
        meta = _Cursor(cur.prefixed())
        metadata = {}
        while meta.pos < len(meta.data):
            key = meta.string()
            metadata[key] = meta.string()
        return Channel(channel_id, schema_id, topic, encoding, metadata)
    return None


def _split(data: memoryview) -> tuple[list[tuple[int, memoryview]], int]:
    """Split a chunk's records up to the first incomplete one; return them and the bytes used."""
    cur = _Cursor(data)
    records = []
    used = 0
    while cur.pos < len(data):
        try:
            opcode, length = cur.unpack(_RECORD_HEAD)
            records.append((opcode, cur.take(length)))
        except _Truncated:
            break
        used = cur.pos
    return records, used


def _decompress(compression: str, data: bytes | memoryview) -> bytes:
    if compression == '':
        return bytes(data)
    if compression == 'zstd':
        try:
            from compression import zstd  # Python >= 3.14
        except ImportError:
            from backports import zstd  # what rosbags uses before 3.14
        return zstd.decompress(data)
    if compression == 'lz4':
        from lz4.frame import decompress  # a rosbags dependency
        return decompress(data)
    raise ValueError(f'unknown chunk compression {compression!r}')


def _chunk(body: memoryview, complete: bool) -> list[Schema | Channel | Message]:
    """Decode a chunk record body into its records.

    A ``complete`` chunk is checked (size, checksum when set) and must decode whole, else
    ``ValueError``. An incomplete one (cut off by the end of the file) gives its complete
    leading records if it is uncompressed, else raises ``ValueError``.
    """
    cur = _Cursor(body)
    try:
        _start, _end, size, crc = cur.unpack(_CHUNK_HEAD)
        compression = cur.string()
        stored = cur.u64()
    except (_Truncated, UnicodeDecodeError) as exc:
        raise ValueError('chunk header cut short') from exc
    if complete:
        if cur.pos + stored != len(body):
            raise ValueError('chunk length does not match its data')
        try:
            raw = memoryview(_decompress(compression, body[cur.pos:]))
        except Exception as exc:  # zstd and lz4 raise their own error types
            raise ValueError(f'{compression} data does not decompress: {exc}') from exc
        if len(raw) != size or (crc and crc32(raw) != crc):
            raise ValueError('chunk size or checksum mismatch')
    elif compression == '':
        raw = body[cur.pos:cur.pos + min(stored, size)]
    else:
        raise ValueError(f'{compression} chunk cut short')
    records, used = _split(raw)
    if complete and used != len(raw):
        raise ValueError('chunk records do not fill the chunk')
    try:
        return [p for opcode, record in records if (p := _parse(opcode, record)) is not None]
    except (_Truncated, UnicodeDecodeError) as exc:
        raise ValueError('malformed record in the chunk') from exc


def scan_mcap(file: BinaryIO, scan: Scan | None = None
              ) -> Iterator[Schema | Channel | Message]:
    """Yield the schemas, channels and messages of a possibly truncated MCAP file.

    Parameters
    ----------
    file : binary file
        Opened for reading.
    scan : Scan, optional
        Filled in while iterating (sizes, chunks, why the scan stopped).

    Yields
    ------
    Schema, Channel or Message
        In file order, chunks flattened, up to the first incomplete or malformed record.

    Raises
    ------
    BagRepairError
        If the file does not start with the MCAP magic and a complete ros2-profile header.

    """
    scan = Scan() if scan is None else scan
    scan.size = size = file.seek(0, 2)
    file.seek(0)
    if size == 0:
        raise BagRepairError('the MCAP file is empty: the recorder wrote nothing')
    if file.read(len(MAGIC)) != MAGIC:
        raise BagRepairError('not an MCAP file (bad magic)')
    pos = len(MAGIC)
    while True:
        record_head = file.read(_RECORD_HEAD.size)
        body_at = pos + _RECORD_HEAD.size
        if len(record_head) < _RECORD_HEAD.size:
            opcode, length, complete = None, 0, False
        else:
            opcode, length = _RECORD_HEAD.unpack(record_head)
            complete = length <= size - body_at
        if pos == len(MAGIC):  # the header record, read whole or refused
            try:
                if opcode != _OP_HEADER or not complete:
                    raise _Truncated
                profile = _Cursor(file.read(length)).string()
            except (_Truncated, UnicodeDecodeError) as exc:
                raise BagRepairError('the MCAP header record is missing or cut short') from exc
            if profile != 'ros2':
                raise BagRepairError(f'the MCAP profile is {profile!r}, not ros2')
        elif opcode is None:
            scan.stop = ('end of the file' if not record_head
                         else f'record cut short at offset {pos}')
            return
        elif opcode in (_OP_DATA_END, _OP_FOOTER):
            scan.closed = True
            scan.stop = 'end of the data section: the file was closed'
            return
        elif opcode == _OP_CHUNK:
            body = memoryview(file.read(length if complete else size - body_at))
            try:
                records = _chunk(body, complete)
            except ValueError as exc:
                scan.stop = f'chunk at offset {pos} dropped: {exc}'
                return
            if not complete:
                scan.partial = sum(isinstance(r, Message) for r in records)
                scan.stop = (f'chunk at offset {pos} cut short ({size - body_at} of '
                             f'{length} bytes): {scan.partial} complete messages taken from it')
                yield from records
                return
            scan.chunks += 1
            yield from records
        elif not complete or opcode == 0:
            scan.stop = (f'record at offset {pos} cut short' if opcode
                         else f'invalid record (opcode 0) at offset {pos}')
            return
        elif opcode in (_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE):
            try:
                parsed = _parse(opcode, memoryview(file.read(length)))
            except (_Truncated, UnicodeDecodeError):
                scan.stop = f'malformed record at offset {pos}'
                return
            yield parsed
        pos = body_at + length
        file.seek(pos)
        scan.kept = pos


@dataclasses.dataclass(frozen=True)
class ReindexResult:
    """Outcome of :func:`reindex`."""

    bag: Path
    counts: dict[str, int]
    """Messages per topic in the bag now."""
    types: dict[str, str]
    """Message type per topic."""
    scan: Scan | None
    """What was recovered from the original file; ``None`` if the bag opened as it was."""
    original: Path | None
    """Where the original MCAP file was kept; ``None`` if the bag opened as it was."""


def lock_recording(file: BinaryIO) -> None:
    """Mark an MCAP file open for writing as being recorded (an advisory ``flock``).

    The kernel drops the lock with the file, also when the writer is killed; :func:`reindex`
    refuses a file that is locked, so it never rewrites a live recording.
    """
    if fcntl is not None:
        fcntl.flock(file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)


def _refuse_if_recording(file: BinaryIO) -> None:
    if fcntl is None:
        return
    try:
        fcntl.flock(file.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        raise BagRepairError(f'{file.name} is still being recorded') from None


def bag_opens(bag: Path | str) -> bool:
    """Return whether the rosbags reader opens ``bag`` (metadata, summary and all)."""
    try:
        with Reader(Path(bag)):
            return True
    except (OSError, ReaderError):
        return False


def _counts(bag: Path) -> tuple[dict[str, int], dict[str, str]]:
    with Reader(bag) as reader:
        return ({c.topic: c.msgcount for c in reader.connections},
                {c.topic: c.msgtype for c in reader.connections})


@functools.lru_cache(maxsize=256)
def _type_hash(schema: Schema) -> str:
    """RIHS01 hash of a schema's type, from its own definition (else the Jazzy store)."""
    try:
        if schema.encoding == 'ros2msg':
            store = get_typestore(Stores.EMPTY)
            store.register(get_types_from_msg(schema.data.decode(), schema.name))
            return store.hash_rihs01(schema.name)
        if schema.encoding == 'ros2idl':
            store = get_typestore(Stores.EMPTY)
            store.register(get_types_from_idl(schema.data.decode()))
            return store.hash_rihs01(schema.name)
    except (TypesysError, KeyError, ValueError, UnicodeDecodeError):
        pass
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    if schema.name in jazzy.types:
        return jazzy.hash_rihs01(schema.name)
    raise BagRepairError(f'cannot hash the definition of {schema.name}')


def _rewrite(records: Iterator[Schema | Channel | Message], writer: Writer
             ) -> tuple[dict[str, int], dict[str, str]]:
    """Write scanned records into an open rosbags writer; return counts and types."""
    schemas: dict[int, Schema] = {}
    connections = {}
    counts: dict[str, int] = {}
    types: dict[str, str] = {}
    for record in records:
        if isinstance(record, Message):
            connection = connections.get(record.channel_id)
            if connection is not None:
                writer.write(connection, record.log_time, record.data)
                counts[connection.topic] += 1
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif record.id not in connections and record.schema_id in schemas:
            schema = schemas[record.schema_id]
            connections[record.id] = writer.add_connection(
                record.topic, schema.name, msgdef=schema.data.decode(),
                rihs01=_type_hash(schema),
                serialization_format=record.message_encoding,
                offered_qos_profiles=parse_qos(record.metadata.get('offered_qos_profiles', '')))
            counts.setdefault(record.topic, 0)
            types[record.topic] = schema.name
    return counts, types


def reindex(bag: Path | str) -> ReindexResult:
    """Make a bag folder whose MCAP file was not closed a whole rosbag2 bag again.

    The bag's one ``.mcap`` file is scanned (:func:`scan_mcap`) and what it holds is written
    anew with the rosbags writer (MCAP with summary, ``metadata.yaml``, format version 9)
    under the folder's name, as ``beatup_record`` names it; the original file is kept as
    ``<its name>.truncated``. A bag that already opens is left as it is.

    Raises
    ------
    BagRepairError
        If ``bag`` is not a folder with exactly one MCAP file that starts like one.

    """
    bag = Path(bag)
    if not bag.is_dir():
        raise BagRepairError(f'{bag} is not a bag folder')
    if bag_opens(bag):
        return ReindexResult(bag, *_counts(bag), scan=None, original=None)
    files = sorted(bag.glob('*.mcap'))
    if len(files) != 1:
        raise BagRepairError(f'{bag} holds {len(files)} .mcap files; reindex takes one')
    (source,) = files
    original = source.with_name(source.name + ORIGINAL_SUFFIX)
    if original.exists():
        raise BagRepairError(f'{original} exists already, not overwriting')
    work = bag / '.reindex'  # the new bag is built here, then moved into place
    scan = Scan()
    try:
        with source.open('rb') as file:
            _refuse_if_recording(file)
            shutil.rmtree(work, ignore_errors=True)
            writer = Writer(work / bag.name, version=9, storage_plugin=StoragePlugin.MCAP)
            writer.open()
            try:
                counts, types = _rewrite(scan_mcap(file, scan), writer)
                writer.set_custom_data('reindexed', f'{source.name}: {scan.stop}')
                writer.close()
            finally:
                if writer.storage is not None:  # not closed: an error
                    writer.abort()
        source.replace(original)
        (work / bag.name / f'{bag.name}.mcap').replace(bag / f'{bag.name}.mcap')
        (work / bag.name / 'metadata.yaml').replace(bag / 'metadata.yaml')  # last: whole
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return ReindexResult(bag, counts, types, scan, original)
