"""Memory and threads of the live service under a simulated ride (for the unit's MemoryMax=/TasksMax=).

    python bench/bench_footprint.py [--seconds 60] [--speedup 2] [--reload-dbc-messages 5000]

What ``motoekf run`` does, in this process: ``AttitudeService.run()`` on a python-can
``virtual`` bus in the main thread; a player thread streams a simulated ride (read
lazily from its candump log, so it adds next to nothing) at ``speedup`` times its pace.
Halfway, SIGHUP-equivalent reloads: one with the same config, and, with
--reload-dbc-messages N, one onto a DBC with N more messages (both databases are alive
during the swap: the peak). Prints VmRSS after start, peak VmHWM, and the most threads.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import can

from motoekf.bus.can_log import read_log
from motoekf.config import DEFAULT_CONFIG, REPO_ROOT, load_config
from motoekf.service.live_service import AttitudeService
from motoekf.sim.ride_simulator import simulate, write_candump


def proc_status() -> dict[str, int]:
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM", "Threads"):
            out[key] = int(value.split()[0])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--speedup", type=float, default=2.0)
    ap.add_argument("--reload-dbc-messages", type=int, default=0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="motoekf-footprint-"))
    log = tmp / "ride.log"
    write_candump(simulate("circuit", duration_s=args.seconds, seed=3), log)
    channel = f"footprint-{time.time_ns()}"
    text = DEFAULT_CONFIG.read_text().replace("dbc: motoekf.dbc", f"dbc: {REPO_ROOT / 'dbc' / 'motoekf.dbc'}")
    cfg_path = tmp / "svc.yaml"
    cfg_path.write_text(text.replace("interface: socketcan", "interface: virtual")
                        .replace("channel: can0", f"channel: {channel}"))
    config = load_config(cfg_path)
    service = AttitudeService(config)
    peak_threads = [0]
    samples: list[dict[str, int]] = []

    def play() -> None:
        bike = can.Bus(interface="virtual", channel=channel)
        ids = frozenset(config.input_ids)
        start = time.monotonic()
        t0 = None
        half = False
        for t, arb, data, ext in read_log(log, ids=ids):
            t0 = t if t0 is None else t0
            delay = start + (t - t0) / args.speedup - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            bike.send(can.Message(arbitration_id=arb, data=data, is_extended_id=ext))
            if not half and t - t0 > args.seconds / 2:
                half = True
                service.request_reload()  # same config
                if args.reload_dbc_messages:
                    threading.Thread(target=big_reload, daemon=True).start()
        bike.shutdown()
        time.sleep(0.5)
        service.request_stop()

    def big_reload() -> None:
        import sys

        sys.path.insert(0, str(REPO_ROOT / "tests" / "service"))
        from big_dbc import write_big_dbc

        while service.counters.reloads < 1:
            time.sleep(0.05)
        big = write_big_dbc(tmp / "big.dbc", args.reload_dbc_messages)
        cfg_path.write_text(cfg_path.read_text().replace(str(REPO_ROOT / "dbc" / "motoekf.dbc"), str(big)))
        service.request_reload()

    def watch() -> None:
        while not service._stop:
            s = proc_status()
            samples.append(s)
            peak_threads[0] = max(peak_threads[0], s["Threads"])
            time.sleep(0.2)

    player = threading.Thread(target=play)
    watcher = threading.Thread(target=watch, daemon=True)
    started = proc_status()
    player.start()
    watcher.start()
    service.run(install_signals=False)
    player.join()
    end = proc_status()
    steady = [s["VmRSS"] for s in samples[len(samples) // 4: len(samples) // 2]]
    print(f"RSS after start {started['VmRSS'] / 1024:.1f} MiB; riding (before the reloads) "
          f"{max(steady) / 1024 if steady else 0:.1f} MiB; peak (VmHWM) {end['VmHWM'] / 1024:.1f} MiB; "
          f"at the end {end['VmRSS'] / 1024:.1f} MiB")
    print(f"threads: at most {peak_threads[0]} (this harness adds 2: player and watcher; each reload 1 while it runs)")
    print(f"attitude frames sent {service.counters.attitude_sent}, reloads {service.counters.reloads}, "
          f"refused {service.counters.reloads_refused}, internal errors {service.counters.internal_errors}")


if __name__ == "__main__":
    main()
