"""A dead-man's switch for ``pgflow fly``: a process of its own that lands the Tellos when fly stops.

A Tello keeps flying its last rc sticks until it has had no command for 15 s
(its idle auto-land), so a ground station killed mid-flight (SIGKILL, a crash
of the interpreter, the OOM killer) would leave every drone drifting on old
sticks for 15 s: the issue-13 rehearsal saw them leave a 9 m arena by 1.9 m.
fly therefore starts this process before take-off (:class:`DeadMan`) and
keeps it fed from the loop:

* fly holds the write end of a pipe to the switch's stdin.  However fly
  ends, its kernel closes that pipe, so the switch reads end-of-file the
  moment fly is gone: no clock, no guess.
* Once the loop runs fly writes a byte every tick.  More than ``silence_s``
  without one (the loop frozen: a stuck call, a debugger, a swap storm) counts
  as fly gone too.  During take-off (a blocking call, no ticks) only the pipe
  is watched.
* fly's own ending writes ``x``: the switch exits and sends nothing.

When fly is gone the switch sends, from a socket of its own, ``rc 0 0 0 0``
(hover: the sticks centred) and then ``land`` to every Tello, each a few
times over a fraction of a second against packet loss (``land`` to a drone
already landing or landed is answered ``error`` and changes nothing), and
exits.  It starts a session of its own, so the terminal's Ctrl-C and hang-up
reach fly (which lands the drones itself) and never the switch.

What it cannot do: it flies no drone off a roof (the landing is straight
down, with no mocap to guide it); it cannot help when the ground station
loses power or its Wi-Fi (nothing here runs or reaches the drones: each
Tello lands on its own 15 s after its last command).

Run as ``python -m pgflow_cli.deadman SILENCE_S IP:PORT ...``; it prints
``armed`` once it watches.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import time
from typing import Sequence

SILENCE_S = 1.0          # the loop is presumed dead after this long without a tick (40 Hz: 40 ticks)
REPEATS = 3              # each command is sent this many times
REPEAT_GAP_S = 0.05      # between the repeats
START_TIMEOUT_S = 10.0   # fly refuses to take off if the switch does not say "armed" by then
BEAT, DISARM = b".", b"x"


class DeadManError(RuntimeError):
    """The switch could not be started: fly does not take off without it."""


def stop_drones(targets: Sequence[tuple[str, int]], repeats: int = REPEATS, gap_s: float = REPEAT_GAP_S) -> int:
    """Send ``rc 0 0 0 0`` then ``land`` to every (ip, port), ``repeats`` times each; datagrams sent."""
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for command in (b"rc 0 0 0 0", b"land"):
            for _ in range(repeats):
                for target in targets:
                    try:
                        sock.sendto(command, target)
                        sent += 1
                    except OSError:        # a drone unreachable now: the others still get theirs
                        pass
                time.sleep(gap_s)
    return sent


def watch(fd: int, silence_s: float) -> str:
    """Read beats from ``fd`` until fly is gone (the reason) or disarms the switch (``""``)."""
    beating = False
    last = time.monotonic()
    while True:
        wait = max(0.0, last + silence_s - time.monotonic()) if beating else None
        readable, _, _ = select.select([fd], [], [], wait)
        if not readable:
            return f"no tick from fly for {silence_s:g} s"
        data = os.read(fd, 4096)
        if not data:
            return "fly exited"
        if DISARM in data:
            return ""
        beating, last = True, time.monotonic()


def main(argv: Sequence[str]) -> int:
    """The switch's process: ``SILENCE_S IP:PORT ...``; exit 0 disarmed, 1 after landing the drones."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # fly answers Ctrl-C; the switch answers fly's death
    silence_s = float(argv[0])
    targets = [(ip, int(port)) for ip, port in (item.rsplit(":", 1) for item in argv[1:])]
    print("armed", flush=True)
    reason = watch(sys.stdin.fileno(), silence_s)
    if not reason:
        return 0
    stop_drones(targets)
    print(f"landed {len(targets)} drones: {reason}", file=sys.stderr, flush=True)
    return 1


class DeadMan:
    """fly's side of the switch: start it, feed it every tick, disarm it when fly ends on its own."""

    def __init__(self, targets: Sequence[tuple[str, int]], silence_s: float = SILENCE_S):
        self.targets = [(str(ip), int(port)) for ip, port in targets]
        self.silence_s = float(silence_s)
        self.process: subprocess.Popen | None = None

    def start(self) -> DeadMan:
        """Start the switch and wait until it watches (:class:`DeadManError` if it does not)."""
        command = [sys.executable, "-m", "pgflow_cli.deadman", repr(self.silence_s),
                   *(f"{ip}:{port}" for ip, port in self.targets)]
        try:
            self.process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0,
                                            start_new_session=True)
        except OSError as exc:
            raise DeadManError(f"cannot start the dead-man's switch: {exc}") from exc
        ready, _, _ = select.select([self.process.stdout], [], [], START_TIMEOUT_S)
        if not ready or self.process.stdout.readline().strip() != b"armed":
            self.process.kill()
            raise DeadManError(f"the dead-man's switch did not start within {START_TIMEOUT_S:g} s")
        self.process.stdout.close()
        os.set_blocking(self.process.stdin.fileno(), False)     # a beat never blocks the loop
        return self

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    def beat(self, t: float = 0.0) -> None:
        """One tick of fly's loop (an ``on_tick`` callback; ``t`` unused)."""
        self._write(BEAT)

    def disarm(self) -> None:
        """fly ends on its own terms: the switch exits without a word to the drones."""
        if self.process is None:
            return
        self._write(DISARM)
        try:
            self.process.stdin.close()
        except OSError:
            pass
        try:
            self.process.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self.process.kill()
        self.process = None

    def _write(self, data: bytes) -> None:
        if self.process is None:
            return
        try:
            self.process.stdin.write(data)
        except OSError:         # the switch is gone (killed by hand) or stopped: fly flies on, landing itself as ever
            pass

    def __enter__(self) -> DeadMan:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.disarm()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
