"""How evenly the Betaflight SITL bridge paces its state packets on a real loopback socket.

Betaflight SITL sets its clock rate from each FDM packet as Δsim/Δwall, with no upper bound
(docs/betaflight-sitl.md): a burst makes its clock run fast, a stall slow. ``BetaflightSitl``
paces the packets (never two closer than 0.8 ms, sim time never ahead of the wall clock).
This measures, over N packets at 1 kHz sim time sent to a receiver process that stamps each
datagram with the kernel's receive time (SO_TIMESTAMPNS, as SITL would see it):

- the interval between packets (median, p1, p99) and the ratio Δsim/Δwall SITL would set,
- the same for the peer: a plain loop that sends a packet and sleeps 1 ms (``time.sleep``),
  the obvious way to do it, in the same run.

The schedule itself is pinned with a fake clock in tests/sim/fc/test_betaflight_sitl.py;
this is what it gives on this machine. Targets: bridge median ratio within 0.95..1.05, no
interval below 0.78 ms.

    python bench/sitl_pacing.py [--packets 3000]
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing
import socket
import statistics
import struct
import time

from sim_bridge.fc.betaflight_sitl import FDM_SIZE, BetaflightSitl, fdm_packet
from sim_bridge.world.environment import World

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
TICK_S = 1e-3
PACKET = fdm_packet(0.0, (0, 0, 0), (0, 0, -9.80665), (0, 0, 0), (0, 0, 0), (0, 0, 0), World())


def receiver(sock: socket.socket, n: int, out) -> None:
    """Stamp ``n`` datagrams with the kernel's receive time; send the stamps back."""
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    stamps = []
    while len(stamps) < n:
        _, anc, _, _ = sock.recvmsg(2048, socket.CMSG_SPACE(16))
        stamp = time.time()
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
                sec, ns = struct.unpack("qq", payload[:16])
                stamp = sec + ns * 1e-9
        stamps.append(stamp)
    out.put(stamps)


def measure(send, n: int) -> dict[str, float]:
    ctx = multiprocessing.get_context("fork")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    out = ctx.Queue()
    proc = ctx.Process(target=receiver, args=(sock, n, out), daemon=True)
    proc.start()
    send(sock.getsockname()[1], n)
    stamps = out.get(timeout=60 + n * 0.01)
    proc.join(5)
    sock.close()
    gaps = sorted(b - a for a, b in itertools.pairwise(stamps))
    ratios = sorted(TICK_S / g for g in gaps)
    pick = lambda xs, q: xs[min(len(xs) - 1, int(q * len(xs)))]  # noqa: E731
    return {
        "interval_median_ms": statistics.median(gaps) * 1e3,
        "interval_p1_ms": pick(gaps, 0.01) * 1e3,
        "interval_p99_ms": pick(gaps, 0.99) * 1e3,
        "ratio_median": statistics.median(ratios),
        "ratio_overall": (n - 1) * TICK_S / (stamps[-1] - stamps[0]),
    }


def bridge(port: int, n: int) -> None:
    with BetaflightSitl(fdm_port=port, servo_port=0) as sitl:
        for k in range(n):
            sitl.send_fdm(k * TICK_S, PACKET)


def naive(port: int, n: int) -> None:
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for _ in range(n):
        tx.sendto(PACKET, ("127.0.0.1", port))
        time.sleep(TICK_S)
    tx.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--packets", type=int, default=3000)
    args = parser.parse_args(argv)
    assert len(PACKET) == FDM_SIZE
    ours = measure(bridge, args.packets)
    peer = measure(naive, args.packets)
    print(f"{args.packets} FDM packets at 1 kHz sim time, kernel receive stamps")
    print("                      bridge    sleep(1 ms) loop")
    for key in ours:
        print(f"  {key:<20s}{ours[key]:8.3f}  {peer[key]:8.3f}")
    print(f"  ratio_median bridge / peer {ours['ratio_median'] / peer['ratio_median']:.3f}")
    ok = 0.95 <= ours["ratio_median"] <= 1.05 and ours["interval_p1_ms"] >= 0.78
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
