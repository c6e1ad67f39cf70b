"""NatNet text requests (NAT_REQUEST carrying a command string) and what a Motive-like server answers.

A client such as OptiTrack's sample sends ``"Bitstream,4.1"``, ``"FrameRate"``,
``"TimelineStop"``, ... as the NUL-terminated payload of a REQUEST; Motive
answers with a RESPONSE.  The SDK documents the commands and what each returns
(a float, an int or nothing), so the answers here follow that table:

* a query (``UnitsToMillimeters``, ``FrameRate``: float32; ``CurrentMode``: int32,
  0 live, 1 recording, 2 edit) answers its value;
* a command answers an int32 result code, NatNet's ``ErrorCode``: 0 done,
  :data:`INVALID_ARGUMENT` (e.g. a NatNet version the server cannot stream),
  :data:`INVALID_OPERATION` (a take-playback command: a live-only server has no takes);
* a string that is no command of the table answers UNRECOGNIZED_REQUEST.

:func:`answer_request` is pure: it returns the reply packet and what the
server should change (the bitstream version, the recording flag).
"""

from __future__ import annotations

from dataclasses import dataclass

from .encode import encode_packet, encode_request, encoder_version
from .messages import MessageId, NatNetVersion
from .wire import F32, I32

#: NatNet ErrorCode values a command answers.
OK = 0
INVALID_ARGUMENT = 5
INVALID_OPERATION = 6
#: CurrentMode's answers.
MODE_LIVE, MODE_RECORDING = 0, 1
#: Motive streams metres: one unit is this many millimetres.
_MILLIMETRES_PER_UNIT = 1000.0
#: Commands that only act on a recorded take: refused by a server that only streams live.
_TAKE_COMMANDS = frozenset(c.lower() for c in (
    "EditMode", "SetPlaybackTakeName", "SetPlaybackStartFrame", "SetPlaybackStopFrame",
    "SetPlaybackCurrentFrame", "SetPlaybackLooping"))
#: Commands that name something and change nothing streamed: accepted when given their argument.
_NAMING_COMMANDS = frozenset(c.lower() for c in ("SetRecordTakeName", "SetCurrentSession"))


@dataclass(frozen=True)
class CommandAnswer:
    """The reply to one text request and the change it asks of the server (None: no change)."""

    reply: bytes
    bitstream: NatNetVersion | None = None
    recording: bool | None = None


def request_text(payload: bytes) -> str:
    """The command string of a REQUEST payload (up to its NUL; undecodable bytes replaced)."""
    return bytes(payload).split(b"\0", 1)[0].decode("utf-8", "replace").strip()


def encode_text_request(command: str) -> bytes:
    """A REQUEST packet carrying ``command`` (NUL-terminated), as the SDK's SendMessageAndWait sends it."""
    return encode_packet(MessageId.REQUEST, command.encode("utf-8") + b"\0")


def _result(code: int) -> bytes:
    return encode_packet(MessageId.RESPONSE, I32.pack(code))


def parse_bitstream(argument: str) -> NatNetVersion | None:
    """``"4.1"`` (or ``"4.1.0.0"``) -> (4, 1) when an encoder exists for it, else None."""
    try:
        return encoder_version([int(part) for part in argument.split(".")][:2])
    except (ValueError, IndexError):
        return None


def answer_request(payload: bytes, *, rate_hz: float, recording: bool) -> CommandAnswer:
    """What a live-streaming Motive-like server answers to the REQUEST ``payload``."""
    name, _, argument = request_text(payload).partition(",")
    command, argument = name.strip().lower(), argument.strip()
    if command == "bitstream":
        version = parse_bitstream(argument)
        return CommandAnswer(_result(INVALID_ARGUMENT)) if version is None else CommandAnswer(_result(OK), version)
    if command == "unitstomillimeters":
        return CommandAnswer(encode_packet(MessageId.RESPONSE, F32.pack(_MILLIMETRES_PER_UNIT)))
    if command == "framerate":
        return CommandAnswer(encode_packet(MessageId.RESPONSE, F32.pack(rate_hz)))
    if command == "currentmode":
        return CommandAnswer(_result(MODE_RECORDING if recording else MODE_LIVE))
    if command in ("startrecording", "stoprecording"):
        return CommandAnswer(_result(OK), recording=command == "startrecording")
    if command in ("livemode", "timelineplay", "timelinestop"):   # live already; no timeline to start or stop
        return CommandAnswer(_result(OK))
    if command in _TAKE_COMMANDS:
        return CommandAnswer(_result(INVALID_OPERATION))
    if command in _NAMING_COMMANDS:
        return CommandAnswer(_result(OK if argument else INVALID_ARGUMENT))
    return CommandAnswer(encode_request(MessageId.UNRECOGNIZED_REQUEST))
