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
  and the rows of the block being filled, which are in the shared memory it still maps,
  each once (a kill just after a hand-over leaves that block as the one being filled: the
  rows handed over before it, in the header, tell the writer it has them already);
- ``kill -9`` of both: every block written before, at most the last 0.1 s lost (1 s of a
  decimated record). Each segment is self-contained, so the file opens either way.

A run that lasts for days (``recording:`` in the rig config, docs/recording.md):
- rotation: with a :class:`Rotation` the rows go to ``data-0001.tdms``, ``data-0002.tdms``, ...
  (:func:`part_name`), the next file begun between two blocks once this one holds its hours
  of rows or its bytes. Each file starts with the root properties and is a TDMS file of its
  own; :func:`data_files` lists a run's files in order and :func:`read_run_data` reads them
  as one. Without one, one ``data.tdms``, as before;
- decimation: with ``min_free_bytes``, once the run folder's disk has less free space, the
  writer keeps a decimated record instead of every row: per block (0.1 s), the number of
  rows and each column's min, max and mean, in the group ``decimated`` (:data:`DECIMATED`,
  channels ``rows`` and ``<column>.min|max|mean``), ten blocks to a segment. It latches;
  only a write error (a disk that is really full) stops the recording, as before;
- an ``observer`` (``rtctl.analysis.live``) sees every block in the writer process as it
  passes, full-rate whatever is written, and its result comes back at the close: the
  summary's metrics, the plot's envelope and the transmissibility, without reading the run
  back.

A write error (disk full, ...) is raised as a flag in the shared memory, which the loop
reads every tick (:attr:`Recorder.error`) and vents on. Rows recorded after it, or while
the writer is so far behind that no block is free, are counted in ``dropped``.

Notes (:meth:`Recorder.note`: the changes of settings, the capture requests) come from the
daemon's other threads (the status server's, the tuner's) and go to the writer through a
ring of bytes in the same shared memory (:data:`NOTES_BYTES`, 1 MiB), as the blocks do: the
producer copies a record in under a lock of the producers' own, which the loop thread never
takes; the loop only reads the ring's write count (one int64) into each block's message, so
that the writer files the notes made before a block ahead of it. The pipe carries only those
messages, at most one per block of the pool (24 bytes each, far below its 64 KiB), so the
loop never waits on it. A note that does not fit in the ring (a writer stalled behind a
flood) is dropped and counted (``notes_dropped`` in :meth:`Recorder.state`, summary.json
and a ``recording_notes_dropped`` event), never waited for.
"""

from __future__ import annotations

import io
import json
import math
import multiprocessing as mp
import os
import shutil
import signal
import struct
import threading
import time
from dataclasses import dataclass
from multiprocessing import shared_memory
from pathlib import Path
from typing import Sequence

import numpy as np
from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

from hal.excitation import AXES          # the six axes of a platform's estimates, in order
from hal.platform import accelerometer_row   # [d, r x d]: the small-motion row of one accelerometer
from hal.interface import SENSOR_ROLES
from rtctl.runtime.runfolder import (CHANGES, DATA_FILE, DECIMATED, GROUP, data_files, iter_run_data, part_name,
                                    read_run_changes, read_run_data, read_run_decimated)
from rtctl.runtime.timing import name_thread

__all__ = ["Recorder", "Rotation", "columns_for", "strut_columns", "STRUT_COLUMNS", "PlatformColumns", "platform_columns", "read_run_data",
           "iter_run_data", "read_run_decimated", "read_run_changes", "CHANGES", "data_files", "part_name", "DATA_FILE", "GROUP", "DECIMATED",
           "STATE_CODES", "controlled", "ending", "segment_bytes", "record_rates", "disk_budget", "budget_line"]

DECIMATED_SEGMENT_BINS = 10              # bins (blocks) per segment of the decimated record: 1 s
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
_ERROR, _WRITTEN, _FILLING, _FILLED, _RETURNED = 0, 1, 2, 3, 4      # header slots the loop uses
# ... and those only the writer writes, read by the daemon's other threads (status, events):
# every block written and the file closed; the current file's number (0: one data.tdms);
# 1 + the first tick of the decimated record (0: every row kept); decimated bins and the rows
# they hold; the free space last measured, MB (-1: not measured); the rows on the disk itself
# as of the writer's last fdatasync (every row of the full record, the decimated bins' rows)
_DONE, _PART, _DECIMATED, _BINS, _BIN_ROWS, _FREE_MB, _SYNCED = 5, 6, 7, 8, 9, 10, 11
_RING0, _RING_MAX = 12, 256                          # the ring: slots 12 .. 12 + pool - 1
# The notes' ring (Recorder.note): bytes written (the producers', under their lock), bytes
# read (the writer's), notes dropped for want of room (the producers')
_NOTE_W, _NOTE_R, _NOTE_DROPPED = _RING0 + _RING_MAX, _RING0 + _RING_MAX + 1, _RING0 + _RING_MAX + 2
# The rows handed over before the block being filled (the loop's, set as it takes the block):
# after a kill -9, whether the writer already has that block (a kill just after its hand-over)
_FILLING_FROM = _RING0 + _RING_MAX + 3
_HEADER = _RING0 + _RING_MAX + 4
_TEXT = 512                                          # bytes of error text
#: Bytes of the notes' ring, between the error text and the blocks: 16 times the pipe's 64 KiB,
#: ~130 of the largest refused-set records (8 KB) or ~1000 ordinary ones waiting for a writer
#: that is behind; each note is its length (4 bytes) and its JSON.
NOTES_BYTES = 1 << 20
_NOTE_LEN = struct.Struct("<I")
_BLOCK_MSG = struct.Struct("qqq")                    # block, rows, the notes' write count at hand-over
SYNC_EVERY_S = 5.0          # the writer's fdatasync period (recording.sync_every_s), wall clock


@dataclass(frozen=True)
class Rotation:
    """When the writer begins the next file: after ``every_rows`` rows (the hours of the
    config at the loop rate), or once the file has ``every_bytes``; None: no such limit."""

    every_rows: int | None = None
    every_bytes: int | None = None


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
    """The recorded channels, in order: per tick, per chamber, then ``extra`` (of STRUT_COLUMNS,
    then a platform's, :class:`PlatformColumns`)."""
    cols = ["t_s", "tick", "state", "velocity_m_s", "latency_us"]
    for c in chambers:
        cols += [f"{c}.setpoint_pa", f"{c}.pressure_pa", f"{c}.command_v", f"{c}.feedforward_v"]
    return cols + [c for c in STRUT_COLUMNS if c in extra] + [c for c in extra if c not in STRUT_COLUMNS]


class PlatformColumns:
    """A platform's recorded columns after the chambers' and how a tick fills them: per strut
    ``<strut>.stroke`` (m, its LVDT), ``<strut>.geophone`` (m/s) and, with an outer loop,
    ``<strut>.force`` (N, its ``strut_force_n``); then the base's and the payload's six-axis
    accelerations at the platform's point ``point_m`` (base frame; m/s^2 and rad/s^2, gravity
    not in them: the accelerometers read none), ``base.x_accel`` .. ``base.rz_accel``,
    ``payload.x_accel`` .. ``payload.rz_accel``, as a rig's software estimates them from its
    accelerometers: least squares on the rigid body's small motion, each reading
    ``d . (a_P + alpha x r) = [d, r x d] . [a_P, alpha]`` (r the accelerometer's point less
    P, d its axis), the estimate ``A^+ readings`` through the pseudo-inverse ``A^+`` of each
    body's rows, computed here once. A failed accelerometer (NaN) makes its body's estimate NaN.

    ``io`` is the run's :class:`hal.interface.IoConfig` (its ``platform``). Not real-time but
    :meth:`fill`."""

    def __init__(self, io, point_m, *, force: bool = False) -> None:
        pio = io.platform
        self.struts = list(pio.struts)
        self.force = bool(force)
        self.names = [f"{s}.{k}" for s in self.struts for k in ("stroke", "geophone") + (("force",) if force else ())]
        self.bodies = []                 # (body, accelerometer indices, the 6 x k estimator as rows)
        P = np.asarray(point_m, dtype=float)
        for body in ("base", "payload"):
            idx = [j for j, a in enumerate(pio.accelerometers) if a.body == body]
            if not idx:
                continue
            rows = [accelerometer_row(pio.accelerometers[j].point_m, pio.accelerometers[j].direction, P)
                    for j in idx]
            E = np.linalg.pinv(np.array(rows))
            self.bodies.append((body, tuple(idx), tuple(tuple(float(x) for x in row) for row in E)))
            self.names += [f"{body}.{ax}_accel" for ax in AXES]

    def fill(self, row: list, j: int, sample, outer) -> None:
        """Write this tick's platform columns into ``row`` from index ``j``: the sample's
        (:class:`hal.interface.PlatformSample`) strokes and geophones, the outer loop's forces
        (NaN without one), the estimates. Real-time safe (the row filled in place, no list or array made)."""
        stroke, geo = sample.strut_stroke_m, sample.strut_velocity_m_s
        force = getattr(outer, "strut_force_n", None) if self.force else None
        for i in range(len(self.struts)):
            row[j], row[j + 1] = stroke[i], geo[i]
            j += 2
            if self.force:
                row[j] = force[i] if force is not None else math.nan
                j += 1
        acc = sample.accel_m_s2
        for _, idx, E in self.bodies:
            for e in E:
                x = 0.0
                for w, k in zip(e, idx):
                    x += w * acc[k]
                row[j] = x
                j += 1


def platform_columns(io, point_m, outer=None) -> PlatformColumns | None:
    """The platform's columns of a run on ``io`` (None: not a platform, or its sensors not wired)."""
    if getattr(io, "platform", None) is None:
        return None
    return PlatformColumns(io, point_m, force=outer is not None)


class Recorder:
    """Rows of floats into shared-memory blocks; a writer process turns blocks into segments.

    Parameters
    ----------
    path : the .tdms file to create; with ``rotation``, the run's ``data.tdms`` beside which
        the numbered files (:func:`part_name`) are written instead
    chambers : chamber names (column groups)
    extra : the columns of STRUT_COLUMNS to record after the chambers'
    block_rows : rows per segment (0.1 s at the loop rate)
    properties : written as each file's root properties (run metadata), with its ``part``
    pool : blocks in the shared memory (3.2 s at 1 kHz)
    wait_when_full : when the writer is ``pool`` blocks behind, wait for it (a run on
        simulated time, which outpaces any disk) instead of dropping rows (real time,
        where the loop must not wait; the dropped rows are counted and reported)
    rotation : when to begin the next file (:class:`Rotation`); None: one file
    min_free_bytes : below this free space on the folder's disk, keep the decimated record
    observer : an object with ``feed(rows)`` (a 2-D float64 array, one row per tick, the
        ``columns``; its own copy) and ``finish()`` (a picklable result), run in the writer
        process on every block (``rtctl.analysis.live.LiveRun``); its result is
        :attr:`analysis` after :meth:`close`
    tap : ``(socket, path, period_s)``: a listening Unix socket (``bind_unix``) on which the
        writer process serves every block to subscribers (:mod:`rtctl.runtime.tap`); this
        process's copy is closed once the writer has it. None: no tap
    captures_max_bytes : the triggered captures' budget (:mod:`rtctl.runtime.capture`); None: none
    captures_max_files : the captures' files at most (their inodes); None: no bound
    """

    def __init__(self, path: str | Path, chambers: Sequence[str], *, block_rows: int,
                 properties: dict | None = None, pool: int = 32, wait_when_full: bool = False,
                 extra: Sequence[str] = (), rotation: Rotation | None = None, min_free_bytes: float | None = None,
                 observer=None, tap: tuple | None = None, sync_every_s: float | None = SYNC_EVERY_S,
                 captures_max_bytes: float | None = None, captures_max_files: int | None = None) -> None:
        self.path = Path(path)
        self.rotation, self.min_free_bytes = rotation, min_free_bytes
        self.columns = columns_for(chambers, extra)
        self.width = len(self.columns)
        self.block_rows = int(block_rows)
        self.pool = int(pool)
        if not 1 <= self.pool <= _RING_MAX:
            raise ValueError(f"pool must be 1..{_RING_MAX} blocks, got {pool!r}")
        self.wait_when_full = wait_when_full
        first = self.path if rotation is None else self.path.with_name(part_name(1))
        open(first, "wb").close()                # fail here, in one line, if it cannot be created
        size = 8 * _HEADER + _TEXT + NOTES_BYTES + 8 * self.pool * self.block_rows * self.width
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        self._head = self._shm.buf[: 8 * _HEADER].cast("q")
        self._ring = self._shm.buf[8 * _HEADER + _TEXT: 8 * _HEADER + _TEXT + NOTES_BYTES]
        self._rows = self._shm.buf[8 * _HEADER + _TEXT + NOTES_BYTES:].cast("d")
        for i in range(_HEADER):
            self._head[i] = 0
        self._head[_FILLING] = -1
        self._head[_FREE_MB] = -1
        self._head[_PART] = 0 if rotation is None else 1
        ctx = mp.get_context("spawn")            # a clean interpreter: no inherited threads or locks
        self._to_writer, writer_end = ctx.Pipe(duplex=False)[::-1]
        self._results, results_end = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_writer_main, name="rtctl-recorder", daemon=False, args=(
            self._shm.name, _Plan(self.path, self.columns, self.block_rows, self.pool,
                                  {k: str(v) for k, v in (properties or {}).items()}, rotation, min_free_bytes,
                                  sync_every_s, captures_max_bytes, captures_max_files),
            writer_end, results_end, observer, tap))
        self._proc.start()
        writer_end.close()
        results_end.close()
        if tap is not None:
            tap[0].close()                       # the writer holds its own copy of the socket
        self._free = list(range(self.pool - 1, -1, -1))
        self._notes_lock = threading.Lock()      # the producers' (note()); never the loop thread's
        self._seen = 0                 # blocks read back from the ring
        self._block = -1
        self._n = 0                    # rows in the current block
        self._base = 0
        self.rows = 0                  # rows handed to the writer
        self.dropped = 0
        self._closed = False
        self._final_error: str | None = None
        self._final: dict | None = None
        #: after :meth:`close`: the observer's result, or None with ``analysis_error`` saying why
        self.analysis = None
        self.analysis_error: str | None = None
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
        """Rows the writer has written and flushed (every row kept; not the decimated ones)."""
        return self._final["written"] if self._closed else int(self._head[_WRITTEN])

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

    def note(self, record: dict, *, wait: bool = True) -> bool | None:
        """A record of a change of settings (``rtctl.tuning``), to be written into the
        data file itself (group ``changes``, :func:`read_run_changes`), or a capture request
        for the writer's triggers: copied into the notes' ring, never waiting for the writer.
        False (and counted in ``notes_dropped``) when the ring has no room for it. The
        producers share a lock; the loop thread (a safety transition, once) passes
        ``wait=False`` and never waits on it: None, nothing written or counted, while another
        thread holds it (the loop tries again later)."""
        raw = json.dumps(record, default=str).encode()
        item = _NOTE_LEN.pack(len(raw)) + raw
        if not self._notes_lock.acquire(blocking=wait):
            return None
        try:
            if self._closed:
                return False
            head, w = self._head, self._head[_NOTE_W]
            if len(item) > NOTES_BYTES - (w - head[_NOTE_R]):
                head[_NOTE_DROPPED] += 1
                return False
            _ring_put(self._ring, w, item)
            head[_NOTE_W] = w + len(item)          # after the bytes: the count publishes them
            return True
        finally:
            self._notes_lock.release()

    def _hand_over(self) -> None:
        # The notes made so far go before this block (the writer files them first): only
        # their count is read here, no lock, no copy.
        self._to_writer.send_bytes(_BLOCK_MSG.pack(self._block, self._n, self._head[_NOTE_W]))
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
        self._head[_FILLING_FROM] = self.rows
        self._head[_FILLING] = self._block
        return True

    # ------------------------------------------------------------------ the daemon's other threads
    def state(self) -> dict:
        """What the recording is doing: its files, full or decimated, the free space last
        measured. For the status socket, events and summary.json; not real-time (reads the
        header the writer keeps)."""
        if self._closed:
            return dict(self._final["state"])
        h = self._head
        part, dec = int(h[_PART]), int(h[_DECIMATED])
        files = [self.path.name] if part == 0 else [part_name(n) for n in range(1, part + 1)]
        return {"files": files, "mode": "decimated" if dec else "full",
                "decimated_since_tick": dec - 1 if dec else None, "rows_written": int(h[_WRITTEN]),
                "decimated_bins": int(h[_BINS]), "decimated_rows": int(h[_BIN_ROWS]),
                "rows_synced": int(h[_SYNCED]), "notes_dropped": int(h[_NOTE_DROPPED]),
                "free_gb": None if h[_FREE_MB] < 0 else round(h[_FREE_MB] / 1e3, 3),
                "min_free_gb": None if self.min_free_bytes is None else self.min_free_bytes / 1e9}

    def close(self, analysis_timeout_s: float = 30.0) -> None:
        """:meth:`close_data`, then :meth:`collect_analysis`. Not real-time safe."""
        self.close_data()
        self.collect_analysis(analysis_timeout_s)

    def close_data(self, timeout_s: float = 30.0) -> None:
        """Hand over the partial block, wait until the writer has written every block and
        closed its file (at most ``timeout_s``), release the shared memory. The observer's
        result is still to come (:meth:`collect_analysis`). Not real-time safe."""
        if self._closed:
            return
        try:
            if self._block >= 0 and self._n:
                self._to_writer.send_bytes(_BLOCK_MSG.pack(self._block, self._n, self._head[_NOTE_W]))
                self.rows += self._n
                self._head[_FILLING], self._head[_FILLED] = -1, 0
            self._to_writer.send_bytes(_BLOCK_MSG.pack(-1, 0, self._head[_NOTE_W]))
        except (OSError, ValueError):
            pass
        deadline = time.monotonic() + timeout_s
        while not self._head[_DONE] and self._proc.is_alive() and time.monotonic() < deadline:
            self._proc.join(0.005)
        if not self._head[_DONE] and self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        if self._proc.exitcode not in (0, None) and not self._head[_DONE] and not self._head[_ERROR]:
            self._set_error(f"recording to {self.path} failed: the writer process ended with {self._proc.exitcode}")
        self._final_error = self.error
        self._final = {"written": int(self._head[_WRITTEN]), "state": self.state()}
        with self._notes_lock:
            self._closed = True
        self._to_writer.close()
        self._ring.release()
        self._head.release()
        self._rows.release()
        self._shm.close()
        self._shm.unlink()

    def collect_analysis(self, timeout_s: float = 30.0) -> None:
        """The observer's result from the writer (:attr:`analysis`), waited for at most
        ``timeout_s``; the writer is ended either way. ``analysis_error`` says what went
        wrong (no observer, it failed, or it ran out of time). Not real-time safe."""
        if self._results is None:
            return
        try:
            if self._results.poll(timeout_s):
                kind, value = self._results.recv()
                if kind == "ok":
                    self.analysis = value
                else:
                    self.analysis_error = value
            else:
                self.analysis_error = f"the recorder's analysis did not finish within {timeout_s:g} s"
        except (EOFError, OSError):
            self.analysis_error = f"the recorder's process ended without its analysis (exit status " \
                                  f"{self._proc.exitcode})"
        finally:
            self._results.close()
            self._results = None
            self._proc.join(2.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join()

    def _set_error(self, text: str) -> None:
        _put_error(self._shm.buf, text)


def _put_error(buf, text: str) -> None:
    raw = text.encode("utf-8", "replace")[: _TEXT - 1] + b"\0"
    buf[8 * _HEADER: 8 * _HEADER + len(raw)] = raw
    buf[:8 * _HEADER].cast("q")[_ERROR] = 1


# --------------------------------------------------------------------------- the writer process
@dataclass(frozen=True)
class _Plan:
    """What the writer process is to write (picklable: handed to the spawned process)."""

    path: Path
    columns: list
    block_rows: int
    pool: int
    props: dict
    rotation: Rotation | None
    min_free_bytes: float | None
    sync_every_s: float | None
    captures_max_bytes: float | None = None
    captures_max_files: int | None = None


def _writer_main(shm_name: str, plan: _Plan, inbox, outbox, observer, tap=None) -> None:
    """The writer process: blocks in, TDMS segments out (and to the tap's subscribers),
    until told to stop or orphaned; then the observer's result out."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C and SIGTERM are for rtctl, which then
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # closes us; a dead rtctl shows as end of pipe
    name_thread("rtctl-writer")
    shm = shared_memory.SharedMemory(name=shm_name)
    head = np.ndarray((_HEADER,), dtype=np.int64, buffer=shm.buf)
    feed = _Feed(observer)
    files = server = None
    if tap is not None:
        from rtctl.runtime.tap import TapServer

        sock, path, period_s = tap
        server = TapServer(sock, path, plan.columns, period_s=period_s, block_rows=plan.block_rows)
        server.start()
    try:
        files = _Files(plan, shm, head)
        if files.ok:
            _serve(files, plan, shm, head, inbox, feed, server)
        files.close()
        head[_DONE] = 1
    finally:
        files = head = None                         # the views into the shared memory, before its close
        shm.close()
        if server is not None:
            server.close()                          # the subscribers get the last frames, then the end
    try:
        outbox.send(feed.finish())
    except (OSError, ValueError):
        pass                                        # rtctl is gone, or stopped waiting for it


class _Feed:
    """The observer as the writer runs it: a failure stops the analysis, never the recording."""

    def __init__(self, observer) -> None:
        self.observer, self.error = observer, None

    def __call__(self, data: np.ndarray) -> None:
        if self.observer is None:
            return
        try:
            self.observer.feed(data)
        except Exception as exc:  # the data is what matters; the summary says why it has no analysis
            self.observer, self.error = None, f"the recorder's analysis failed: {exc.__class__.__name__}: {exc}"

    def note(self, text: str) -> None:
        """A change record for an observer that splits by changes (``note(text)``)."""
        if self.observer is None or not hasattr(self.observer, "note"):
            return
        try:
            self.observer.note(text)
        except Exception as exc:  # as in __call__: the analysis stops, never the recording
            self.observer, self.error = None, f"the recorder's analysis failed: {exc.__class__.__name__}: {exc}"

    def finish(self) -> tuple[str, object]:
        if self.observer is None:
            return "error", self.error or "no analysis asked for"
        try:
            return "ok", self.observer.finish()
        except Exception as exc:
            return "error", f"the recorder's analysis failed: {exc.__class__.__name__}: {exc}"


def _serve(files: "_Files", plan: _Plan, shm, head, inbox, feed: _Feed, tap=None) -> None:
    """Write each block handed over; let the observer, the tap and the armed triggers
    (:mod:`rtctl.runtime.capture`) see it; give the block back; stop on -1 or EOF (rtctl
    gone: the block it was filling is saved too, unless it was handed over already)."""
    from rtctl.runtime.capture import Captures

    captures = Captures(plan.path.parent, plan.columns, plan.props, max_bytes=plan.captures_max_bytes,
                        min_free_bytes=plan.min_free_bytes, max_files=plan.captures_max_files)
    width, rows_per_block = len(plan.columns), plan.block_rows
    at = 8 * _HEADER + _TEXT + NOTES_BYTES
    rows = np.ndarray((len(shm.buf) - at) // 8, dtype=np.float64, buffer=shm.buf, offset=at)
    ring = shm.buf[8 * _HEADER + _TEXT: at]

    def notes(upto: int) -> None:
        """The notes in the ring up to byte count ``upto``, in order: a capture's to the
        triggers, a change's into the file and to the observer; then their room given back."""
        r = int(head[_NOTE_R])
        while r < upto:
            (n,) = _NOTE_LEN.unpack(_ring_get(ring, r, _NOTE_LEN.size))
            text = _ring_get(ring, r + _NOTE_LEN.size, n).decode("utf-8", "replace")
            r += _NOTE_LEN.size + n
            head[_NOTE_R] = r
            try:
                rec = json.loads(text)
            except ValueError:
                rec = None
            if isinstance(rec, dict) and rec.get("type") in ("capture", "capture_stop"):
                captures.request(rec)
                continue
            files.note(text)
            feed.note(text)

    def take(block: int, n: int) -> None:
        if n <= 0:
            return
        data = rows[block * rows_per_block * width: (block * rows_per_block + n) * width].reshape(n, width).copy()
        files.write(data)
        if captures.armed:
            captures.feed(data)
        if tap is not None:
            tap.publish(data)                       # read only, by the tap's thread
        feed(data)

    got = 0                                      # rows handed over, as the messages say
    try:
        while True:
            try:
                block, n, upto = _BLOCK_MSG.unpack(inbox.recv_bytes())
            except (EOFError, OSError):    # rtctl is gone (kill -9): save the block it was filling,
                notes(int(head[_NOTE_W]))  # unless killed after its hand-over (then it is ours)
                filling, filled = int(head[_FILLING]), int(head[_FILLED])
                if filling >= 0 and int(head[_FILLING_FROM]) == got:
                    take(filling, filled)
                break
            notes(upto)                          # changes of settings first: before their block
            if block < 0:
                notes(int(head[_NOTE_W]))        # the stop: any made since
                break
            take(block, n)
            got += n
            r = int(head[_RETURNED])             # give the block back: the ring entry first,
            head[_RING0 + r % plan.pool] = block  # then the count that publishes it
            head[_RETURNED] = r + 1
    finally:
        ring.release()


def _ring_put(ring, at: int, data: bytes) -> None:
    """``data`` into the byte ring from byte count ``at`` (wrapping at its end)."""
    i, size = at % len(ring), len(ring)
    first = min(len(data), size - i)
    ring[i:i + first] = data[:first]
    ring[:len(data) - first] = data[first:]


def _ring_get(ring, at: int, n: int) -> bytes:
    """``n`` bytes of the byte ring from byte count ``at`` (wrapping at its end)."""
    i, size = at % len(ring), len(ring)
    first = min(n, size - i)
    return bytes(ring[i:i + first]) + bytes(ring[:n - first])


def _segment(columns: Sequence[str], data: np.ndarray, declare: Sequence = ()) -> list:
    """The objects of one segment of full-rate rows (``declare``: the root and group objects
    a file's first segment carries)."""
    objs = list(declare)
    for j, name in enumerate(columns):
        col = data[:, j]
        objs.append(ChannelObject(GROUP, name, col.astype(np.int64) if name in _INT_COLUMNS else col.copy()))
    return objs


def _bins(data: np.ndarray) -> np.ndarray:
    """One decimated bin of a block: [rows, then per column min, max, mean] (NaN ignored; a
    column all NaN in the block gives NaN)."""
    finite = np.isfinite(data)
    count = finite.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(finite, data, 0.0).sum(axis=0) / count
        lo, hi = np.fmin.reduce(data, axis=0), np.fmax.reduce(data, axis=0)
    return np.concatenate([[len(data)], np.column_stack([lo, hi, mean]).ravel()])


def _decimated_names(columns: Sequence[str]) -> list[str]:
    return ["rows"] + [f"{c}.{k}" for c in columns for k in ("min", "max", "mean")]


def _decimated_segment(columns: Sequence[str], bins: np.ndarray, declare: Sequence = ()) -> list:
    objs = list(declare)
    for j, name in enumerate(_decimated_names(columns)):
        col = bins[:, j]
        whole = name == "rows" or (name.endswith((".min", ".max")) and name.rsplit(".", 1)[0] in _INT_COLUMNS)
        objs.append(ChannelObject(DECIMATED, name, col.astype(np.int64) if whole else col.copy()))
    return objs


class _Files:
    """The run's files as the writer keeps them: the current one, when to rotate, full or
    decimated, and every error raised in the shared memory's flag (the loop vents on it)."""

    def __init__(self, plan: _Plan, shm, head) -> None:
        self.plan, self.shm, self.head = plan, shm, head
        self.rotation = plan.rotation
        self.part = 0 if self.rotation is None else 1
        self.folder = plan.path.parent
        self.fh = self.writer = None
        self.failed = False
        self.pending: list[np.ndarray] = []     # decimated bins not yet written
        self.synced_at = time.monotonic()
        self.ok = self._open()

    @property
    def path(self) -> Path:
        return self.plan.path if self.part == 0 else self.plan.path.with_name(part_name(self.part))

    def _fail(self, exc: Exception) -> None:
        self.failed = True
        _put_error(self.shm.buf, f"recording to {self.path} failed: {exc.__class__.__name__}: {exc}")

    def _open(self) -> bool:
        try:
            self.fh = open(self.path, "wb")
        except OSError as exc:
            self._fail(exc)
            return False
        self.writer = TdmsWriter(self.fh)
        self.rows_in_file = 0
        self.declared: set = set()
        return True

    def _declare(self, group: str) -> list:
        """The root and group objects, the first time a group goes into this file."""
        if group in self.declared:
            return []
        first = not self.declared
        self.declared.add(group)
        props = {"bin_rows": str(self.plan.block_rows),
                 "content": "per bin of bin_rows ticks: rows, and each column's min, max, mean"} \
            if group == DECIMATED else \
            {"content": "per change of settings (rtctl set), accepted or refused: its tick, time and "
                        "record (JSON: who, old and new values, the reason of a refusal)"} \
            if group == CHANGES else {}
        root = [RootObject({**self.plan.props, "part": str(max(self.part, 1))})] if first else []
        return root + [GroupObject(group, props)]

    def note(self, text: str) -> None:
        """A change record (JSON, ``Recorder.note``) into the group ``changes`` of this file."""
        if self.failed or self.writer is None:
            return
        try:
            rec = json.loads(text)
        except ValueError:
            return
        num = lambda k: float(rec[k]) if isinstance(rec.get(k), (int, float)) else math.nan
        self._put(self._declare(CHANGES) + [
            ChannelObject(CHANGES, "tick", np.array([num("tick")])),
            ChannelObject(CHANGES, "t_s", np.array([num("t_s")])),
            ChannelObject(CHANGES, "record", np.array([text]))])

    def _put(self, objs: list) -> bool:
        try:
            self.writer.write_segment(objs)
            self.fh.flush()
        except Exception as exc:  # disk full, I/O error: the flag stops the loop, which vents
            self._fail(exc)
            return False
        return True

    def _rotate_if_due(self) -> None:
        r = self.rotation
        if r is None or not self.rows_in_file:
            return
        if (r.every_rows is not None and self.rows_in_file >= r.every_rows) or \
                (r.every_bytes is not None and self.fh.tell() >= r.every_bytes):
            self._flush_bins()
            self._close_file()
            if self.failed:
                return
            self.part += 1
            if self._open():
                self.head[_PART] = self.part

    def _decimating(self, data: np.ndarray) -> bool:
        """Whether this block goes to the decimated record: latched once the free space fell
        below the limit (measured before each block)."""
        if self.head[_DECIMATED]:
            return True
        if self.plan.min_free_bytes is None:
            return False
        try:
            free = shutil.disk_usage(self.folder).free
        except OSError:
            return False
        self.head[_FREE_MB] = int(free // 1_000_000)
        if free >= self.plan.min_free_bytes:
            return False
        self.head[_DECIMATED] = 1 + int(data[0, 1])         # column 1 is the tick
        return True

    def write(self, data: np.ndarray) -> None:
        """One block of rows: a segment of them, or a bin of the decimated record."""
        if self.failed:
            return
        self._rotate_if_due()
        if self.failed:
            return
        if self._decimating(data):
            self.pending.append(_bins(data))
            self.rows_in_file += len(data)
            if len(self.pending) >= DECIMATED_SEGMENT_BINS:
                self._flush_bins()
        elif self._put(_segment(self.plan.columns, data, self._declare(GROUP))):
            self.rows_in_file += len(data)
            self.head[_WRITTEN] += len(data)
        every = self.plan.sync_every_s
        if every is not None and time.monotonic() - self.synced_at >= every:
            self._sync()

    def _sync(self) -> None:
        """The file's data onto the disk itself (fdatasync), so that a power cut or a crash
        of the host loses at most ``sync_every_s`` of rows, not what the kernel's writeback
        still held (up to vm.dirty_expire_centisecs, 30 s by default). In the writer
        process: the loop never waits for it (the pool of blocks covers a slow disk)."""
        self.synced_at = time.monotonic()
        if self.fh is None or self.failed:
            return
        try:
            self.fh.flush()
            os.fdatasync(self.fh.fileno())
        except OSError as exc:    # a disk that fails here fails the next write too: one report
            self._fail(exc)
            return
        self.head[_SYNCED] = self.head[_WRITTEN] + self.head[_BIN_ROWS]

    def _flush_bins(self) -> None:
        if not self.pending or self.failed:
            return
        bins, self.pending = np.vstack(self.pending), []
        if self._put(_decimated_segment(self.plan.columns, bins, self._declare(DECIMATED))):
            self.head[_BINS] += len(bins)
            self.head[_BIN_ROWS] += int(bins[:, 0].sum())

    def _close_file(self) -> None:
        if self.fh is None:
            return
        if not self.declared and not self.failed:         # no rows at all: still a valid, empty file
            self._put(self._declare(GROUP))
        if self.plan.sync_every_s is not None:
            self._sync()                                  # a part ends on the disk (rotation, the stop)
        try:
            self.fh.close()
        except OSError:  # the buffer a full disk refused: already reported by the flag
            pass
        self.fh = None

    def close(self) -> None:
        self._flush_bins()
        self._close_file()


# --------------------------------------------------------------------------- the disk budget
def segment_bytes(columns: Sequence[str], rows: int, decimated: bool = False) -> int:
    """Bytes on disk of one segment of ``rows`` rows (or, ``decimated``, of ``rows`` bins) of
    these columns after a file's first: measured by writing two with npTDMS, as the writer
    does, so the metadata each segment repeats is counted."""
    buf = io.BytesIO()
    w = TdmsWriter(buf)
    if decimated:
        bins = np.zeros((rows, len(_decimated_names(columns))))
        make = lambda declare: _decimated_segment(columns, bins, declare)
        declare = [RootObject({}), GroupObject(DECIMATED)]
    else:
        data = np.zeros((rows, len(columns)))
        make = lambda declare: _segment(columns, data, declare)
        declare = [RootObject({}), GroupObject(GROUP)]
    w.write_segment(make(declare))
    first = buf.tell()
    w.write_segment(make([]))
    return buf.tell() - first


def record_rates(columns: Sequence[str], rate_hz: float, block_rows: int) -> dict:
    """What a run writes: bytes per row (its segment's share included) and per hour, full
    and decimated (a bin per block, :data:`DECIMATED_SEGMENT_BINS` to a segment)."""
    per_block = segment_bytes(columns, block_rows)
    per_dec = segment_bytes(columns, DECIMATED_SEGMENT_BINS, decimated=True)
    blocks_per_h = 3600.0 * rate_hz / block_rows
    return {"channels": len(columns), "rate_hz": rate_hz, "block_rows": block_rows,
            "bytes_per_row": per_block / block_rows, "bytes_per_h": per_block * blocks_per_h,
            "decimated_bytes_per_h": per_dec * blocks_per_h / DECIMATED_SEGMENT_BINS}


def _existing(folder: Path) -> Path:
    """The folder, or its nearest ancestor that exists (a run folder not made yet)."""
    folder = Path(folder).absolute()
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return folder


def disk_budget(folder: str | Path, columns: Sequence[str], rate_hz: float, block_rows: int,
                min_free_bytes: float | None = None) -> dict:
    """How long the disk holding ``folder`` records at this rate and channel count: hours of
    every row (down to ``min_free_bytes``, if given), then hours of the decimated record in
    what is left. Not real-time."""
    rates = record_rates(columns, rate_hz, block_rows)
    where = _existing(Path(folder))
    free = shutil.disk_usage(where).free
    reserve = min_free_bytes or 0.0
    full_h = max(0.0, free - reserve) / rates["bytes_per_h"]
    dec_h = (min(free, reserve) / rates["decimated_bytes_per_h"]) if min_free_bytes is not None else None
    return {**rates, "folder": str(where), "free_bytes": free, "min_free_bytes": min_free_bytes,
            "hours_full": full_h, "hours_decimated": dec_h}


def budget_line(b: dict) -> str:
    """One line of :func:`disk_budget`, for ``rtctl check`` and the start of a run."""
    line = (f"disk: {b['free_bytes'] / 1e9:.1f} GB free at {b['folder']}: {b['hours_full']:.1f} h of every row "
            f"at {b['rate_hz']:g} Hz, {b['channels']} channels ({b['bytes_per_row']:.0f} B/row with the TDMS "
            f"segments' metadata, {b['bytes_per_h'] / 1e6:.0f} MB/h)")
    if b["hours_decimated"] is not None:
        line += (f", then {b['hours_decimated']:.0f} h decimated below recording.min_free_gb "
                 f"{b['min_free_bytes'] / 1e9:g} ({b['decimated_bytes_per_h'] / 1e6:.1f} MB/h)")
        if b["hours_full"] == 0.0:
            line += "; already below it: the run records decimated from the start"
    return line
