"""Streaming TFRecord reading and writing without TensorFlow.

WOMD ships its ``Scenario`` protos as TFRecord files. The format is simple (length, masked CRC32C of the length,
payload, masked CRC32C of the payload), so we read it in pure Python: one record at a time, never the whole file,
and without importing TensorFlow (which must stay out of PyTorch training processes). GZIP files are detected from
their magic bytes and inflated piece by piece. A bad checksum or a truncated record raises
:class:`CorruptRecordError` naming the file and the record index; given an ``on_corrupt`` callback the reader
reports the error instead and reads on (see :func:`iter_indexed_records`).
"""

from __future__ import annotations

import gzip
import io
import os
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import google_crc32c
import numpy as np

from niva.atomic import AtomicFile
from niva.errors import NivaError

_MASK_DELTA = 0xA282EAD8
_GZIP_MAGIC = b"\x1f\x8b"
_HEADER = 12  # uint64 length + uint32 masked CRC of the length
_FOOTER = 4  # uint32 masked CRC of the payload
_PIECE = 1 << 20  # bytes read (or inflated from 64 KiB of input) at a time: memory stays bounded whatever a length says
_GZIP_INPUT = 1 << 16
_SEARCH_WINDOW = 1 << 22  # bytes scanned per step while resynchronising after a damaged length
_MAX_LENGTH = 1 << 31  # a protobuf message cannot exceed 2 GiB: a longer length at a resync candidate is not a record


class CorruptRecordError(ValueError, NivaError):
    """A TFRecord file has a bad checksum, a truncated record or is not a TFRecord file.

    ``bytes_lost`` is None when one record was skipped with its framing intact (a bad payload checksum, a payload
    that is not a valid Scenario); otherwise the error describes a damaged region of that many bytes (a corrupt
    length, a truncated tail, an unreadable compressed stream) whose records cannot be counted.
    """

    def __init__(self, path: str | os.PathLike, record_index: int, reason: str, bytes_lost: int | None = None):
        self.path = str(path)
        self.record_index = record_index
        self.reason = reason
        self.bytes_lost = bytes_lost
        super().__init__(f"{self.path}: record {record_index}: {reason}")

    @property
    def is_damaged_region(self) -> bool:
        return self.bytes_lost is not None

    def __reduce__(self):  # picklable, so the error crosses from worker processes intact
        return type(self), (self.path, self.record_index, self.reason, self.bytes_lost)


@dataclass
class SkipTally:
    """What ``--skip-corrupt`` skipped: whole records (framing intact) and damaged regions (bytes lost).

    Callable, so an instance is itself an ``on_skip`` callback; picklable, so workers send theirs back.
    """

    records: int = 0
    regions: int = 0
    bytes_lost: int = 0
    messages: list[str] = field(default_factory=list)

    def __call__(self, err: CorruptRecordError) -> None:
        if err.is_damaged_region:
            self.regions += 1
            self.bytes_lost += int(err.bytes_lost or 0)
        else:
            self.records += 1
        self.messages.append(str(err))

    def merge(self, other: "SkipTally") -> None:
        self.records += other.records
        self.regions += other.regions
        self.bytes_lost += other.bytes_lost
        self.messages.extend(other.messages)

    @property
    def count(self) -> int:
        """Records skipped plus damaged regions (no ``__bool__``: an empty tally is still a valid callback)."""
        return self.records + self.regions

    def describe(self) -> str:
        """E.g. ``skipped 1 corrupt record(s); lost 812 bytes in 1 damaged region(s)``."""
        parts = [f"skipped {self.records} corrupt record(s)"] if self.records or not self.regions else []
        if self.regions:
            parts.append(f"lost {self.bytes_lost} bytes in {self.regions} damaged region(s)")
        return "; ".join(parts)


def masked_crc32c(data: bytes) -> int:
    """The TFRecord checksum: CRC32C rotated right by 15 bits plus a constant, modulo 2**32."""
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


class _Stream:
    """The record bytes of a plain or GZIP file, read forward in bounded pieces, with push-back (for resync).

    ``offset`` is the position of the next byte in the (uncompressed) record stream; ``size`` its total length
    when known without reading it all (plain files).
    """

    def __init__(self, path: str | os.PathLike):
        self._raw = open(path, "rb")
        try:
            self.compressed = self._raw.read(2) == _GZIP_MAGIC
            self._raw.seek(0)
            self.size: int | None = None if self.compressed else os.fstat(self._raw.fileno()).st_size
        except BaseException:
            self._raw.close()
            raise
        self.offset = 0
        self._buf = b""
        self._pos = 0
        self._inflater = None  # the zlib decompressor of the current GZIP member
        self._input = b""  # compressed bytes not yet fed to it

    def __enter__(self) -> "_Stream":
        return self

    def __exit__(self, *exc) -> None:
        self._raw.close()

    def _next_piece(self) -> bytes:
        """The next bytes of the record stream (b"" at its end)."""
        if not self.compressed:
            return self._raw.read(_PIECE)
        while True:
            if self._inflater is None:  # between members: skip zero padding, as gzip.GzipFile does
                self._input = self._input.lstrip(b"\0")
                while not self._input:
                    more = self._raw.read(_GZIP_INPUT)
                    if not more:
                        return b""
                    self._input = more.lstrip(b"\0")
                self._inflater = zlib.decompressobj(16 + zlib.MAX_WBITS)  # checks each member's CRC32 and size
            if not self._input:
                self._input = self._raw.read(_GZIP_INPUT)
                if not self._input:
                    raise EOFError("Compressed file ended before the end-of-stream marker was reached")
            out = self._inflater.decompress(self._input)
            if self._inflater.eof:
                self._input = self._inflater.unused_data
                self._inflater = None
            else:
                self._input = b""
            if out:
                return out

    def read(self, n: int) -> bytes:
        """``n`` bytes, fewer only at the end of the stream."""
        if not self.compressed and self._pos >= len(self._buf):  # plain, nothing pushed back: straight from the file
            out = self._raw.read(max(0, min(n, self.size - self.offset)))  # never allocates past the file's end
            self.offset += len(out)
            return out
        end = self._pos + n
        if end <= len(self._buf):
            out = self._buf[self._pos : end]
            self._pos = end
            self.offset += n
            return out
        parts = [self._buf[self._pos :]]
        got = len(parts[0])
        self.offset += got
        self._buf, self._pos = b"", 0
        while got < n:
            piece = self._next_piece()
            if not piece:
                break
            take = min(n - got, len(piece))
            parts.append(piece[:take])
            self._buf, self._pos = piece, take
            got += take
            self.offset += take
        return b"".join(parts)

    def unread(self, data: bytes) -> None:
        """Put ``data`` back in front of the stream (the next read returns it first)."""
        self._buf = data + self._buf[self._pos :]
        self._pos = 0
        self.offset -= len(data)


def _find_header(window: bytes, window_offset: int, total: int | None, at_end: bool) -> int | None:
    """Index in ``window`` of the first valid record header: its length's masked CRC matches and the record fits in
    what is left of the stream (``total`` bytes in all, or the window's end when ``at_end``).

    numpy reads the length at every position first (8 strided views, no copies), so the exact checks and the CRC
    run only at the few positions whose length is plausible at all.
    """
    last = len(window) - _HEADER  # the last position with a whole header
    bound = _MAX_LENGTH
    if total is not None:
        bound = min(bound, total - window_offset - _HEADER - _FOOTER)
    elif at_end:
        bound = min(bound, len(window) - _HEADER - _FOOTER)
    if last < 0 or bound < 0:
        return None
    candidates = []
    for k in range(min(8, last + 1)):
        lengths = np.frombuffer(window, "<u8", count=(last - k) // 8 + 1, offset=k)
        hits = np.flatnonzero(lengths <= bound)
        if hits.size:
            candidates.append(k + 8 * hits)
    if not candidates:
        return None
    for q in np.sort(np.concatenate(candidates)).tolist():
        length = int.from_bytes(window[q : q + 8], "little")
        if total is not None:
            left = total - window_offset - q
        else:
            left = len(window) - q if at_end else None
        if left is not None and length + _HEADER + _FOOTER > left:
            continue
        if masked_crc32c(window[q : q + 8]) == int.from_bytes(window[q + 8 : q + 12], "little"):
            return q
    return None


def _resync(stream: _Stream, damaged_header: bytes) -> bool:
    """Move ``stream`` to the next valid record header after ``damaged_header`` (just read); False at the end of the
    stream (everything after the damage is then consumed). The search buffer holds one window at a time."""
    window = damaged_header[1:]
    window_offset = stream.offset - len(window)
    while True:
        more = stream.read(_SEARCH_WINDOW)
        window = window + more
        at_end = len(more) < _SEARCH_WINDOW
        hit = _find_header(window, window_offset, stream.size, at_end)
        if hit is not None:
            stream.unread(window[hit:])
            return True
        if at_end:
            return False
        keep = _HEADER - 1  # a header may straddle the window's end
        window_offset += len(window) - keep
        window = window[-keep:]


def iter_indexed_records(
    path: str | os.PathLike,
    verify: bool = True,
    on_corrupt: Callable[[CorruptRecordError], None] | None = None,
) -> Iterator[tuple[int, bytes]]:
    """Yield ``(record index, payload)`` for every record of one TFRecord file (plain or GZIP), in order
    (:func:`iter_record_spans` without the offsets)."""
    for index, _, payload in iter_record_spans(path, verify, on_corrupt):
        yield index, payload


def iter_record_spans(
    path: str | os.PathLike,
    verify: bool = True,
    on_corrupt: Callable[[CorruptRecordError], None] | None = None,
    start_offset: int = 0,
    start_index: int = 0,
) -> Iterator[tuple[int, int, bytes]]:
    """Yield ``(record index, offset, payload)`` for every record of one TFRecord file (plain or GZIP), in order;
    ``offset`` is where the record's header starts in the (uncompressed) record stream, for :func:`read_record_at`.
    ``start_offset`` / ``start_index``: begin at the record whose header is at that offset of a plain file (from
    :func:`scan_record_offsets`), numbering it ``start_index`` - a part of a shard without reading what precedes it.

    Without ``on_corrupt`` the first bad checksum or truncation raises :class:`CorruptRecordError`. With it, the
    error is passed to ``on_corrupt`` and reading goes on where the framing allows: a bad payload checksum skips
    that record alone (the length was verified, so the next header is where it says); a bad length checksum loses
    the bytes up to the next position that holds a valid header (its 8-byte length has a matching masked CRC and
    fits in the rest of the file; false matches are ~2**-32 per position); a truncated tail or an unreadable
    compressed stream loses the rest of the file. Region errors carry ``bytes_lost`` (uncompressed bytes). After a
    damaged region, indices count the records read, so they may be lower than the records' true positions.
    """

    def report(index: int, reason: str, bytes_lost: int | None = None) -> None:
        err = CorruptRecordError(path, index, reason, bytes_lost)
        if on_corrupt is None:
            raise err
        on_corrupt(err)

    with _Stream(path) as stream:
        index = int(start_index)
        if start_offset:
            if stream.compressed:
                raise ValueError(f"{path}: a GZIP file cannot be read from byte {start_offset} (read it whole)")
            stream._raw.seek(int(start_offset))
            stream.offset = int(start_offset)
        while True:
            start = stream.offset
            try:
                header = stream.read(_HEADER)
                if not header:
                    return
                if len(header) < _HEADER:
                    report(index, f"truncated header ({len(header)} of {_HEADER} bytes): the last {len(header)} "
                                  f"bytes of the file are lost", len(header))
                    return
                length, length_crc = struct.unpack("<QI", header)
                if verify and masked_crc32c(header[:8]) != length_crc:
                    reason = "length checksum mismatch (not a TFRecord file, or corrupt)"
                    if on_corrupt is None:
                        raise CorruptRecordError(path, index, reason)
                    found = _resync(stream, header)
                    lost = stream.offset - start
                    unit = " (uncompressed)" if stream.compressed else ""
                    where = f"resynchronised at byte {stream.offset}{unit}" if found else "no valid record after it"
                    report(index, f"{reason} at byte {start}{unit}: lost {lost} bytes, {where}", lost)
                    if not found:
                        return
                    index += 1
                    continue
                left = None if stream.size is None else stream.size - stream.offset
                if left is not None and length + _FOOTER > left:  # plain file: known short without reading it
                    payload, footer = b"", b""
                    lost = _HEADER + left
                else:
                    payload = stream.read(length)
                    footer = stream.read(_FOOTER)
                    lost = stream.offset - start
                if len(payload) < length or len(footer) < _FOOTER:
                    report(index, f"truncated record (expected {length} payload bytes): the last {lost} bytes of "
                                  f"the file are lost", lost)
                    return
                if verify and masked_crc32c(payload) != struct.unpack("<I", footer)[0]:
                    report(index, "payload checksum mismatch")
                    index += 1
                    continue
            except (OSError, EOFError, zlib.error) as exc:
                kind = "compressed stream" if stream.compressed else "file"
                lost = stream.offset - start
                report(index, f"unreadable {kind} ({exc}): the rest of the file is lost ({lost} bytes read of it)",
                       lost)
                return
            yield index, start, payload
            index += 1


def scan_record_offsets(path: str | os.PathLike) -> list[int] | None:
    """Where every record of a plain TFRecord file starts, from its framing alone (each length and its checksum;
    the payloads are skipped by seeking, so a 300-record WOMD shard costs 300 small reads): what lets a distributed
    job split one shard into several tasks. None for a GZIP file (it cannot be seeked) or framing that is damaged or
    cut short (the caller then treats the file whole, with the reader's usual corrupt-record rules)."""
    offsets: list[int] = []
    with open(path, "rb") as f:
        if f.read(2) == _GZIP_MAGIC:
            return None
        size = os.fstat(f.fileno()).st_size
        pos = 0
        while pos < size:
            f.seek(pos)
            header = f.read(_HEADER)
            if len(header) < _HEADER:
                return None
            length, length_crc = struct.unpack("<QI", header)
            if masked_crc32c(header[:8]) != length_crc or pos + _HEADER + length + _FOOTER > size:
                return None
            offsets.append(pos)
            pos += _HEADER + length + _FOOTER
    return offsets


def read_record_at(path: str | os.PathLike, offset: int, index: int = -1) -> bytes:
    """The payload of the one record whose header starts at ``offset`` (as :func:`iter_record_spans` gave it),
    with both checksums verified: how a distributed worker reads its few scenarios of a shard without reading the
    records before them (a plain file seeks there; a GZIP file is inflated up to it). ``index`` only names the
    record in a :class:`CorruptRecordError`."""
    with _Stream(path) as stream:
        if stream.compressed:
            left = int(offset)
            while left > 0:
                skipped = len(stream.read(min(left, _PIECE)))
                if not skipped:
                    break
                left -= skipped
        else:
            stream._raw.seek(int(offset))
            stream.offset = int(offset)
        if stream.offset != offset:
            raise CorruptRecordError(path, index, f"the file ends before byte {offset} (it changed since it was read?)")
        header = stream.read(_HEADER)
        if len(header) < _HEADER:
            raise CorruptRecordError(path, index, f"truncated header at byte {offset}")
        length, length_crc = struct.unpack("<QI", header)
        if masked_crc32c(header[:8]) != length_crc:
            raise CorruptRecordError(path, index, f"length checksum mismatch at byte {offset} (the file changed "
                                                  "since it was read?)")
        payload = stream.read(length)
        footer = stream.read(_FOOTER)
        if len(payload) < length or len(footer) < _FOOTER:
            raise CorruptRecordError(path, index, f"truncated record at byte {offset}")
        if masked_crc32c(payload) != struct.unpack("<I", footer)[0]:
            raise CorruptRecordError(path, index, "payload checksum mismatch")
        return payload


def iter_records(
    path: str | os.PathLike,
    verify: bool = True,
    on_corrupt: Callable[[CorruptRecordError], None] | None = None,
) -> Iterator[bytes]:
    """Yield the payload of every record in one TFRecord file (plain or GZIP), in order (see
    :func:`iter_indexed_records` for ``on_corrupt``)."""
    for _, payload in iter_indexed_records(path, verify, on_corrupt):
        yield payload


def encode_record(payload: bytes) -> bytes:
    """One TFRecord frame for ``payload``."""
    length = struct.pack("<Q", len(payload))
    return length + struct.pack("<I", masked_crc32c(length)) + payload + struct.pack("<I", masked_crc32c(payload))


def write_records(path: str | os.PathLike, payloads: list[bytes] | Iterator[bytes], compress: bool = False) -> int:
    """Write records atomically (:class:`niva.atomic.AtomicFile`); returns the number written."""
    count = 0
    with AtomicFile(path) as sink:
        out: io.BufferedIOBase = (gzip.GzipFile(fileobj=sink.file, mode="wb", mtime=0)  # type: ignore
                                  if compress else sink.file)
        for payload in payloads:
            out.write(encode_record(payload))
            count += 1
        if compress:
            out.close()
    return count
