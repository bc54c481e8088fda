"""Cost of one read + write through NiBackend against bare nidaqmx stream calls.

Run ``python benchmarks/bench_ni.py`` (``--cycles``, ``--rounds``; ``--address host:port``
to use a running NI gRPC Device Server or simcard instead of spawning one). The simulated
card runs in a separate process (``python -m hal.simcard_server --port 0``), so its work does not
share this process's interpreter lock.

Three cases, on-demand timing, interleaved round by round so machine noise hits them alike
(gc disabled while timing); one cycle = one AI scan (3 channels) + one AO write (2 channels):

- bare:      ``AnalogMultiChannelReader.read_one_sample`` + ``AnalogMultiChannelWriter.
             write_one_sample`` on tasks created directly (``verify_array_shape = False``);
- backend:   ``NiBackend.read()`` + ``NiBackend.write()`` (scaling, clipping, lock, Sample);
- backend+hb: the same with the DO heartbeat line (one more RPC per write).

Each cycle is timed twice: wall (``perf_counter_ns``: client, loopback and server) and CPU
time of the calling thread (``thread_time_ns``: the client-side work only, immune to waiting
on the server). The ratios are a case's median over bare's; ``own cpu`` is the difference of
CPU medians, the backend's own cost per cycle. The simcard's Python gRPC server dominates
wall time (about 0.3-0.5 ms per RPC on a 2-core VM; NI's C++ server is faster), so judge the
backend by the CPU columns.
"""

from __future__ import annotations

import argparse
import gc
import os
import re
import subprocess
import sys
import time

import grpc
import nidaqmx
import numpy as np
from nidaqmx.stream_readers import AnalogMultiChannelReader
from nidaqmx.stream_writers import AnalogMultiChannelWriter

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from hal.interface import IoConfig, PressureChannel, PressureScaling, SensorChannel, ValveChannel  # noqa: E402
from hal.ni import NiBackend, NiOptions  # noqa: E402

DEVICE = "Dev1"
SCALING = PressureScaling(gain_pa_per_v=1e5, offset_pa=0.0, min_v=0.0, max_v=10.0)


def make_io(heartbeat: bool) -> IoConfig:
    return IoConfig(
        pressures=(PressureChannel("upper", "ai0", SCALING), PressureChannel("lower", "ai1", SCALING)),
        valves=(ValveChannel("upper", "ao0", 0.0, 10.0, 0.0, 5.0), ValveChannel("lower", "ao1", 0.0, 10.0, 0.0, 5.0)),
        rate_hz=1000.0,
        velocity=SensorChannel("ai2", gain_per_v=0.1),
        heartbeat_line=f"{DEVICE}/port0/line0" if heartbeat else None,
    )


class Bare:
    """The same I/O with nidaqmx alone: two started tasks and the stream classes."""

    def __init__(self, address: str) -> None:
        self.channel = grpc.insecure_channel(address)
        opts = lambda name: nidaqmx.GrpcSessionOptions(grpc_channel=self.channel, session_name=name)  # noqa: E731
        self.ai = nidaqmx.Task("bare-ai", grpc_options=opts("bare-ai"))
        self.ai.ai_channels.add_ai_voltage_chan(f"{DEVICE}/ai0:2")
        self.ao = nidaqmx.Task("bare-ao", grpc_options=opts("bare-ao"))
        self.ao.ao_channels.add_ao_voltage_chan(f"{DEVICE}/ao0:1", min_val=0.0, max_val=10.0)
        self.reader = AnalogMultiChannelReader(self.ai.in_stream)
        self.reader.verify_array_shape = False
        self.writer = AnalogMultiChannelWriter(self.ao.out_stream)
        self.writer.verify_array_shape = False
        self.inp = np.zeros(3)
        self.out = np.array([1.0, 2.0])

    def start(self) -> None:
        self.ai.start()
        self.ao.start()

    def stop(self) -> None:
        self.ai.stop()
        self.ao.stop()

    def cycle(self) -> None:
        self.reader.read_one_sample(self.inp, 1.0)
        self.writer.write_one_sample(self.out, 1.0)

    def close(self) -> None:
        self.ai.close()
        self.ao.close()
        self.channel.close()


def time_block(cycle, n: int) -> tuple[list[int], list[int]]:
    """Wall time and this thread's CPU time of each of ``n`` cycles, ns."""
    wall, cpu = [0] * n, [0] * n
    clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
    for i in range(n):
        t0, c0 = clock(), cpu_clock()
        cycle()
        cpu[i] = cpu_clock() - c0
        wall[i] = clock() - t0
    return wall, cpu


class _NoIo:
    """Stands in for the stream reader/writers to time the backend's Python alone."""

    def read_one_sample(self, data, timeout=10):
        pass

    def write_one_sample(self, data, timeout=10):
        pass


def python_only(address: str, n: int = 20_000) -> tuple[float, float]:
    """Median and p99 (us) of NiBackend.read()+write() with no I/O behind the streams."""
    b = NiBackend(make_io(False), NiOptions(device=DEVICE, grpc_address=address, grpc_session="bench-py"))
    with b:
        b._reader = b._writer = _NoIo()  # benchmark only: private names, fails loudly if renamed
        cmd = [1.0, 2.0]

        def cycle():
            b.read()
            b.write(cmd)

        time_block(cycle, 1000)
        gc.disable()
        try:
            wall, _ = time_block(cycle, n)
        finally:
            gc.enable()
        b._reader = b._writer = None  # let close() use the real tasks' fallback paths
    return float(np.median(wall)) / 1e3, float(np.percentile(wall, 99)) / 1e3


def spawn_simcard() -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "hal.simcard_server", "--port", "0", "--device", DEVICE],
        stdout=subprocess.PIPE, text=True, cwd=os.path.join(os.path.dirname(__file__), ".."),
    )
    line = proc.stdout.readline()
    match = re.search(r" on (\S+)", line)
    if not match:
        proc.terminate()
        raise RuntimeError(f"simcard did not start: {line!r}")
    return proc, match.group(1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=200, help="cycles per case per round")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--address", help="use this server instead of spawning a simcard")
    args = parser.parse_args(argv)

    proc = None
    address = args.address
    if address is None:
        proc, address = spawn_simcard()
    try:
        bare = Bare(address)
        backend = NiBackend(make_io(False), NiOptions(device=DEVICE, grpc_address=address, grpc_session="bench"))
        backend_hb = NiBackend(make_io(True), NiOptions(device=DEVICE, grpc_address=address, grpc_session="bench-hb"))
        cmd = [1.0, 2.0]

        def be_cycle(b=backend):
            b.read()
            b.write(cmd)

        def hb_cycle(b=backend_hb):
            b.read()
            b.write(cmd)

        cases = {"bare": (bare, bare.cycle), "backend": (backend, be_cycle), "backend+hb": (backend_hb, hb_cycle)}
        wall: dict[str, list[int]] = {k: [] for k in cases}
        cpu: dict[str, list[int]] = {k: [] for k in cases}
        with backend, backend_hb:
            for r in range(args.rounds + 1):  # round 0 is a warm-up
                names = list(cases)
                for name in names[r % 3:] + names[: r % 3]:  # rotate the order: no position bias
                    owner, cycle = cases[name]
                    owner.start()  # one AI task may run at a time on the card
                    gc.disable()
                    try:
                        w, c = time_block(cycle, args.cycles)
                    finally:
                        gc.enable()
                        owner.stop()
                    if r:
                        wall[name] += w
                        cpu[name] += c
        bare.close()
        py_med, py_p99 = python_only(address)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(10)

    per_round = args.cycles

    def round_ratio(data: dict[str, list[int]], name: str) -> float:
        """Median over rounds of (case median / bare median) in the same round."""
        ratios = []
        for r in range(args.rounds):
            sl = slice(r * per_round, (r + 1) * per_round)
            ratios.append(np.median(data[name][sl]) / np.median(data["bare"][sl]))
        return float(np.median(ratios))

    base_c = float(np.median(cpu["bare"]))
    print(f"NiBackend vs bare nidaqmx, one read+write cycle over gRPC to {address}, on-demand "
          f"({args.rounds} rounds x {args.cycles} cycles per case, Python {sys.version.split()[0]}, "
          f"nidaqmx {nidaqmx.__version__}, load {os.getloadavg()[0]:.2f})")
    print(f"{'case':<12}{'wall med us':>12}{'wall p99 us':>12}{'ratio':>7}"
          f"{'cpu med us':>12}{'cpu p99 us':>12}{'ratio':>7}{'own cpu us':>12}")
    for name in cases:
        wm, wp = float(np.median(wall[name])), float(np.percentile(wall[name], 99))
        cm, cp = float(np.median(cpu[name])), float(np.percentile(cpu[name], 99))
        print(f"{name:<12}{wm / 1e3:>12.1f}{wp / 1e3:>12.1f}{round_ratio(wall, name):>7.2f}"
              f"{cm / 1e3:>12.1f}{cp / 1e3:>12.1f}{round_ratio(cpu, name):>7.2f}{(cm - base_c) / 1e3:>12.1f}")
    print(f"{'python only':<12}{py_med:>12.2f}{py_p99:>12.2f}   NiBackend.read()+write() with the stream calls "
          "replaced by no-ops: the backend's own cost")
    print("wall = perf_counter per cycle (client, loopback and server); cpu = this thread's CPU "
          "time per cycle (client side; gRPC polls on it while waiting); ratios = median over "
          "rounds of case/bare in the same round.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
