"""What the monitor page does, in a process of its own and with no rendering: read the event stream and long-poll
``/frame.jpg?after=N`` for the frame after the one it has (one request per frame it can take). The Python client
of ``bench_monitor.py``: a client is another process, so it must not share the servo's interpreter lock or CPU
accounting. Standard library only (starts in a fraction of a second).

    python benchmarks/page_client.py URL     # prints "ready" once connected; on stdin EOF the counts as JSON
"""

from __future__ import annotations

import json
import os
import sys
import threading
import urllib.request


class PageClient:
    """The page's two loops on threads: the stream (counting messages) and the frame long-poll (counting images)."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.images = 0
        self.messages = 0
        self.connected = threading.Event()
        for target in (self._stream, self._frames):
            threading.Thread(target=target, daemon=True).start()

    def _stream(self) -> None:
        with urllib.request.urlopen(self.url + "events", timeout=10) as stream:
            self.connected.set()
            for line in stream:
                if line.startswith(b"data: "):
                    json.loads(line[6:])
                    self.messages += 1

    def _frames(self) -> None:
        shown = 0
        while True:
            with urllib.request.urlopen(self.url + f"frame.jpg?after={shown}", timeout=10) as r:
                seq = int(r.headers.get("X-Frame-Seq", 0))
                r.read()
            if seq > shown:
                shown = seq
                self.images += 1


def main(argv: list[str]) -> int:
    client = PageClient(argv[0])
    if not client.connected.wait(10):
        print(json.dumps({"error": "the event stream did not open"}), flush=True)
        return 1
    print("ready", flush=True)
    sys.stdin.read()  # until the benchmark closes our stdin
    print(json.dumps({"images": client.images, "messages": client.messages}), flush=True)
    os._exit(0)  # the loops may be inside a request: leave at once


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
