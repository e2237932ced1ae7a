"""Tables (CSV, TSV, whitespace-separated ``.dat``/``.txt``): one column per channel.

The layout is sniffed from the first lines: comment lines (``#`` or ``%``), the delimiter (``;``, ``,``,
tab or runs of whitespace), a decimal comma (with ``;``), and whether the first row is a header of names
(else the channels are ``c0, c1, ...`` or the client's ``names``). The numbers are parsed by pyarrow's
streaming CSV reader where it can (a one-character delimiter, no comment lines or NaN literals; a
streamed body while it arrives, ``parse_csv_stream``), else by pandas' C parser, which gives the same
numbers and the messages that name a line. After the parse: empty trailing columns (a trailing
delimiter) are dropped; a column with a value only in its first data row (the benchmark files' ``fs``,
``Ts``, overload flags) is metadata, and a sample-rate or time-step name (``fs``, ``Ts``, ``dt``) sets
``dt``; any other column with empty cells is refused, naming it, unless the client selects the others
(``columns``).
"""

from __future__ import annotations

import codecs
import csv
import io
import re
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from service.ingest import IngestError, RawRecord, open_bytes
from service.ingest.stream import BodyFeed

TIME_NAMES = ("time", "t")
RATE_NAMES = ("fs", "f_s", "samplerate", "sample_rate", "sampling_rate")  # dt = 1 / value
STEP_NAMES = ("ts", "t_s", "dt", "sampletime", "sample_time")  # dt = value
_COMMENTS = ("#", "%")
_SNIFF_BYTES = 64 * 1024
_SNIFF_LINES = 50
_BLOCK_ROWS = 1 << 17
_CHUNK_BYTES = 2 << 20  # the pieces of a table the fast path parses at once
_PARSE_THREADS = 2
_LINE_END = re.compile(r"\r\n|\r|\n")
_LINE_END_BYTES = re.compile(rb"\r\n|\r|\n")
_DECIMAL_COMMA = re.compile(r"^\s*[-+]?(\d+,\d*|,\d+)([eE][-+]?\d+)?\s*$")


def codec_for(encoding: str | None) -> str:
    """The Python codec for a content type's ``charset`` (UTF-8 with an optional BOM by default).

    Only text encodings are accepted: ``rot13``, ``base64``, ``zlib`` and other bytes-to-bytes codecs
    are refused with 415 like unknown names.
    """
    if not encoding or encoding.strip().strip('"').lower().replace("_", "-") in ("utf-8", "utf8"):
        return "utf-8-sig"
    try:
        info = codecs.lookup(encoding.strip().strip('"'))
    except LookupError:
        info = None
    if info is None or not getattr(info, "_is_text_encoding", True):
        raise IngestError(
            f"unknown charset {encoding!r} in the content type (not a text encoding); use utf-8 (the "
            "default) or e.g. latin-1",
            status=415,
            title="Unsupported media type",
        )
    return info.name


def _is_number(text: str, decimal: str = ".") -> bool:
    """What the table parser reads as a float (Python's ``float`` also takes ``1_000``; it does not)."""
    text = text.strip()
    if len(text) >= 2 and text[0] == text[-1] == '"':
        text = text[1:-1]
    if "_" in text:
        return False
    if decimal == ",":
        text = text.replace(",", ".")
    try:
        float(text)
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class Layout:
    """How a table's text is laid out (found by ``sniff``)."""

    delimiter: str | None  # None: runs of whitespace
    decimal: str
    comment: str | None
    skip: int  # lines before the first data row (comments, blank lines, the header)
    header: list[str] | None
    n_columns: int
    short_row: tuple[int, int] | None = None  # (file line, cells) of a data row shorter than the others

    def split(self, line: str) -> list[str]:
        """The cells of one line (quotes removed, cells stripped)."""
        if self.delimiter is None:
            return [c.strip('"') for c in line.split()]
        try:
            cells = next(csv.reader([line], delimiter=self.delimiter))
        except (csv.Error, StopIteration):
            cells = line.split(self.delimiter)
        return [c.strip() for c in cells]


def _choose_delimiter(lines: list[str]) -> str | None:
    for d in (";", ","):
        if all(d in line for line in lines):
            return d
    if all("\t" in line for line in lines):
        counts = {len(line.rstrip("\r\n").split("\t")) for line in lines}
        cells = [c.strip() for line in lines for c in line.strip().split("\t")]
        if len(counts) == 1 and not any(" " in c for c in cells):
            return "\t"
    return None


def sniff(sample: str) -> Layout:
    """The layout of a table whose first characters are ``sample``.

    Parameters
    ----------
    sample : str
        The start of the text (a partial last line is ignored when more text follows).

    Returns
    -------
    Layout
    """
    lines = _LINE_END.split(sample)
    comment = None
    content: list[tuple[int, str]] = []
    for i, line in enumerate(lines[:-1] if len(lines) > 1 else lines):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped[0] in _COMMENTS:
            comment = comment or stripped[0]
            continue
        content.append((i, line))
        if len(content) >= _SNIFF_LINES:
            break
    if not content:
        raise IngestError("the table is empty: no data rows (only blank or comment lines)")
    first_index, first = content[0]
    if first.lstrip()[:1] in ("{", "["):
        raise IngestError(
            "the CSV body looks like JSON; send a JSON record with content-type application/json"
        )
    delimiter = _choose_delimiter([line for _, line in content])
    probe = Layout(delimiter, ".", comment, 0, None, 0)
    data_cells = [c for _, line in content[1:] for c in probe.split(line)]
    decimal = "," if delimiter == ";" and any(_DECIMAL_COMMA.match(c) for c in data_cells) else "."
    cells = probe.split(first)
    if all(_is_number(c, decimal) or not c for c in cells):
        header = None
        skip = first_index
    else:
        header = cells
        skip = first_index + 1
    rows = [(i + 1, len(probe.split(line))) for i, line in content[1 if header else 0 :]]
    widest = max((w for _, w in rows), default=len(cells))
    short = next(((line, w) for line, w in rows if w < widest), None)
    n_columns = max(len(cells), widest)
    return Layout(delimiter, decimal, comment or "#", skip, header, n_columns, short)


class ColumnSink(Protocol):
    """Where the fast path also writes a table's rows as it parses them (``ColumnFile`` of the storage)."""

    def append(self, columns: list[np.ndarray]) -> None: ...


ColumnSinks = Callable[[int, int], ColumnSink | None]  # (columns, capacity in rows) -> a sink or None


def _columns_error(lineno: int, what: str) -> IngestError:
    return IngestError(
        f"line {lineno} has {what}",
        errors=[{"loc": ["line", lineno], "msg": "wrong number of columns", "type": "csv_columns"}],
    )


def _locate_bad_cell(
    text_lines: list[str], layout: Layout, names: list[str], first_line: int = 0
) -> IngestError:
    """The first cell that is not a number (or the first row with too many cells) in the lines of a table
    that follow its first ``first_line`` lines."""
    for lineno, line in enumerate(text_lines[layout.skip :], start=first_line + layout.skip + 1):
        line = line.split(layout.comment, 1)[0] if layout.comment else line
        if not line.strip():
            continue
        cells = layout.split(line)
        if len(cells) > layout.n_columns:
            return _columns_error(lineno, f"{len(cells)} columns; the first rows have {layout.n_columns}")
        for col, cell in zip(names, cells, strict=False):
            if cell and not _is_number(cell, layout.decimal):
                return IngestError(
                    f"line {lineno}, column {col!r}: {cell.strip()[:40]!r} is not a number",
                    errors=[{"loc": ["line", lineno, col], "msg": "not a number", "type": "float_parsing"}],
                )
    return IngestError(
        "the table could not be parsed as numbers (every data cell must be a number such as 1.5, "
        "-2e-3, one row per line)"
    )


def _read_numbers(body: bytes, codec: str, text: str | None, layout: Layout) -> np.ndarray:
    """All data cells as a float64 array of shape (n_columns, n_rows); empty cells are NaN.

    Parsed in blocks of rows into one array sized from the line count, so the parse holds the numbers
    once (plus a block) instead of per-block arrays and their concatenation.
    """
    import pandas as pd

    if text is None:
        source: io.IOBase = open_bytes(body, 3 if body.startswith(codecs.BOM_UTF8) else 0)
        n_max = max(body.count(b"\n"), body.count(b"\r")) + 1
    else:
        source = io.StringIO(text)
        n_max = max(text.count("\n"), text.count("\r")) + 1
    reader = pd.read_csv(
        source,
        sep=layout.delimiter if layout.delimiter is not None else r"\s+",
        header=None,
        names=list(range(layout.n_columns)),
        skiprows=layout.skip,
        comment=layout.comment,
        decimal=layout.decimal,
        dtype=np.float64,
        skipinitialspace=True,
        keep_default_na=False,
        na_values=[""],
        quotechar='"',
        engine="c",
        encoding="utf-8" if text is None else None,
        chunksize=_BLOCK_ROWS,
    )
    out = np.empty((layout.n_columns, n_max))
    rows = 0
    with reader:
        for block in reader:
            k = len(block)
            out[:, rows : rows + k] = block.to_numpy(dtype=np.float64).T
            rows += k
    return out[:, :rows]


def _split_names(value: str | None) -> list[str] | None:
    if value is None:
        return None
    return [n.strip() for n in next(csv.reader([value]))]


class _Source:
    """A table's bytes: ``head`` (the first ``_SNIFF_BYTES``), a stream from an offset in it, the whole."""

    def __init__(self, body: bytes | bytearray) -> None:
        self._body = body
        self.size_hint: int | None = len(body)

    def head(self) -> bytes | bytearray | memoryview:
        return memoryview(self._body)[:_SNIFF_BYTES]

    def complete(self) -> bool:
        """Whether ``head`` is the whole body."""
        return len(self._body) <= _SNIFF_BYTES

    def stream_from(self, offset: int) -> io.RawIOBase:
        return _Chain(memoryview(self._body)[offset:], None)

    def whole(self) -> bytes | bytearray:
        return self._body


class _StreamedSource(_Source):
    """A body read from a ``BodyFeed`` as it arrives; ``whole`` reads the rest of it into memory."""

    def __init__(self, feed: BodyFeed) -> None:
        self._feed = feed
        self.size_hint = feed.size
        self._head = bytearray(_SNIFF_BYTES)
        del self._head[_read_full(feed, self._head) :]
        self._whole: bytearray | None = None

    def head(self) -> bytearray:
        return self._head

    def complete(self) -> bool:
        return len(self._head) < _SNIFF_BYTES

    def stream_from(self, offset: int) -> io.RawIOBase:
        return _Chain(memoryview(self._head)[offset:], self._feed)

    def whole(self) -> bytearray:
        """The whole body (only while ``stream_from`` has not been read from)."""
        if self._whole is None:
            self._whole = self._head + self._feed.read_all()
        return self._whole


def _read_full(stream: Any, buffer: bytearray | memoryview) -> int:
    """Fill ``buffer`` from ``stream`` (``readinto``) unless it ends first; the bytes read."""
    view = memoryview(buffer)
    got = 0
    while got < len(view) and (k := stream.readinto(view[got:])):
        got += k
    return got


class _Chain(io.RawIOBase):
    """``first`` and then ``rest`` (if any) as one stream: the rest of the body after the sniffed head."""

    def __init__(self, first: memoryview, rest: BodyFeed | None) -> None:
        super().__init__()
        self._first = first
        self._rest = rest

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        view = memoryview(buffer).cast("B")
        if len(self._first):
            k = min(len(view), len(self._first))
            view[:k] = self._first[:k]
            self._first = self._first[k:]
            return k
        return self._rest.readinto(view) if self._rest is not None else 0


def _data_offset(head: bytes | bytearray | memoryview, skip: int) -> int | None:
    """The byte offset in ``head`` of the line after the first ``skip`` lines (None: not within it)."""
    offset = 3 if bytes(head[:3]) == codecs.BOM_UTF8 else 0
    if skip == 0:
        return offset
    for k, m in enumerate(_LINE_END_BYTES.finditer(head), start=1):
        if k == skip:
            end = m.end()
            if m.group() == b"\r" and end == len(head):
                return None  # a CR at the end of the head may be half of a CRLF
            return end
    return None


class _ChunkParser:
    """pyarrow's CSV reader on one piece of a table that holds whole lines (one thread each, no GIL).

    Every line of a piece must be a row: an empty line (which pyarrow reads as a row of empty cells)
    makes the piece one the fast path does not read, so a piece's lines are its rows.
    """

    def __init__(self, layout: Layout) -> None:
        import pyarrow as pa
        import pyarrow.csv as pc

        self._pa, self._pc = pa, pc
        self.n_columns = layout.n_columns
        self._names = [str(i) for i in range(layout.n_columns)]
        self._parse = pc.ParseOptions(delimiter=layout.delimiter, quote_char='"', ignore_empty_lines=False)
        self._convert = pc.ConvertOptions(
            column_types=dict.fromkeys(self._names, pa.float64()),
            null_values=[""],
            strings_can_be_null=False,
            decimal_point=layout.decimal,
        )

    def __call__(self, chunk: memoryview) -> _Piece | None:
        """The piece's columns (empty cells NaN); None if pyarrow refuses it or a cell is a NaN literal."""
        pa, pc = self._pa, self._pc
        read = pc.ReadOptions(column_names=self._names, use_threads=False, block_size=len(chunk) + 1)
        try:
            table = pc.read_csv(
                pa.BufferReader(pa.py_buffer(chunk)),
                read_options=read,
                parse_options=self._parse,
                convert_options=self._convert,
            )
        except pa.ArrowInvalid:
            return None
        columns, empty, all_empty = [], {}, None
        for j, column in enumerate(table.columns):
            values = column.to_numpy()
            nan = np.isnan(values)
            if np.count_nonzero(nan) != column.null_count:
                return None  # a NaN literal: the general path says what it is
            if column.null_count:
                empty[j] = int(np.argmax(nan))
                all_empty = nan if all_empty is None else all_empty & nan
            columns.append(values)
        if len(empty) == len(columns) and all_empty is not None and all_empty.any():
            return None  # a row of empty cells, or an empty line (pyarrow reads it as one), the general
            # path's to tell apart
        return _Piece(columns, table.num_rows, empty)


@dataclass(frozen=True)
class _Piece:
    """A parsed piece of a table: its columns, rows (one per line) and first empty cell per column."""

    columns: list[np.ndarray]
    rows: int
    empty: dict[int, int]  # column -> the piece's row of its first empty cell (columns that have one)


def _line_chunks(stream: Any, size: int, spare: list[bytearray]) -> Iterator[memoryview]:
    """The bytes of ``stream`` (``readinto``) in pieces of about ``size`` bytes that end at a line end.

    Each piece is a view of its own buffer, taken from ``spare`` when one is there (the caller puts a
    buffer back, ``piece.obj``, once it is done with the piece: fresh memory costs a page fault per
    4 KiB); the last piece is what follows the last line end. A piece grows past ``size`` only for a
    line longer than that.
    """
    carry = b""
    while True:
        need = len(carry) + size
        buf = spare.pop() if spare and len(spare[-1]) >= need else bytearray(need)
        buf[: len(carry)] = carry
        n = len(carry) + _read_full(stream, memoryview(buf)[len(carry) : need])
        if n == len(carry):
            if carry:
                yield memoryview(buf)[:n]
            return
        newline = buf.rfind(b"\n", 0, n)
        # LF, CRLF or CR; not a CR in the last place, which may be half of a CRLF (an empty line after it)
        cut = max(newline, buf.rfind(b"\r", newline + 1, n - 1)) + 1
        if cut == 0:  # no line end yet: read on
            carry = bytes(buf[:n])
            spare.append(buf)
            continue
        carry = bytes(buf[cut:n])
        yield memoryview(buf)[:cut]


@dataclass(frozen=True)
class _FastRows:
    """What the fast path read: the rows it parsed, the file line of each column's first empty cell, and,
    if it stopped at a piece it could not read, the body from that piece on for the general path."""

    data: np.ndarray  # (n_columns, rows)
    empty_lines: dict[int, int]  # column -> file line (1-based) of its first empty cell, if it has one
    rest: bytearray | None = None  # the body from the first line the fast path did not read
    rest_line: int = 0  # the file lines before ``rest``


def _arrow_numbers(
    source: _Source, head_text: str, layout: Layout, sinks: ColumnSinks | None = None
) -> _FastRows | None:
    """The data cells as ``_read_numbers`` gives them, read by pyarrow's CSV reader; None if it cannot
    start (then the general path reads the whole body).

    The fast path for a table with a one-character delimiter. The data rows are cut into pieces of whole
    lines as they arrive (``_line_chunks``, so a streamed body is parsed while it comes in) and the pieces
    are parsed by ``_PARSE_THREADS`` threads at once (``_ChunkParser``), each into its rows of one array
    sized from the body's length and the head's line lengths (grown if short). The rows placed are also
    appended to the sink that ``sinks`` gives for the array's shape, if any. The reader does no comment
    lines, whitespace runs or NaN literals and refuses rows of another width: at the first piece with any
    of these it stops, and hands the rest of the body (that piece on) to the general path, which gives
    the same numbers and the precise messages. The body is never kept whole.
    """
    if layout.delimiter is None or layout.n_columns == 0:
        return None
    head = source.head()
    offset = _data_offset(head, layout.skip)
    if offset is None:
        return None
    data_lines = _LINE_END.split(head_text)[layout.skip : -1]
    per_row = max(1.0, sum(len(x) + 1 for x in data_lines) / max(1, len(data_lines)))
    total = (source.size_hint or len(head)) - offset
    out = np.empty((layout.n_columns, int(total / per_row * 1.02) + 1024))
    sink = sinks(*out.shape) if sinks is not None else None
    rows = 0  # rows placed, one per line after the first layout.skip lines
    empty_lines: dict[int, int] = {}

    def place(piece: _Piece) -> None:
        nonlocal out, rows
        k = piece.rows
        if rows + k > out.shape[1]:
            grown = np.empty((layout.n_columns, max(rows + k, int(out.shape[1] * 1.25))))
            grown[:, :rows] = out[:, :rows]
            out = grown
        for j, values in enumerate(piece.columns):
            out[j, rows : rows + k] = values
        if sink is not None:
            sink.append(piece.columns)
        for j, row in piece.empty.items():
            empty_lines.setdefault(j, layout.skip + rows + row + 1)
        rows += k

    parse = _ChunkParser(layout)
    spare: list[bytearray] = []
    pieces = _line_chunks(source.stream_from(offset), _CHUNK_BYTES, spare)
    pending: deque[tuple[memoryview, Future[_Piece | None]]] = deque()

    def stopped(chunk: memoryview) -> _FastRows:
        rest = bytearray(chunk)
        for later, _ in pending:
            rest += later
        for later in pieces:
            rest += later
        return _FastRows(out[:, :rows], empty_lines, rest, layout.skip + rows)

    def place_first() -> _FastRows | None:
        """Place the first pending piece (its buffer back to ``spare``); if it could not be read, what
        the fast path read and the rest of the body."""
        chunk, future = pending.popleft()
        if (piece := future.result()) is None:
            return stopped(chunk)
        place(piece)
        spare.append(chunk.obj)  # type: ignore[arg-type]
        return None

    with ThreadPoolExecutor(_PARSE_THREADS, thread_name_prefix="sysid-csv") as pool:
        try:
            for chunk in pieces:
                pending.append((chunk, pool.submit(parse, chunk)))
                while pending and (len(pending) > _PARSE_THREADS or pending[0][1].done()):
                    if (stop := place_first()) is not None:
                        return stop
            while pending:
                if (stop := place_first()) is not None:
                    return stop
        finally:
            for _, future in pending:
                future.cancel()
    return _FastRows(out[:, :rows], empty_lines)


def parse_csv(
    body: bytes,
    *,
    dt: float | None = None,
    t0: float | None = None,
    time_column: str | None = None,
    name: str | None = None,
    encoding: str | None = None,
    names: str | None = None,
    columns: str | None = None,
) -> RawRecord:
    """Parse a table record body.

    Parameters
    ----------
    body : bytes
        UTF-8 text (or ``encoding``); an optional header row of names; delimiter ``,``, ``;``, tab or
        whitespace (sniffed); fields may be quoted (``"1.5"``); lines end in LF, CRLF or CR.
    dt, t0 : float, optional
        Sample time and start time when there is no time column (``dt`` also overrides a sample-rate
        column).
    time_column : str, optional
        Name of the time column (default: a column called ``time`` or ``t``).
    encoding : str, optional
        Text encoding (the ``charset`` of the content type); default UTF-8 (a BOM is skipped).
    names : str, optional
        Comma-separated channel names for the columns (replacing a header row, or ``c0, c1, ...``).
    columns : str, optional
        Comma-separated names of the columns to keep as channels (the others are ignored).

    Returns
    -------
    RawRecord
    """
    return _parse_table(
        _Source(body),
        dt=dt,
        t0=t0,
        time_column=time_column,
        name=name,
        encoding=encoding,
        names=names,
        columns=columns,
    )


def parse_csv_stream(feed: BodyFeed, sinks: ColumnSinks | None = None, **options: Any) -> RawRecord:
    """Parse a table while its body arrives through ``feed`` (the options of ``parse_csv``).

    A UTF-8 table with a one-character delimiter is parsed piece by piece as the bytes come in, and the
    body is never held whole in memory: the general path (other dialects, other encodings, a comment
    line further on, error messages that name a line) reads only what follows the rows the fast path
    read (``_arrow_numbers``). The rows the fast path parses are also appended to the sink ``sinks``
    gives; the record then says which table column each of its arrays is (``RawRecord.table_columns``).
    """
    return _parse_table(_StreamedSource(feed), sinks, **options)


def _parse_table(
    source: _Source,
    sinks: ColumnSinks | None = None,
    *,
    dt: float | None = None,
    t0: float | None = None,
    time_column: str | None = None,
    name: str | None = None,
    encoding: str | None = None,
    names: str | None = None,
    columns: str | None = None,
) -> RawRecord:
    codec = codec_for(encoding)
    text: str | None = None
    try:
        if codec == "utf-8-sig":
            head = source.head()
            sample = codecs.getincrementaldecoder("utf-8-sig")().decode(head)
            if source.complete():
                bytes(head).decode("utf-8-sig")
        else:
            text = source.whole().decode(codec)
            sample = text[:_SNIFF_BYTES]
    except UnicodeDecodeError as exc:
        what = "UTF-8" if codec == "utf-8-sig" else encoding
        hint = "" if encoding else "; declare another one, e.g. content-type: text/csv; charset=latin-1"
        raise IngestError(f"the CSV body is not {what} text: {exc}{hint}") from None
    if not source.complete() or (text is not None and len(text) > _SNIFF_BYTES):
        sample += "\n"  # a partial last line is dropped by sniff; keep the complete ones
        sample = sample[: sample.rfind("\n", 0, len(sample) - 1) + 1] or sample
    layout = sniff(sample.lstrip("\ufeff"))
    header = layout.header
    raw_names = header + [""] * (layout.n_columns - len(header)) if header else None
    fast = _arrow_numbers(source, sample, layout, sinks) if text is None else None
    n_fast = 0 if fast is None else fast.data.shape[1]
    # what the general path reads (if it runs): the whole body, or what follows the rows the fast path
    # read; the file lines before it; its layout
    rest: bytes | bytearray | None = None
    rest_line, rest_layout = 0, layout
    if fast is None:
        rest = source.whole()
    elif fast.rest is not None:
        rest, rest_line, rest_layout = fast.rest, fast.rest_line, replace(layout, skip=0)

    def rest_text() -> str:
        assert rest is not None
        return text if text is not None else rest.decode("utf-8-sig", errors="replace")

    if rest is None:
        assert fast is not None
        data = fast.data
    else:
        try:
            data = _read_numbers(rest, codec, text, rest_layout)
        except UnicodeDecodeError as exc:
            raise IngestError(
                f"the CSV body is not UTF-8 text: {exc}; declare another one, e.g. content-type: text/csv; "
                "charset=latin-1"
            ) from None
        except (ValueError, IndexError):  # a cell that is not a number, or a row with too many cells
            shown = raw_names or [f"c{i}" for i in range(layout.n_columns)]
            raise _locate_bad_cell(_LINE_END.split(rest_text()), rest_layout, shown, rest_line) from None
        if fast is not None:
            data = np.concatenate([fast.data, data], axis=1)
    if data.shape[1] == 0:
        raise IngestError("the table is empty: a header but no data rows")
    if layout.short_row is not None:
        line, width = layout.short_row
        raise _columns_error(line, f"{width} columns; the rows before it have more")

    unnamed_empty = [np.isnan(data[i]).all() and not _name_at(raw_names, i) for i in range(layout.n_columns)]
    keep = [i for i in range(layout.n_columns) if not unnamed_empty[i]]
    for i in keep:
        if raw_names is not None and not raw_names[i]:
            raise IngestError(f"header column {i + 1} has no name")
    col_names = [raw_names[i] for i in keep] if raw_names is not None else [f"c{k}" for k in range(len(keep))]
    given = _split_names(names)
    if given is not None:
        if len(given) != len(keep):
            raise IngestError(
                f"?names= gives {len(given)} names but the table has {len(keep)} columns",
                errors=[{"loc": ["query", "names"], "msg": f"expected {len(keep)} names", "type": "value"}],
            )
        col_names = given
    dupes = sorted({c for c in col_names if col_names.count(c) > 1})
    if dupes:
        raise IngestError(
            f"duplicate column name(s) {dupes} in the table header",
            errors=[{"loc": ["header", c], "msg": "duplicate", "type": "duplicate"} for c in dupes],
        )
    cols = dict(zip(col_names, (data[i] for i in keep), strict=True))
    column_of = dict(zip(col_names, keep, strict=True))

    def empty_cell(col: str, row: int) -> IngestError:
        if row < n_fast:  # the fast path knows the line
            assert fast is not None
            return _gap_error(fast.empty_lines[column_of[col]], col)
        return _empty_cell(rest_text(), rest_layout, col, row - n_fast, rest_line)

    lower = [c.lower() for c in col_names]
    if time_column is not None:
        if time_column not in col_names:
            raise IngestError(f"time column {time_column!r} is not in the columns {col_names}")
        time_name: str | None = time_column
    else:
        time_name = next((col_names[lower.index(t)] for t in TIME_NAMES if t in lower), None)
    selected = _split_names(columns)
    if selected is not None:
        missing = [c for c in selected if c not in cols]
        if missing:
            raise IngestError(f"?columns= names {missing}, which are not in the columns {col_names}")

    metadata: dict[str, float] = {}
    dt_from_file: float | None = None
    channels: dict[str, np.ndarray] = {}
    n_rows = data.shape[1]
    for col, values in cols.items():
        if col == time_name:
            continue
        empty = np.isnan(values)
        if n_rows >= 2 and not empty[0] and empty[1:].all() and (selected is None or col not in selected):
            value = float(values[0])
            metadata[col] = value
            if col.lower() in RATE_NAMES and value > 0:
                dt_from_file = 1.0 / value
            elif col.lower() in STEP_NAMES and value > 0:
                dt_from_file = value
            continue
        if selected is not None and col not in selected:
            continue
        if empty.any():
            raise empty_cell(col, int(np.argmax(empty)))
        channels[col] = np.ascontiguousarray(values)
    time = None
    if time_name is not None:
        if dt is not None:
            raise IngestError(
                f"the table has a time column ({time_name!r}) and ?dt= was given; give one of them"
            )
        time = np.ascontiguousarray(cols[time_name])
    stored = [*channels, *([time_name] if time is not None else [])]
    return RawRecord(
        channels=channels,
        dt=dt if dt is not None else (dt_from_file if time is None else None),
        t0=float(t0 or 0.0),
        time=time,
        time_source=f"time column {time_name!r}" if time_name is not None else "time",
        name=name,
        metadata=metadata,
        source_format="csv",
        first_data_line=layout.skip + 1,
        table_columns=[column_of[c] for c in stored] if rest is None else None,
    )


def _gap_error(lineno: int, col: str) -> IngestError:
    return IngestError(
        f"line {lineno}, column {col!r}: the cell is empty (or NaN); select the other columns with "
        "?columns= to leave this one out",
        errors=[{"loc": ["line", lineno, col], "msg": "empty cell", "type": "missing"}],
    )


def _empty_cell(full: str, layout: Layout, col: str, row: int, first_line: int = 0) -> IngestError:
    """The error for an empty cell of column ``col`` in data row ``row`` (0-based) of the text ``full``
    (the table after its first ``first_line`` lines): a short row or a gap."""
    seen = -1
    for lineno, line in enumerate(_LINE_END.split(full)[layout.skip :], start=first_line + layout.skip + 1):
        content = line.split(layout.comment, 1)[0] if layout.comment else line
        if not content.strip():
            continue
        seen += 1
        if seen == row:
            cells = layout.split(content)
            if len(cells) < layout.n_columns:
                return _columns_error(lineno, f"{len(cells)} columns; the first rows have {layout.n_columns}")
            return _gap_error(lineno, col)
    return IngestError(f"column {col!r} has an empty cell in data row {row + 1}")


def _name_at(names: list[str] | None, i: int) -> str:
    return names[i] if names is not None else ""
