"""The live tap: every tick of a running rtctl, to subscribers on a Unix socket.

Served from the recorder's writer process, which already receives every 0.1 s block of rows
through shared memory (:mod:`rtctl.runtime.record`): the loop does nothing more for it, and
no subscriber can stand between the loop and its deadline. The socket is beside the status
socket (:func:`tap_path`: ``NAME.sock`` -> ``NAME.tap``), mode 0660 as that one, bound by
rtctl before the writer starts (errors in one line there) and handed to the writer.

Protocol (one connection, one subscription):

1. the subscriber sends one JSON line (at most :data:`MAX_REQUEST` bytes):
   ``{"bin_ticks": N, "channels": [...]}``, both optional. ``bin_ticks`` 1 (the default):
   every row; more: per bin of N ticks each channel's min and max, so no spike is lost.
   ``channels``: recorded columns (default all; ``t_s`` and ``tick`` always lead);
2. the tap answers one JSON line, ``{"columns", "bin_ticks", "kind": "rows"|"minmax",
   "period_s", "block_rows", "next_seq"}``, or ``{"error": ...}`` and closes;
3. then frames, until the run ends (the tap closes the connection): a header
   :data:`FRAME` (``b"RTAP"``, kind 0 rows or 1 minmax, the block's sequence number, rows,
   columns), then rows x columns little-endian float64 (minmax: per bin its min row, then
   its max row). Sequence numbers count the writer's blocks from 0; a gap is blocks this
   subscriber missed (it fell more than :data:`QUEUE_BLOCKS` behind). A minmax bin may
   straddle blocks: its frame carries the sequence number of the block that completed it.

A subscriber is never waited for: its frames queue in the tap (at most :data:`QUEUE_BLOCKS`,
then the oldest go), and one that takes nothing for :data:`STALL_S` is dropped. At most
:data:`MAX_SUBSCRIBERS` at once; the next is refused with an error line. Not real-time: a
thread of the writer process.
"""

from __future__ import annotations

import collections
import json
import os
import select
import selectors
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from rtctl.runtime.timing import name_thread

__all__ = ["TapServer", "Subscription", "TapError", "tap_path", "FRAME", "MAX_SUBSCRIBERS", "QUEUE_BLOCKS",
           "STALL_S", "MAX_REQUEST"]

FRAME = struct.Struct("<4sIqII")         # magic, kind, sequence number, rows, columns
MAGIC = b"RTAP"
ROWS, MINMAX = 0, 1
MAX_SUBSCRIBERS = 8
QUEUE_BLOCKS = 50                        # 5 s of blocks waiting for one subscriber
STALL_S = 5.0                            # nothing taken for this long, with frames waiting: dropped
REQUEST_S = 2.0                          # the subscription line must come within this
MAX_REQUEST = 4096
LEADING = ("t_s", "tick")


class TapError(Exception):
    """A tap refused the subscription or is not there (one line)."""


def tap_path(status_socket: str | os.PathLike) -> Path:
    """The tap's socket beside the status socket: ``NAME.sock`` -> ``NAME.tap``."""
    p = Path(status_socket)
    return p.with_suffix(".tap") if p.suffix == ".sock" else p.with_name(p.name + ".tap")


@dataclass
class _Sub:
    sock: socket.socket
    since: float
    inbuf: bytes = b""
    cols: np.ndarray | None = None       # column indices, once subscribed
    bin_ticks: int = 1
    rest: np.ndarray | None = None       # rows of a bin not yet complete
    queue: collections.deque = field(default_factory=collections.deque)
    out: memoryview | None = None        # the frame being sent
    progress: float = 0.0                # when it last took bytes (or had nothing waiting)
    skip_before: int = 0                 # blocks published before it subscribed are not its
    last_seq: int = 0                    # the last block it was given
    half_closed: bool = False            # it shut its side down: it still reads
    events: int = selectors.EVENT_READ   # what the selector watches for it (0: nothing)


class TapServer(threading.Thread):
    """Serves the writer's blocks on ``sock`` (a listening Unix socket, :func:`bind_unix`).

    ``publish(rows)`` (the writer, for every block, in order) never blocks: the block goes to
    this thread, which slices, bins and sends it to each subscriber. ``close()`` at the end
    of the run flushes what is queued (briefly), closes every connection and removes the
    socket file if it is still the one bound.
    """

    def __init__(self, sock: socket.socket, path: str | os.PathLike, columns: Sequence[str], *,
                 period_s: float, block_rows: int, max_subscribers: int = MAX_SUBSCRIBERS,
                 queue_blocks: int = QUEUE_BLOCKS, stall_s: float = STALL_S) -> None:
        super().__init__(name="rtctl-tap", daemon=True)
        self.sock, self.path, self.columns = sock, Path(path), list(columns)
        self.period_s, self.block_rows = float(period_s), int(block_rows)
        self.max_subscribers, self.queue_blocks, self.stall_s = max_subscribers, queue_blocks, stall_s
        self._index = {c: i for i, c in enumerate(self.columns)}
        try:
            self._inode = os.stat(self.path).st_ino
        except OSError:
            self._inode = None
        self.sock.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel.register(self.sock, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._blocks: collections.deque = collections.deque(maxlen=queue_blocks)
        self._lock = threading.Lock()
        self._subs: dict[int, _Sub] = {}
        self._seq = 0                    # the next block's sequence number (writer side)
        self._closing = False
        self.refused = self.dropped = 0

    # ------------------------------------------------------------------ the writer's side
    def publish(self, rows: np.ndarray) -> None:
        """One block (rows x the recorded columns), in order. Returns at once."""
        with self._lock:
            self._blocks.append((self._seq, rows))
            self._seq += 1
        self._wake()

    def close(self, flush_s: float = 1.0) -> None:
        """The run's end: queued frames get ``flush_s`` to go, then every connection closes."""
        self._closing = True
        self._wake()
        if self.is_alive():
            self.join(flush_s + 1.0)
        for fd in list(self._subs):
            self._drop(fd)
        try:
            if self._inode is not None and os.stat(self.path).st_ino == self._inode:
                os.unlink(self.path)
        except OSError:
            pass
        for s in (self.sock, self._wake_r, self._wake_w):
            s.close()
        self._sel.close()

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x")
        except OSError:                  # the pipe is full: a wake-up is already pending
            pass

    # ------------------------------------------------------------------ the thread
    def run(self) -> None:
        name_thread("rtctl-tap")
        flush_until = None
        while True:
            now = time.monotonic()
            if self._closing:
                flush_until = flush_until or now + 1.0
                self._take_blocks(final=True)
                if now >= flush_until or not any(s.out is not None or s.queue for s in self._subs.values()):
                    return
            for key, mask in self._sel.select(0.2):
                try:
                    if key.data == "listen":
                        self._accept()
                    elif key.data == "wake":
                        try:
                            while self._wake_r.recv(4096):
                                pass
                        except (BlockingIOError, InterruptedError):
                            pass
                    else:
                        self._service(key.data, mask)
                except Exception:        # one bad connection never ends the tap
                    if isinstance(key.data, int):
                        self._drop(key.data)
            self._take_blocks()
            now = time.monotonic()
            for fd, s in list(self._subs.items()):
                if s.cols is None and now - s.since > REQUEST_S:
                    self._drop(fd)                               # never said what it wants
                elif (s.out is not None or s.queue) and now - s.progress > self.stall_s:
                    self._drop(fd)                               # stuck: takes nothing
                    self.dropped += 1

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            if len(self._subs) >= self.max_subscribers:
                self.refused += 1
                try:
                    conn.setblocking(False)
                    conn.send(_line({"error": f"the tap serves {self.max_subscribers} subscribers, "
                                              f"all taken; try again later"}))
                except OSError:
                    pass
                conn.close()
                continue
            conn.setblocking(False)
            now = time.monotonic()
            self._subs[conn.fileno()] = _Sub(conn, now, progress=now)
            self._sel.register(conn, selectors.EVENT_READ, conn.fileno())

    def _service(self, fd: int, mask: int) -> None:
        s = self._subs.get(fd)
        if s is None:
            return
        if mask & selectors.EVENT_READ and not s.half_closed:
            try:
                data = s.sock.recv(MAX_REQUEST + 1)
            except (BlockingIOError, InterruptedError):
                data = None
            if data == b"":
                if (s.cols is None and not s.inbuf.strip()) or _hung_up(s.sock):
                    self._drop(fd)       # closed (not half-closed), or before it asked for anything
                    return
                s.half_closed = True     # shut its side down: it still reads what comes
                if s.cols is None:
                    self._subscribe(fd, s)
                    return
                self._watch(fd, s)
            elif data and s.cols is None:
                s.inbuf += data
                if b"\n" in s.inbuf or len(s.inbuf) > MAX_REQUEST:
                    self._subscribe(fd, s)
                    return
            # anything a subscriber sends after its request is ignored
        if mask & selectors.EVENT_WRITE:
            self._send(fd, s)

    def _watch(self, fd: int, s: _Sub) -> None:
        """Watch ``s`` for reading (unless it half-closed) and for writing while a frame waits."""
        events = (0 if s.half_closed else selectors.EVENT_READ) | \
            (selectors.EVENT_WRITE if s.out is not None else 0)
        if events == s.events:
            return
        if not events:
            self._sel.unregister(s.sock)
        elif not s.events:
            self._sel.register(s.sock, events, fd)
        else:
            self._sel.modify(s.sock, events, fd)
        s.events = events

    def _subscribe(self, fd: int, s: _Sub) -> None:
        line, _, _ = s.inbuf.partition(b"\n")
        reply, cols, bins = self._parse(line)
        if cols is None:
            try:
                s.sock.send(_line(reply))
                while s.sock.recv(1 << 16):  # what it sent beyond the line: read, so the close
                    pass                     # is an end of file to it, not a reset
            except OSError:
                pass
            self._drop(fd)
            return
        with self._lock:
            nxt = self._seq
        s.cols, s.bin_ticks, s.inbuf = np.array(cols, dtype=np.intp), bins, b""
        s.progress = time.monotonic()
        s.skip_before = nxt
        s.queue.append(memoryview(_line({**reply, "next_seq": nxt})))
        self._send(fd, s)

    def _parse(self, line: bytes) -> tuple[dict, list | None, int]:
        if len(line) > MAX_REQUEST:
            return {"error": f"request longer than {MAX_REQUEST} bytes"}, None, 0
        try:
            req = json.loads(line.decode() or "{}")
        except (UnicodeDecodeError, ValueError):
            return {"error": 'the request is one JSON line: {"bin_ticks": N, "channels": [...]}'}, None, 0
        if not isinstance(req, dict) or set(req) - {"bin_ticks", "channels"}:
            return {"error": "the request's keys are bin_ticks and channels"}, None, 0
        bins = req.get("bin_ticks", 1)
        if isinstance(bins, bool) or not isinstance(bins, int) or not 1 <= bins <= 100_000:
            return {"error": f"bin_ticks {bins!r}: give an integer 1..100000"}, None, 0
        chans = req.get("channels")
        if chans is None:
            names = self.columns
        else:
            if not isinstance(chans, list) or not all(isinstance(c, str) for c in chans):
                return {"error": "channels is a list of recorded channel names"}, None, 0
            unknown = [c for c in chans if c not in self._index]
            if unknown:
                return {"error": f"channels {', '.join(map(repr, unknown))} not recorded; the run records "
                                 f"{', '.join(self.columns)}"}, None, 0
            names = [*[c for c in LEADING if c in self._index], *[c for c in dict.fromkeys(chans) if c not in LEADING]]
        return ({"columns": names, "bin_ticks": bins, "kind": "rows" if bins == 1 else "minmax",
                 "period_s": self.period_s, "block_rows": self.block_rows},
                [self._index[c] for c in names], bins)

    def _take_blocks(self, final: bool = False) -> None:
        """The blocks published since, into each subscriber's queue as frames."""
        with self._lock:
            blocks = list(self._blocks)
            self._blocks.clear()
        for fd, s in list(self._subs.items()):
            if s.cols is None:
                continue
            for seq, rows in blocks:
                if seq < s.skip_before:
                    continue
                frame = self._frame(s, seq, rows)
                if frame is not None:
                    s.queue.append(frame)
            if final and s.rest is not None and len(s.rest):            # the last, partial bin
                s.queue.append(_minmax_frame(s.last_seq, s.rest))   # the block that brought its last rows
                s.rest = None
            while len(s.queue) > self.queue_blocks:                     # fell behind: the oldest go
                s.queue.popleft()
            if s.queue and s.out is None:
                self._send(fd, s)

    def _frame(self, s: _Sub, seq: int, rows: np.ndarray) -> memoryview | None:
        s.last_seq = seq
        data = rows[:, s.cols]
        if s.bin_ticks == 1:
            return _pack(ROWS, seq, np.ascontiguousarray(data))
        if s.rest is not None and len(s.rest):
            data = np.concatenate([s.rest, data])
        n = len(data) // s.bin_ticks * s.bin_ticks
        s.rest = data[n:]
        return _minmax_frame(seq, data[:n], s.bin_ticks) if n else None

    def _send(self, fd: int, s: _Sub) -> None:
        while True:
            if s.out is None:
                if not s.queue:
                    s.progress = time.monotonic()
                    self._watch(fd, s)
                    return
                s.out = s.queue.popleft()
            try:
                n = s.sock.send(s.out)
            except (BlockingIOError, InterruptedError):
                self._watch(fd, s)
                return
            except OSError:
                self._drop(fd)
                return
            if n:
                s.progress = time.monotonic()
            s.out = s.out[n:] if n < len(s.out) else None

    def _drop(self, fd: int) -> None:
        s = self._subs.pop(fd, None)
        if s is None:
            return
        if s.events:
            try:
                self._sel.unregister(s.sock)
            except (KeyError, ValueError, OSError):
                pass
        s.sock.close()


def _hung_up(sock: socket.socket) -> bool:
    """The peer closed the connection (POLLHUP: both directions down), not only its side of it."""
    p = select.poll()
    p.register(sock, select.POLLOUT)
    return any(ev & (select.POLLHUP | select.POLLERR) for _, ev in p.poll(0))


def _line(obj: dict) -> bytes:
    return (json.dumps(obj, allow_nan=False, separators=(",", ":")) + "\n").encode()


def _pack(kind: int, seq: int, data: np.ndarray) -> memoryview:
    body = np.ascontiguousarray(data, dtype="<f8")
    return memoryview(FRAME.pack(MAGIC, kind, seq, body.shape[0], body.shape[-1]) + body.tobytes())


def _minmax_frame(seq: int, data: np.ndarray, bin_ticks: int | None = None) -> memoryview:
    """Per bin (``bin_ticks`` rows; all of ``data`` as one bin by default) its min and max row."""
    n = len(data) if bin_ticks is None else bin_ticks
    b = data.reshape(-1, n, data.shape[1])
    mm = np.stack([b.min(axis=1), b.max(axis=1)], axis=1)        # bins x 2 x columns
    return _pack(MINMAX, seq, mm.reshape(-1, data.shape[1]))


# --------------------------------------------------------------------------- the subscriber's side
@dataclass
class Frame:
    """One frame: ``kind`` "rows" (``data`` rows x columns) or "minmax" (bins x 2 x columns:
    each bin's min row, then its max row); ``seq`` its block's sequence number."""

    seq: int
    kind: str
    data: np.ndarray


class Subscription:
    """A subscriber to a tap: ``with Subscription(path, bin_ticks=10) as sub:`` then
    ``sub.header`` and ``for frame in sub``. Ends when the run does."""

    def __init__(self, path: str | os.PathLike, *, bin_ticks: int = 1, channels: Sequence[str] | None = None,
                 timeout_s: float = 5.0) -> None:
        self.path = Path(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout_s)
        try:
            deadline = time.monotonic() + timeout_s
            while True:
                try:
                    self.sock.connect(os.fspath(self.path))
                    break
                except BlockingIOError:          # the tap's backlog is full for a moment
                    if time.monotonic() >= deadline:
                        raise
                    time.sleep(0.01)
            req = {"bin_ticks": bin_ticks} | ({} if channels is None else {"channels": list(channels)})
            try:
                self.sock.sendall(_line(req))
            except (BrokenPipeError, ConnectionResetError):
                pass                             # refused at once (all taken): its line is there to read
            self._buf = bytearray()
            head = self._readline()
        except (OSError, ValueError) as exc:
            self.sock.close()
            raise TapError(f"{self.path}: no tap answers there ({exc.strerror if isinstance(exc, OSError) else exc})"
                           ) from None
        try:
            self.header = json.loads(head)
        except ValueError:
            self.sock.close()
            raise TapError(f"{self.path}: the answer is not an rtctl tap's") from None
        if "error" in self.header:
            self.sock.close()
            raise TapError(f"{self.path}: {self.header['error']}")
        self.columns = self.header["columns"]
        self.sock.settimeout(None)

    def _readline(self) -> bytes:
        while b"\n" not in self._buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ValueError("the connection closed")
            self._buf += chunk
            if len(self._buf) > 1 << 20:
                raise ValueError("no answer line")
        line, _, rest = bytes(self._buf).partition(b"\n")
        self._buf = bytearray(rest)
        return line

    def _read(self, n: int) -> bytes | None:
        while len(self._buf) < n:
            chunk = self.sock.recv(max(65536, n - len(self._buf)))
            if not chunk:
                return None
            self._buf += chunk
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def __iter__(self) -> Iterator[Frame]:
        while True:
            head = self._read(FRAME.size)
            if head is None:
                return
            magic, kind, seq, rows, cols = FRAME.unpack(head)
            if magic != MAGIC:
                raise TapError(f"{self.path}: a frame without its RTAP mark: not an rtctl tap")
            body = self._read(8 * rows * cols)
            if body is None:
                return
            data = np.frombuffer(body, dtype="<f8").reshape(rows, cols)
            yield Frame(seq, "rows" if kind == ROWS else "minmax",
                        data if kind == ROWS else data.reshape(-1, 2, cols))

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> "Subscription":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
