"""Wall time of one control round trip on the virtual rig, beside what the same bytes need on the wire.

One round trip = what a step of the real backend does per poll: a Sync Write of the 9 goals, a
Sync Read of the 9 joint positions and a READ of the valve encoder (10 positions). It runs through
DynamixelBackend -> dynamixel_sdk -> a pseudo-terminal -> the virtual rig, which runs in its own
process (as a real bus is a separate device). Reported against:

- the wire time of those bytes at the bus's baud rate (8N1: 10 bits per byte), and
- the wire time plus each answering servo's Return Delay Time (read from its register; the
  factory default 250 means 500 us per status packet).

A third measurement runs the lockstep clock on a bus that loses 1 % of its status packets and
corrupts 0.5 % (`--lossy`): the backend sends for a lost packet again inside the round trip, so the
mean round trip and its tail show what riding through costs (each lost packet waits out the SDK's
~34 ms status timeout first).

Target (issue 4): the backend's own overhead stays within 2x of wire time + return delay. Two rig
clocks are measured: the default lockstep clock (status packets go out at once, so the wall time
is all software: backend, SDK, pty and the rig's firmware + physics) and --realtime (the rig
delays each status packet by its return delay and wire time, as a real bus would).

    .venv/bin/python benchmarks/bus_speed.py [--round-trips 300] [--episode-steps 50]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hardware.backend import DynamixelBackend  # noqa: E402
from hardware.operator import NoOperator  # noqa: E402
from hardware.virtual.process import RigProcess  # noqa: E402
from hardware.protocol import (  # noqa: E402
    read_bytes,
    status_packet_bytes,
    sync_read_bytes,
    sync_write_bytes,
    wire_time_s,
)


def start_rig(realtime: bool, faults: str | None = None) -> RigProcess:
    return RigProcess.start((["--realtime"] if realtime else []) + (["--faults", faults] if faults else []))


def round_trip_bytes(n_joints: int) -> int:
    return (
        sync_write_bytes(n_joints, 2)  # goal positions, 2 bytes each, no status back
        + sync_read_bytes(n_joints) + n_joints * status_packet_bytes(2)  # present positions
        + read_bytes() + status_packet_bytes(4)  # the XL330's 4-byte present position
    )


def measure(realtime: bool, n: int, faults: str | None = None) -> dict[str, float]:
    rig = start_rig(realtime, faults)
    try:
        be = DynamixelBackend(port=rig.port, operator=NoOperator())
        be.home()
        ids = be.all_ids
        delays_s = [be.bus.read(sid, "return_delay_time") * 2e-6 for sid in ids]
        home = np.asarray(be.rig.home_step, dtype=np.int64)
        wobble = np.array([4, 2, 3, 4, 2, 3, 4, 2, 3], dtype=np.int64)
        times = []
        for k in tqdm(range(n), desc=f"round trips ({'realtime' if realtime else 'lockstep'} rig)", leave=False):
            goal = home + (wobble if k % 2 else -wobble)
            t0 = time.perf_counter()
            be.io.write_goal_steps(goal)
            be.io.read_joint_steps()
            be.io.read_valve_step()
            times.append(time.perf_counter() - t0)
        retries = sum(be.bus.stats.retries.values())
        faults_seen = be.fault_count
        be.close()
    finally:
        rig.stop()
    n_bytes = round_trip_bytes(len(be.rig.joint_ids))
    wire = wire_time_s(n_bytes, be.config.baudrate)
    times.sort()
    return {
        "median_s": statistics.median(times),
        "mean_s": statistics.fmean(times),
        "p95_s": times[int(0.95 * (len(times) - 1))],
        "p99_s": times[int(0.99 * (len(times) - 1))],
        "retries": retries,
        "faults": faults_seen,
        "bytes": n_bytes,
        "wire_s": wire,
        "return_delay_s": sum(delays_s),
    }


def episode_time(steps: int) -> float:
    rig = start_rig(False)
    try:
        be = DynamixelBackend(port=rig.port, operator=NoOperator())
        rng = np.random.default_rng(10)
        t0 = time.perf_counter()
        be.home()
        be.reset_valve(float(rng.uniform(0, 360)))
        for _ in tqdm(range(steps), desc="episode on the virtual rig", leave=False):
            be.move_joints(rng.uniform(be.rig.joint_min_deg, be.rig.joint_max_deg))
            be.read_joints_deg(), be.read_valve_deg()
        dt = time.perf_counter() - t0
        be.close()
    finally:
        rig.stop()
    return dt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--round-trips", type=int, default=300)
    ap.add_argument("--episode-steps", type=int, default=50)
    ap.add_argument("--lossy", default="seed=3,drop=0.01,crc=0.005", metavar="SPEC",
                    help="fault spec of the lossy-bus measurement ('' to skip)")
    args = ap.parse_args()

    print("control round trip = Sync Write 9 goals + Sync Read 9 positions + READ valve position")
    ok = True
    for realtime in (False, True):
        m = measure(realtime, args.round_trips)
        ref = m["wire_s"] + m["return_delay_s"]
        label = "realtime rig (bus timing emulated)" if realtime else "lockstep rig (instant answers)"
        print(f"\n{label}:")
        print(f"  bytes on the wire            {m['bytes']} -> {m['wire_s'] * 1e3:.2f} ms at 1 Mbaud")
        print(f"  + servos' return delay       {m['return_delay_s'] * 1e3:.2f} ms (10 status packets)")
        print(f"  = reference                  {ref * 1e3:.2f} ms")
        print(f"  measured wall time           median {m['median_s'] * 1e3:.2f} ms, p95 {m['p95_s'] * 1e3:.2f} ms")
        print(f"  ratio measured / wire        {m['median_s'] / m['wire_s']:.2f}x")
        print(f"  ratio measured / reference   {m['median_s'] / ref:.2f}x")
        if not realtime:
            within = m["median_s"] <= 2.0 * ref
            ok &= within
            print(f"  software overhead within 2x of wire + return delay: {'yes' if within else 'NO'}")
        else:
            overhead = m["median_s"] - ref
            print(f"  overhead beyond the emulated bus {overhead * 1e3:.2f} ms ({overhead / ref:.2f}x of the reference)")
    if args.lossy:
        clean = measure(False, args.round_trips)
        m = measure(False, args.round_trips, args.lossy)
        print(f"\nlockstep rig, lossy bus ({args.lossy}), {args.round_trips} round trips each:")
        print(f"  clean bus                    mean {clean['mean_s'] * 1e3:.2f} ms, p99 {clean['p99_s'] * 1e3:.2f} ms")
        print(f"  lossy bus                    mean {m['mean_s'] * 1e3:.2f} ms, p99 {m['p99_s'] * 1e3:.2f} ms")
        print(f"  packets sent for again       {m['retries']} ({m['retries'] / (10 * args.round_trips):.2%} of status packets), "
              f"faults {m['faults']}")
        if m["retries"]:
            print(f"  cost per retried packet      {(m['mean_s'] - clean['mean_s']) * args.round_trips / m['retries'] * 1e3:.1f} ms")
        print(f"  ratio mean lossy / clean     {m['mean_s'] / clean['mean_s']:.2f}x")
        ok &= m["faults"] == 0
    if args.episode_steps:
        dt = episode_time(args.episode_steps)
        print(f"\n{args.episode_steps}-step episode (home, valve reset, random targets) on the virtual rig: {dt:.1f} s wall")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
