"""``usrobot bench --only igtl``: what receiving frames over OpenIGTLink costs (issue 31, point 3).

A sender in its own process (so that its CPU is not counted) streams IMAGE messages of ``Image_Reference``
(820x616 grey, random pixels: the CRC and the copies cost what they cost on any picture) at 25 Hz over loopback,
with STATUS keep-alives every 0.25 s, as PLUS Server does; this process opens the ``igtl`` source on it and grabs
every frame for the run's duration. Figures: this process's CPU time per frame received (the receiver thread's
reads, CRC, decode and copy, and the grabs), the frames received of those sent, and the codec's parts (the CRC,
the decode) timed alone. Target: <= 2 ms of CPU per frame.

    python -m benchmarks.bench_igtl [--seconds S]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import socket
import sys
import time
from typing import Any

import numpy as np

from usrobot.formats import igtl

SIZE_RC = (616, 820)
RATE_HZ = 25.0
TARGET_MS = 2.0


def _send(port_out: Any, seconds: float, size_rc: tuple[int, int]) -> None:
    """The sender process: one client, ``seconds`` of frames at ``RATE_HZ`` and keep-alives."""
    srv = socket.create_server(("127.0.0.1", 0))
    port_out.send(srv.getsockname()[1])
    conn, _ = srv.accept()
    rng = np.random.default_rng(0)
    pictures = [rng.integers(0, 256, size_rc, dtype=np.uint8) for _ in range(4)]
    t0 = time.time()
    k, next_status = 0, t0
    try:
        while time.time() - t0 < seconds + 1.0:
            now = time.time()
            if now >= next_status:
                conn.sendall(igtl.pack_message("STATUS", "", igtl.pack_status(), now))
                next_status += 0.25
            conn.sendall(igtl.pack_message("IMAGE", "Image_Reference", igtl.pack_image(pictures[k % 4]), now))
            k += 1
            time.sleep(max(0.0, t0 + k / RATE_HZ - time.time()))
    except OSError:
        pass
    finally:
        port_out.send(k)
        conn.close()
        srv.close()


def _codec_ms(size_rc: tuple[int, int], repeats: int = 50) -> dict[str, float]:
    """The codec's parts alone, ms per frame: the CRC and the header + image decode."""
    px = np.random.default_rng(1).integers(0, 256, size_rc, dtype=np.uint8)
    msg = igtl.pack_message("IMAGE", "Image_Reference", igtl.pack_image(px), time.time())
    body = msg[igtl.HEADER_SIZE:]
    t = time.process_time()
    for _ in range(repeats):
        igtl.crc64(body)
    crc = (time.process_time() - t) / repeats * 1e3
    t = time.process_time()
    for _ in range(repeats):
        h = igtl.unpack_header(msg)
        igtl.unpack_image(igtl.content_of(h, body))
    return {"crc_ms": crc, "decode_ms": (time.process_time() - t) / repeats * 1e3}


def run(seconds: float = 10.0, size_rc: tuple[int, int] = SIZE_RC) -> dict[str, Any]:
    """Stream for ``seconds``; the figures above."""
    from usrobot.drivers.igtl import IgtlImageSource, IgtlOptions

    from usrobot.interfaces import DriverContext, FrameTimeout, WallClock

    ctx = mp.get_context("spawn")
    ours, theirs = ctx.Pipe()
    sender = ctx.Process(target=_send, args=(theirs, seconds, size_rc), daemon=True)
    sender.start()
    port = ours.recv()
    src = IgtlImageSource(IgtlOptions(port=port, fps_hz=RATE_HZ),
                          DriverContext(clock=WallClock(), image_size_rc=size_rc))
    ages: list[float] = []
    with src:
        frames, t_end = 0, time.monotonic() + seconds
        cpu0, wall0 = time.process_time(), time.monotonic()
        while time.monotonic() < t_end:
            try:
                f = src.grab(timeout_s=0.2)
            except FrameTimeout:
                continue
            ages.append(src.context.clock.now() - f.timestamp_s)
            frames += 1
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
    sent = ours.recv() if ours.poll(seconds + 5.0) else None
    sender.join(timeout=5.0)
    return {
        "size_rc": list(size_rc), "rate_hz": RATE_HZ, "seconds": wall, "frames_received": frames,
        "frames_sent": sent, "cpu_ms_per_frame": cpu / frames * 1e3 if frames else None,
        "age_ms_median": float(np.median(ages)) * 1e3 if ages else None,
        "age_ms_p99": float(np.percentile(ages, 99)) * 1e3 if ages else None,
        **_codec_ms(size_rc), "target_ms": TARGET_MS,
        "pass": bool(frames) and cpu / max(frames, 1) * 1e3 <= TARGET_MS,
    }


def report(res: dict[str, Any]) -> str:
    """The section's lines."""
    cpu = res["cpu_ms_per_frame"]
    return (
        f"igtl source, {res['size_rc'][1]}x{res['size_rc'][0]} grey at {res['rate_hz']:g} Hz over loopback for "
        f"{res['seconds']:.1f} s: {res['frames_received']} frames received (of {res['frames_sent']} sent), "
        f"{'-' if cpu is None else f'{cpu:.2f}'} ms of CPU per frame (target <= {res['target_ms']:g}: "
        f"{'PASS' if res['pass'] else 'FAIL'}); CRC alone {res['crc_ms']:.2f} ms, decode {res['decode_ms']:.3f} ms; "
        f"frame age at the grab median {res['age_ms_median']:.1f} ms, p99 {res['age_ms_p99']:.1f} ms"
    )


def main(argv: list[str]) -> int:
    """Command line: run, print; exit 1 when the target is missed."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_igtl", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--json", action="store_true", help="print the figures as JSON too")
    args = ap.parse_args(argv)
    res = run(args.seconds)
    print(report(res))
    if args.json:
        print(json.dumps(res))
    return 0 if res["pass"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
