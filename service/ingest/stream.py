"""A request body handed from the event loop to a parser thread while it arrives.

The upload route reads the body chunk by chunk on the event loop and ``put``s each chunk into a
``BodyFeed``; a parser thread reads the same bytes as a file (``read``/``readinto``) at the same time, so
the parse overlaps the transfer and the body is never held whole for the formats that parse as a stream
(tables). At most ``max_buffered`` bytes wait between the two: past that, ``put`` waits for the reader.
"""

from __future__ import annotations

import asyncio
import io
import threading
from collections import deque
from typing import Any


class BodyAbortedError(Exception):
    """The body will not be complete (the client went away or it was refused mid-stream)."""


class BodyFeed(io.RawIOBase):
    """Bytes put by the event loop, read as a blocking, non-seekable binary file by one other thread.

    Parameters
    ----------
    size : int or None
        The declared ``Content-Length``, if any (a hint for the readers' allocations).
    max_buffered : int
        Bytes that may wait for the reader before ``put`` blocks the producer.
    """

    def __init__(self, size: int | None = None, max_buffered: int = 2 * 1024 * 1024) -> None:
        super().__init__()
        self.size = size
        self.max_buffered = max_buffered
        self._chunks: deque[memoryview] = deque()
        self._buffered = 0
        self._eof = False
        self._error: BaseException | None = None
        self._reader_done = False
        self._cond = threading.Condition()
        self._room: asyncio.Future[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.position = 0  # bytes handed to the reader so far

    # ------------------------------------------------------------------ producer (event loop)
    async def put(self, chunk: bytes) -> None:
        """Add ``chunk``; waits while ``max_buffered`` bytes are waiting for the reader."""
        if not chunk:
            return
        with self._cond:
            if self._reader_done:
                return  # the reader stopped (an error was found): the rest of the body is dropped
            self._chunks.append(memoryview(chunk))
            self._buffered += len(chunk)
            self._cond.notify_all()
            full = self._buffered > self.max_buffered
            if full:
                self._loop = asyncio.get_running_loop()
                self._room = self._loop.create_future()
                room = self._room
        if full:
            await room

    def finish(self) -> None:
        """The body is complete: the reader sees the end after the bytes put so far."""
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def abort(self, error: BaseException | None = None) -> None:
        """The body will not be complete: the reader's next read raises ``BodyAbortedError``."""
        with self._cond:
            self._error = error or BodyAbortedError("the request body was not received whole")
            self._eof = True
            self._cond.notify_all()

    # ------------------------------------------------------------------ consumer (parser thread)
    def readable(self) -> bool:
        return True

    def reader_done(self) -> None:
        """The reader will read no more: later ``put``s drop their chunks and never wait."""
        with self._cond:
            self._reader_done = True
            self._chunks.clear()
            self._buffered = 0
            self._wake_producer()

    def _wake_producer(self) -> None:
        if self._room is not None and self._buffered <= self.max_buffered // 2 or self._reader_done:
            room, self._room = self._room, None
            if room is not None and self._loop is not None:
                self._loop.call_soon_threadsafe(_resolve, room)

    def readinto(self, buffer: Any) -> int:
        """Fill ``buffer`` with the next bytes; waits for them; 0 at the end of the body."""
        view = memoryview(buffer).cast("B")
        with self._cond:
            while not self._chunks and not self._eof:
                self._cond.wait()
            if self._error is not None:
                raise BodyAbortedError(str(self._error))
            n = 0
            while self._chunks and n < len(view):
                head = self._chunks[0]
                k = min(len(head), len(view) - n)
                view[n : n + k] = head[:k]
                n += k
                if k == len(head):
                    self._chunks.popleft()
                else:
                    self._chunks[0] = head[k:]
            self._buffered -= n
            self.position += n
            self._wake_producer()
            return n

    def peek_head(self, n: int) -> bytes:
        """The first ``n`` bytes of the body (fewer if it is shorter), without consuming them."""
        with self._cond:
            while self._buffered < n and not self._eof and self.position == 0:
                self._cond.wait()
            if self._error is not None:
                raise BodyAbortedError(str(self._error))
            if self.position:
                return b""
            out = bytearray()
            for chunk in self._chunks:
                if len(out) >= n:
                    break
                out += chunk[: n - len(out)]
            return bytes(out)

    def read_all(self) -> bytearray:
        """The rest of the body, in one bytearray sized from the declared length."""
        out = bytearray(max(0, (self.size or 0) - self.position))
        got = 0
        with memoryview(out) as view:
            while got < len(out):
                k = self.readinto(view[got:])
                if k == 0:
                    break
                got += k
        del out[got:]
        more = bytearray(1 << 20)
        while k := self.readinto(more):  # past the declared length (or none was declared)
            out += memoryview(more)[:k]
        return out


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)
