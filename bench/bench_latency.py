"""Live-service latency and CPU at 100 Hz on python-can's `virtual` bus, against a bare echo loop.

    python bench/bench_latency.py [--seconds 20] [--repeats 3]

A player thread sends a simulated ride at its real pace (100 Hz cycles of four
input frames). Latency is the time from the trigger frame's arrival (the virtual
bus stamps each frame when it is sent) to the attitude frame's send, p50/p99 over
all steps; CPU is the service thread's own CPU time over the wall time, in % of
one core. The baseline in the same run is the least a python-can service can do:
a loop that receives the trigger frame and sends one fixed frame back.
Median over the repeats.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import threading
import time

import can
import numpy as np

from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.service.live_service import AttitudeService, bus_filters
from motoekf.sim.ride_simulator import simulate


def ride_frames(config, seconds: float) -> list[tuple[float, int, bytes]]:
    import tempfile
    from pathlib import Path

    from motoekf.bus.can_log import read_log
    from motoekf.sim.ride_simulator import write_candump

    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "r.log"
        write_candump(simulate("circuit", duration_s=seconds + 3.0, seed=2), log)
        frames = [(t, arb, data) for t, arb, data, _ in read_log(log, ids=frozenset(config.input_ids))]
    t0 = frames[0][0]
    return [(t - t0, arb, data) for t, arb, data in frames]


class EchoService:
    """Baseline: receive, and on the trigger send a fixed 8-byte frame."""

    def __init__(self, config) -> None:
        self.config = config
        self.stop = False
        self.bus = None

    def run(self) -> None:
        self.bus = can.Bus(interface="virtual", channel=self.config.channel, can_filters=bus_filters(self.config))
        reply = can.Message(arbitration_id=0x300, data=bytes(8), is_extended_id=False)
        trigger = self.config.trigger_id
        while not self.stop:
            m = self.bus.recv(0.05)
            if m is not None and m.arbitration_id == trigger:
                self.bus.send(reply)
        self.bus.shutdown()


def measure(config, frames, make_service) -> tuple[float, float, float]:
    channel = f"lat-{time.time_ns()}"
    cfg = dataclasses.replace(config, interface="virtual", channel=channel, bus_options={})
    service = make_service(cfg)
    cpu = {}

    def target():
        c0 = time.thread_time()
        w0 = time.perf_counter()
        if isinstance(service, AttitudeService):
            service.run(install_signals=False)
        else:
            service.run()
        cpu["share"] = (time.thread_time() - c0) / (time.perf_counter() - w0)

    thread = threading.Thread(target=target)
    thread.start()
    while service.bus is None:
        time.sleep(0.01)
    player = can.Bus(interface="virtual", channel=channel)
    listener = can.Bus(interface="virtual", channel=channel)
    sent_trigger: list[float] = []
    start = time.perf_counter() + 0.2
    for t, arb, data in frames:
        delay = start + t - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        msg = can.Message(arbitration_id=arb, data=data, is_extended_id=False)
        player.send(msg)
    time.sleep(0.3)
    if isinstance(service, AttitudeService):
        service.request_stop()
    else:
        service.stop = True
    thread.join()
    replies: list[float] = []
    is_motoekf = isinstance(service, AttitudeService)
    while (m := listener.recv(0)) is not None:
        if m.arbitration_id == config.trigger_id:
            sent_trigger.append(m.timestamp)
        elif m.arbitration_id == 0x300 and not (m.data[6] & 0x02 and is_motoekf):
            replies.append(m.timestamp)  # (a heartbeat has ImuStale, bit 49, set: not an answer)
    player.shutdown()
    listener.shutdown()
    # the service answers the triggers in order; on a loaded machine a frame may be dropped or late, so each
    # trigger is paired with the first attitude frame after it and before the next trigger (heartbeats, flagged
    # ImuStale, are left out above); the unanswered are counted instead of aborting the run
    trig = np.array(sent_trigger)
    rep = np.array(replies)
    if trig.size == 0 or rep.size == 0:
        raise SystemExit(f"{trig.size} triggers and {rep.size} attitude frames: nothing to pair")
    nxt = np.append(trig[1:], trig[-1] + 0.05)
    idx = np.searchsorted(rep, trig, side="left")
    found = idx < rep.size
    found[found] &= rep[idx[found]] < nxt[found]
    missed = int((~found).sum())
    lat = (rep[idx[found]] - trig[found]) * 1e6
    if lat.size < 0.9 * trig.size:
        raise SystemExit(f"only {lat.size} of {trig.size} triggers answered: the run says nothing about latency")
    if missed:
        print(f"  (note: {missed} of {trig.size} triggers without an attitude frame before the next one)")
    return float(np.percentile(lat, 50)), float(np.percentile(lat, 99)), 100.0 * cpu["share"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    config = load_config(DEFAULT_CONFIG)
    frames = [f for f in ride_frames(config, args.seconds) if f[0] < args.seconds]
    rows = {"echo (python-can only)": [], "motoekf service": []}
    for _ in range(args.repeats):
        rows["echo (python-can only)"].append(measure(config, frames, EchoService))
        rows["motoekf service"].append(measure(config, frames, AttitudeService))
    print(f"{len(frames)} input frames over {args.seconds:g} s at 100 Hz, median of {args.repeats} runs")
    med = {}
    for name, results in rows.items():
        p50, p99, cpu = (statistics.median(r[i] for r in results) for i in range(3))
        med[name] = (p50, p99, cpu)
        print(f"  {name:24s} latency p50 {p50:7.1f} us  p99 {p99:7.1f} us   CPU {cpu:5.2f} % of one core")
    e, s = med["echo (python-can only)"], med["motoekf service"]
    print(f"  ratio service / echo     p50 {s[0] / e[0]:.2f}  p99 {s[1] / e[1]:.2f}  CPU {s[2] / e[2]:.2f}")


if __name__ == "__main__":
    main()
