"""The Recorder's notes (the changes of settings, the capture requests) reach the writer
through a ring in shared memory that the loop thread never waits on (rtctl.runtime.record):
a flood of notes from another thread, with the writer stopped, costs the loop's block
hand-over nothing; a note that does not fit is counted, never waited for; a note that fits
is never lost."""

import os
import signal
import threading

from rtctl.runtime.record import NOTES_BYTES, Recorder, read_run_changes

BLOCK = 10          # rows per block
POOL = 4            # blocks in the shared memory


def _recorder(tmp_path):
    return Recorder(tmp_path / "data.tdms", ["a"], block_rows=BLOCK, pool=POOL, wait_when_full=False)


def _loop(rec: Recorder, rows: int, done: threading.Event) -> None:
    """What the loop thread does: one row per tick, a block handed over every BLOCK rows."""
    row = [0.0] * len(rec.columns)
    for i in range(rows):
        row[0], row[1] = i * 1e-3, i
        rec.record(row)
    done.set()


def test_a_flood_of_notes_with_the_writer_stopped_never_holds_the_loop_up(tmp_path):
    """Guards the loop thread against the notes' pipe: with the writer process stopped
    (SIGSTOP), another thread floods 4 MB of notes (64 times the old pipe's 64 KiB) while the
    loop records 200 blocks. The loop finishes every tick (rows handed over + rows dropped =
    rows recorded: the pool, then counted drops, never a wait); the notes beyond the ring's
    room are counted in notes_dropped; once the writer runs again, every note that fitted is
    in the data file, in order, and the rows handed over are all written."""
    rec = _recorder(tmp_path)
    os.kill(rec._proc.pid, signal.SIGSTOP)
    try:
        pad = "x" * 1000
        sent = []

        def flood() -> None:
            for i in range(4000):
                if rec.note({"accepted": False, "tick": i, "t_s": i * 1e-3, "n": i, "reason": pad}):
                    sent.append(i)

        flooder = threading.Thread(target=flood)
        done = threading.Event()
        looper = threading.Thread(target=_loop, args=(rec, 200 * BLOCK, done), daemon=True)
        flooder.start()
        looper.start()
        flooder.join(60.0)
        looper.join(60.0)                        # a hang, not a time: the old pipe blocked for good
        assert done.is_set(), "the loop thread waited on the writer's pipe behind the notes"
        assert rec.rows + rec.dropped + rec._n == 200 * BLOCK
        assert rec.rows == POOL * BLOCK          # the pool, then counted drops
        dropped = rec.state()["notes_dropped"]
        assert dropped > 0 and len(sent) + dropped == 4000
        assert len(sent) * 1000 < NOTES_BYTES
    finally:
        os.kill(rec._proc.pid, signal.SIGCONT)
    rec.close()
    assert rec.error is None and rec.written == rec.rows == POOL * BLOCK
    assert [r["n"] for r in read_run_changes(tmp_path)] == sent
    assert rec.state()["notes_dropped"] == 4000 - len(sent)


def test_notes_from_other_threads_are_not_lost_when_the_ring_has_room(tmp_path):
    """Guards the notes' delivery: two threads (as the status server's and the tuner's)
    note 300 records each while the loop thread hands over blocks and the writer wraps the
    ring many times over (600 x ~3 KB is 1.8 MB through a 1 MiB ring, the loop keeping pace);
    every record is in the data file, each thread's in its own order, none dropped."""
    rec = Recorder(tmp_path / "data.tdms", ["a"], block_rows=BLOCK, pool=32, wait_when_full=True)
    pad = "y" * 3000

    def producer(who: str) -> None:
        for i in range(300):
            while not rec.note({"accepted": True, "tick": i, "t_s": i * 1e-3, "who": who, "n": i, "pad": pad}):
                rec.state()                       # full for a moment: this test's producer retries
        done_notes.append(who)

    done_notes: list[str] = []
    threads = [threading.Thread(target=producer, args=(w,)) for w in ("status", "tuner")]
    for t in threads:
        t.start()
    row = [0.0] * len(rec.columns)
    i = 0
    while len(done_notes) < 2 or i < 100 * BLOCK:
        row[0], row[1] = i * 1e-3, i
        rec.record(row)
        i += 1
    for t in threads:
        t.join(30.0)
    rec.close()
    got = read_run_changes(tmp_path)
    assert rec.error is None and rec.written == i
    for who in ("status", "tuner"):
        assert [r["n"] for r in got if r["who"] == who] == list(range(300))
    assert len(got) == 600
