"""Crash-safe recording of every tick, in TDMS (npTDMS) that LabVIEW, DIAdem and pandas open.

The loop thread only copies floats into a block of shared memory (:meth:`Recorder.record`,
real-time safe). A full block (0.1 s of ticks) is handed to a writer PROCESS, which appends
it to the file as one self-contained TDMS segment and flushes it. The writer is another
process, not a thread, because writing a segment holds a Python interpreter lock for
~0.2 ms: in this process that lock would stand between the loop thread and its deadlines
(benchmarks/bench_loop.py saw late ticks at every block hand-over with a writer thread).

What survives what:
- a clean stop (:meth:`Recorder.close`): everything, the partial block included;
- ``kill -9`` of rtctl: the writer sees its pipe close, and writes every block handed over
  and the rows of the block being filled, which are in the shared memory it still maps;
- ``kill -9`` of both: every block written before, at most the last 0.1 s lost. Each
  segment is self-contained, so the file opens either way.

A write error (disk full, ...) is raised as a flag in the shared memory, which the loop
reads every tick (:attr:`Recorder.error`) and vents on. Rows recorded after it, or while
the writer is so far behind that no block is free, are counted in ``dropped``.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import signal
import struct
import time
from multiprocessing import shared_memory
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from nptdms import ChannelObject, GroupObject, RootObject, TdmsFile, TdmsWriter
from nptdms.log import log_manager as _nptdms_log

from hal.interface import SENSOR_ROLES
from rtctl.runtime.timing import name_thread

__all__ = ["Recorder", "columns_for", "strut_columns", "STRUT_COLUMNS", "read_run_data", "GROUP", "STATE_CODES", "controlled", "ending"]

GROUP = "ticks"
# npTDMS warns (on stderr, its own handler) about a cut-short last segment; read_run_data
# handles that.
_nptdms_log.set_level(logging.ERROR)
#: Safety state as recorded (the ``state`` channel). ``degraded`` came later: its code is 5, so
#: that older files read the same; use :func:`controlled` and :func:`ending`, not comparisons.
STATE_CODES = {"starting": 0, "running": 1, "venting": 2, "vented": 3, "fault": 4, "degraded": 5}


def controlled(state):
    """True where the controller had the rig (starting, running, degraded): an array of codes."""
    return (state <= STATE_CODES["running"]) | (state == STATE_CODES["degraded"])


def ending(state):
    """True where the run was venting or had ended (venting, vented, fault): an array of codes."""
    return (state >= STATE_CODES["venting"]) & (state != STATE_CODES["degraded"])
_INT_COLUMNS = ("tick", "state")

# Shared memory: a header of int64 slots, the error text, then the blocks of float64 rows.
# The header ends in the ring by which the writer gives blocks back: it writes the block's
# index at ring[returned % pool], then counts it in _RETURNED; the loop reads the count and
# the ring without a system call (a pipe's poll and read cost the hand-over tick ~60 us here).
_ERROR, _WRITTEN, _FILLING, _FILLED, _RETURNED = 0, 1, 2, 3, 4      # header slots
_RING0, _RING_MAX = 5, 256                           # the ring: slots 5 .. 5 + pool - 1
_HEADER = _RING0 + _RING_MAX
_TEXT = 512                                          # bytes of error text


#: Columns recorded after the chambers' when the rig has them: the strut's other sensors
#: (``hal.interface.SENSOR_ROLES``' Sample attributes) and the outer loop's force.
STRUT_COLUMNS = ("payload_velocity_m_s", "payload_accel_m_s2", "base_accel_m_s2", "stroke_m",
                 "force_demand_n", "force_n")


def strut_columns(io, outer=None) -> list[str]:
    """The STRUT_COLUMNS a run records: each wired sensor's (``hal.interface.IoConfig``), and
    the force with an outer loop."""
    wired = {SENSOR_ROLES[role][0] for role, _ in io.sensors()}
    return [c for c in STRUT_COLUMNS if c in wired or (outer is not None and c.startswith("force"))]


def columns_for(chambers: Sequence[str], extra: Sequence[str] = ()) -> list[str]:
    """The recorded channels, in order: per tick, per chamber, then ``extra`` (of STRUT_COLUMNS)."""
    cols = ["t_s", "tick", "state", "velocity_m_s", "latency_us"]
    for c in chambers:
        cols += [f"{c}.setpoint_pa", f"{c}.pressure_pa", f"{c}.command_v", f"{c}.feedforward_v"]
    return cols + [c for c in STRUT_COLUMNS if c in extra]


class Recorder:
    """Rows of floats into shared-memory blocks; a writer process turns blocks into segments.

    Parameters
    ----------
    path : the .tdms file to create
    chambers : chamber names (column groups)
    extra : the columns of STRUT_COLUMNS to record after the chambers'
    block_rows : rows per segment (0.1 s at the loop rate)
    properties : written once as the file's root properties (run metadata)
    pool : blocks in the shared memory (3.2 s at 1 kHz)
    wait_when_full : when the writer is ``pool`` blocks behind, wait for it (a run on
        simulated time, which outpaces any disk) instead of dropping rows (real time,
        where the loop must not wait; the dropped rows are counted and reported)
    """

    def __init__(self, path: str | Path, chambers: Sequence[str], *, block_rows: int,
                 properties: dict | None = None, pool: int = 32, wait_when_full: bool = False,
                 extra: Sequence[str] = ()) -> None:
        self.path = Path(path)
        self.columns = columns_for(chambers, extra)
        self.width = len(self.columns)
        self.block_rows = int(block_rows)
        self.pool = int(pool)
        if not 1 <= self.pool <= _RING_MAX:
            raise ValueError(f"pool must be 1..{_RING_MAX} blocks, got {pool!r}")
        self.wait_when_full = wait_when_full
        open(self.path, "wb").close()            # fail here, in one line, if it cannot be created
        size = 8 * _HEADER + _TEXT + 8 * self.pool * self.block_rows * self.width
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        self._head = self._shm.buf[: 8 * _HEADER].cast("q")
        self._rows = self._shm.buf[8 * _HEADER + _TEXT:].cast("d")
        for i in range(_HEADER):
            self._head[i] = 0
        self._head[_FILLING] = -1
        ctx = mp.get_context("spawn")            # a clean interpreter: no inherited threads or locks
        self._to_writer, writer_end = ctx.Pipe(duplex=False)[::-1]
        self._proc = ctx.Process(target=_writer_main, name="rtctl-recorder", daemon=False, args=(
            self._shm.name, str(self.path), self.columns, self.block_rows, self.pool,
            {k: str(v) for k, v in (properties or {}).items()}, writer_end))
        self._proc.start()
        writer_end.close()
        self._free = list(range(self.pool - 1, -1, -1))
        self._seen = 0                 # blocks read back from the ring
        self._block = -1
        self._n = 0                    # rows in the current block
        self._base = 0
        self.rows = 0                  # rows handed to the writer
        self.dropped = 0
        self._closed = False
        self._final_error: str | None = None
        self._final_written = 0
        self._take()

    # ------------------------------------------------------------------ loop side
    @property
    def error(self) -> str | None:
        """None, or what went wrong writing the file (disk full, ...). Real-time safe."""
        if self._closed:
            return self._final_error
        if not self._head[_ERROR]:
            return None
        text = bytes(self._shm.buf[8 * _HEADER: 8 * _HEADER + _TEXT]).split(b"\0", 1)[0]
        return text.decode("utf-8", "replace") or "recording failed"

    @property
    def written(self) -> int:
        """Rows the writer has written and flushed."""
        return self._final_written if self._closed else int(self._head[_WRITTEN])

    def record(self, values: Sequence[float]) -> None:
        """Append one row (``len(columns)`` floats). Real-time safe: copies into shared memory."""
        if self._block < 0 and not self._take():
            self.dropped += 1
            return
        rows, base = self._rows, self._base + self._n * self.width
        for j, v in enumerate(values):
            rows[base + j] = v
        self._n += 1
        self._head[_FILLED] = self._n
        if self._n == self.block_rows:
            self._hand_over()

    def _hand_over(self) -> None:
        self._to_writer.send_bytes(struct.pack("qq", self._block, self._n))
        self.rows += self._n
        self._block, self._n = -1, 0
        self._head[_FILLING] = -1
        self._head[_FILLED] = 0
        self._take()

    def _reclaim(self) -> None:
        """The blocks the writer gave back since the last call, from the ring. Real-time safe."""
        head, pool, seen = self._head, self.pool, self._seen
        returned = head[_RETURNED]
        while seen < returned:
            self._free.append(head[_RING0 + seen % pool])
            seen += 1
        self._seen = seen

    def _take(self) -> bool:
        """A free block for the next rows: blocks the writer gave back, without waiting
        (``wait_when_full``: up to 30 s for the writer, while it lives)."""
        self._reclaim()
        if not self._free and self.wait_when_full and not self._head[_ERROR]:
            deadline = time.monotonic() + 30.0
            while (self._head[_RETURNED] == self._seen and not self._head[_ERROR]
                   and time.monotonic() < deadline and self._proc.is_alive()):
                time.sleep(0.0002)
            self._reclaim()
        if not self._free:
            return False
        self._block = self._free.pop()
        self._base = self._block * self.block_rows * self.width
        self._head[_FILLING] = self._block
        return True

    def close(self) -> None:
        """Hand over the partial block, let the writer finish, release all. Not real-time safe."""
        if self._closed:
            return
        try:
            if self._block >= 0 and self._n:
                self._to_writer.send_bytes(struct.pack("qq", self._block, self._n))
                self.rows += self._n
                self._head[_FILLING], self._head[_FILLED] = -1, 0
            self._to_writer.send_bytes(struct.pack("qq", -1, 0))
        except (OSError, ValueError):
            pass
        self._proc.join(timeout=30)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        if self._proc.exitcode not in (0, None) and not self._head[_ERROR]:
            self._set_error(f"recording to {self.path} failed: the writer process ended with {self._proc.exitcode}")
        self._final_error, self._final_written = self.error, self.written
        self._closed = True
        self._to_writer.close()
        self._head.release()
        self._rows.release()
        self._shm.close()
        self._shm.unlink()

    def _set_error(self, text: str) -> None:
        _put_error(self._shm.buf, text)


def _put_error(buf, text: str) -> None:
    raw = text.encode("utf-8", "replace")[: _TEXT - 1] + b"\0"
    buf[8 * _HEADER: 8 * _HEADER + len(raw)] = raw
    buf[:8 * _HEADER].cast("q")[_ERROR] = 1


def _writer_main(shm_name: str, path: str, columns: list[str], block_rows: int, pool: int, props: dict,
                 inbox) -> None:
    """The writer process: blocks in, TDMS segments out, until told to stop or orphaned."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C and SIGTERM are for rtctl, which then
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # closes us; a dead rtctl shows as end of pipe
    name_thread("rtctl-writer")
    shm = shared_memory.SharedMemory(name=shm_name)
    try:
        _write_blocks(shm, path, columns, block_rows, pool, inbox, props)
    finally:
        shm.close()


def _write_blocks(shm, path, columns, block_rows, pool, inbox, props) -> None:
    width = len(columns)
    head = np.ndarray((_HEADER,), dtype=np.int64, buffer=shm.buf)
    rows = np.ndarray((len(shm.buf) - 8 * _HEADER - _TEXT) // 8, dtype=np.float64, buffer=shm.buf,
                      offset=8 * _HEADER + _TEXT)
    try:
        fh = open(path, "wb")
    except OSError as exc:
        _put_error(shm.buf, f"recording to {path} failed: {exc.__class__.__name__}: {exc}")
        return
    try:
        _serve(fh, shm, path, columns, block_rows, pool, inbox, props, head, rows, width)
    finally:
        try:
            fh.close()
        except OSError:  # the buffer a full disk refused: already reported by the flag
            pass


def _serve(fh, shm, path, columns, block_rows, pool, inbox, props, head, rows, width) -> None:
    """Write each block handed over as a segment; give the block back; stop on -1 or EOF."""
    first = True
    failed = False
    writer = TdmsWriter(fh)

    def write(block: int, n: int) -> None:
        nonlocal first, failed
        if failed or n <= 0:
            return
        data = rows[block * block_rows * width: (block * block_rows + n) * width].reshape(n, width)
        objs = [RootObject(props), GroupObject(GROUP)] if first else []
        for j, name in enumerate(columns):
            col = data[:, j]
            objs.append(ChannelObject(GROUP, name, col.astype(np.int64) if name in _INT_COLUMNS else col.copy()))
        try:
            writer.write_segment(objs)
            fh.flush()
        except Exception as exc:  # disk full, I/O error: the flag stops the loop, which vents
            failed = True
            _put_error(shm.buf, f"recording to {path} failed: {exc.__class__.__name__}: {exc}")
            return
        first = False
        head[_WRITTEN] += n

    while True:
        try:
            block, n = struct.unpack("qq", inbox.recv_bytes())
        except (EOFError, OSError):        # rtctl is gone (kill -9): save the block it was filling
            filling, filled = int(head[_FILLING]), int(head[_FILLED])
            if filling >= 0:
                write(filling, filled)
            break
        if block < 0:
            break
        write(block, n)
        r = int(head[_RETURNED])                 # give the block back: the ring entry first,
        head[_RING0 + r % pool] = block          # then the count that publishes it
        head[_RETURNED] = r + 1
    if first and not failed:                # no rows at all: still a valid, empty file
        try:
            writer.write_segment([RootObject(props), GroupObject(GROUP)])
        except Exception as exc:
            _put_error(shm.buf, f"recording to {path} failed: {exc.__class__.__name__}: {exc}")


def read_run_data(path: str | Path, keep: Callable[[str], bool] | None = None) -> dict[str, np.ndarray]:
    """The recorded channels of a run's TDMS file as arrays (the file opened by npTDMS):
    every one, or those whose name ``keep`` accepts, reading only their data (the memory of
    a long run's read-back is that of the channels used; the file's metadata is parsed once
    either way).

    A file cut short (a kill -9, a full disk) can end in a partial segment whose channels
    hold different lengths: only the complete rows (every channel's, read or not) are returned.
    """
    if keep is None:
        f = TdmsFile.read(str(path))
        if GROUP not in [g.name for g in f.groups()]:
            return {}
        data = {ch.name: ch[:] for ch in f[GROUP].channels()}
    else:
        with TdmsFile.open(str(path)) as f:       # metadata only; each channel read on request
            if GROUP not in [g.name for g in f.groups()]:
                return {}
            chans = f[GROUP].channels()
            n = min((len(ch) for ch in chans), default=0)                 # the rows every channel has
            return {ch.name: ch[:n] for ch in chans if keep(ch.name)}
    n = min((len(v) for v in data.values()), default=0)
    return {k: v[:n] for k, v in data.items()}
