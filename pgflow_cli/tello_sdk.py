"""The Tello SDK 2.0 text commands as data: which words exist, what arguments they take, in what ranges.

:func:`parse_command` turns one datagram's text into a :class:`SdkCommand`
or raises :class:`SdkError` saying why it is refused (unknown word, wrong
count, not a plain integer, out of range), so a drone stand-in never acts
on a value the SDK does not allow.  Ranges are those of the SDK 2.0 user
guide; the read commands are the ones djitellopy asks (``query_*``).
Distances are cm, speeds cm/s, angles degrees.  Pure: no sockets, no clock.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

TELLO_COMMAND_PORT = 8889   # Tello SDK: the drone listens for commands here
TELLO_STATE_PORT = 8890     # Tello SDK: state goes to this port of the client until `port` changes it

#: an integer argument as the SDK writes them: optional sign, at most 5 digits (no exponent, no 1e23)
_INTEGER = re.compile(r"[+-]?\d{1,5}")
#: longest argument list any command takes (``curve``: 7 numbers and a mission pad)
_MAX_ARGS = 8

_MOVE_CM = (20, 500)
_XYZ_CM = (-500, 500)
_RC = (-100, 100)
_PORT = (1, 65535)

#: word -> one spec per argument: an inclusive (low, high) integer range or a tuple of allowed words
COMMANDS: dict[str, tuple] = {
    "command": (), "takeoff": (), "land": (), "emergency": (), "stop": (), "keepalive": (),
    "streamon": (), "streamoff": (), "mon": (), "moff": (),
    "up": (_MOVE_CM,), "down": (_MOVE_CM,), "left": (_MOVE_CM,), "right": (_MOVE_CM,),
    "forward": (_MOVE_CM,), "back": (_MOVE_CM,),
    "cw": ((1, 360),), "ccw": ((1, 360),),
    "flip": (("l", "r", "f", "b"),),
    "go": (_XYZ_CM, _XYZ_CM, _XYZ_CM, (10, 100)),
    "speed": ((10, 100),),
    "rc": (_RC, _RC, _RC, _RC),
    "port": (_PORT, _PORT),
    "mdirection": ((0, 2),),
}
#: the read commands (answered with a value, never "ok"): djitellopy's query_* methods
READS = ("battery?", "speed?", "time?", "height?", "temp?", "attitude?", "baro?", "tof?", "wifi?", "sdk?", "sn?")
#: commands that move the drone by a set amount and answer "ok" when it gets there
MOVES = ("up", "down", "left", "right", "forward", "back", "cw", "ccw", "go", "flip")


class SdkError(ValueError):
    """A datagram the SDK refuses; ``str()`` says why in one line; ``word``: its command word, None if unknown."""

    def __init__(self, reason: str, word: str | None):
        super().__init__(reason)
        self.word = word


@dataclass(frozen=True)
class SdkCommand:
    """One parsed command: its lower-case word and its arguments (ints, or words for ``flip``)."""

    word: str
    args: tuple


def parse_command(text: str) -> SdkCommand:
    """``"forward 50"`` -> SdkCommand("forward", (50,)); raises :class:`SdkError` for anything the SDK refuses."""
    words = text.split()
    if not words:
        raise SdkError("empty command", None)
    word = words[0].lower()
    if word in READS:
        if len(words) > 1:
            raise SdkError(f"{word} takes no arguments", word)
        return SdkCommand(word, ())
    spec = COMMANDS.get(word)
    if spec is None:
        shown = "".join(c if c.isprintable() and c.isascii() else "?" for c in " ".join(words)[:64])
        raise SdkError(f"unknown command: {shown}", None)
    args = words[1:]
    if len(args) != len(spec) or len(args) > _MAX_ARGS:
        raise SdkError(f"{word} takes {len(spec)} argument{'s' if len(spec) != 1 else ''}, got {len(args)}", word)
    values: list = []
    for k, (arg, allowed) in enumerate(zip(args, spec)):
        if isinstance(allowed[0], str):
            if arg.lower() not in allowed:
                raise SdkError(f"{word} argument {k + 1}: expected one of {', '.join(allowed)}", word)
            values.append(arg.lower())
            continue
        if not _INTEGER.fullmatch(arg):
            raise SdkError(f"{word} argument {k + 1}: {arg[:16]!r} is not an integer", word)
        value = int(arg)
        if not allowed[0] <= value <= allowed[1]:
            raise SdkError(f"{word} argument {k + 1}: {value} is outside {allowed[0]}..{allowed[1]}", word)
        values.append(value)
    if word == "go" and all(-20 <= v <= 20 for v in values[:3]):
        raise SdkError("go: x, y and z may not all lie within -20..20 cm", word)
    return SdkCommand(word, tuple(values))
