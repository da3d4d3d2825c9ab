"""An attacker's process: floods one key of a site with queries from its own Zenoh session.

``python -m tests.hostile.flood --connect EP --key PREFIX/jdist/lease --seconds S --max N
[--rate R] [--cred FILE]``: ``--max`` queries at most, for ``--seconds`` at most, paced at
``--rate`` a second. Without ``--cred`` every query is unsigned; with a PC's public credential
(``keys/pc1/cred``, which any copy of a PC's directory holds) every other query is an envelope
under that credential with a random incarnation and a random signature (what the issue's
attack 9 sent, so the guard must refuse it before the Ed25519 check). Prints ``ready``, then
one JSON line of counts at the end. Stops early on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Sequence

import zenoh

from teop_hw.security import ALG_ED25519, MAGIC

BODY = b'{"v":1,"robot":"R1","state":null,"resident":null,"in_pool":true}'


def forged(cred: bytes) -> bytes:
    """An envelope under ``cred``: fresh incarnation and timestamp, a signature of random bytes."""
    head = (MAGIC + bytes([ALG_ED25519]) + len(cred).to_bytes(2, "big") + cred + os.urandom(8)
            + (1).to_bytes(8, "big") + int(time.time() * 1000).to_bytes(8, "big"))
    return head + os.urandom(64) + BODY


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="flood")
    ap.add_argument("--connect", required=True)
    ap.add_argument("--key", required=True)
    ap.add_argument("--seconds", type=float, required=True)
    ap.add_argument("--max", type=int, required=True)
    ap.add_argument("--rate", type=float, default=12_000.0)
    ap.add_argument("--cred", type=Path)
    args = ap.parse_args(argv)
    cred = args.cred.read_bytes() if args.cred else None
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([args.connect]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(cfg)
    counts = {"sent": 0, "unsigned": 0, "forged": 0, "ok": 0, "refused": 0, "timeout": 0}
    lock = threading.Lock()
    ended = threading.Condition(lock)
    done = [0]  # queries Zenoh has finished (replied or timed out)

    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            what = "ok"
        else:  # a guard's refusal is marked "teop:"; anything else is Zenoh's own "Timeout"
            what = "refused" if reply.err.payload.to_bytes().startswith(b"teop:") else "timeout"
        with lock:
            counts[what] += 1

    def on_done() -> None:
        with ended:
            done[0] += 1
            ended.notify_all()

    handler = zenoh.handlers.Callback(on_reply, on_done, indirect=False)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print("ready", flush=True)
    t0 = time.monotonic()
    try:
        while not stop.is_set() and counts["sent"] < args.max:
            elapsed = time.monotonic() - t0
            if elapsed >= args.seconds:
                break
            if counts["sent"] > args.rate * elapsed:  # paced: the flood's rate, not this machine's
                time.sleep(0.002)  # the pacing is the behaviour: the flood's rate, not this machine's
                continue
            for _ in range(100):
                signed = cred is not None and counts["sent"] % 2 == 1
                payload = forged(cred) if signed and cred is not None else BODY
                session.get(args.key, handler, payload=payload, timeout=1.0)
                counts["sent"] += 1
                counts["forged" if signed else "unsigned"] += 1
        seconds = time.monotonic() - t0
        with ended:  # the last replies land: every query ends within its 1 s timeout
            ended.wait_for(lambda: done[0] >= counts["sent"], timeout=5.0)
    finally:
        session.close()
    with lock:
        print(json.dumps(dict(counts, seconds=round(seconds, 2))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
