"""NatNet (OptiTrack Motive) wire protocol, a Motive-like server and a client.

Our own implementation of the NatNet 3.x / 4.x UDP protocol, written from the
layout rules of the NatNet SDK samples and checked byte for byte against
packets captured from a real Motive 2.1 / NatNet 3.0 system.

Every packet is ``message id (u16) | payload size (u16) | payload``, all little
endian.  The payload layout of FRAMEOFDATA and MODELDEF depends on the NatNet
version (major, minor) the server streams, which a client learns from the
SERVERINFO answer to its CONNECT:

* 3.x: rigid bodies carry id, position, quaternion (qx, qy, qz, qw), mean
  marker error and a params word whose bit 0 means "tracking valid"; labelled
  markers carry a residual; the frame suffix carries three host-clock stamps.
* 4.0: rigid-body descriptions name their markers.
* 4.1: every FRAMEOFDATA section count is followed by an i32 byte count of
  that section, an assets section follows the skeletons, the suffix carries a
  precision timestamp, and each MODELDEF description is preceded by its type
  and its byte count.
* 4.2: rigid-body descriptions carry an orientation offset quaternion.

Layers, pure first:

* decoders (:func:`decode_message` and the per-message functions) turn bytes
  into frozen dataclasses and raise only :class:`NatNetDecodeError`; every
  count is checked against the bytes left, so no input can make them loop
  long or allocate much;
* encoders (:func:`encode_frame_of_data`, ...) are their exact inverses, used
  by :class:`MotiveServer` and the round-trip tests;
* :func:`motive_to_enu` / :func:`enu_to_motive` / :func:`yaw_from_quaternion`
  convert frames (vectorised numpy);
* :class:`MotiveServer` impersonates Motive on the addresses it is given;
* :class:`NatNetClient` receives unicast or multicast frames in a thread and
  keeps the latest ENU pose of every rigid body.
"""

from __future__ import annotations

import collections
import enum
import logging
import math
import selectors
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Callable, Iterable, Mapping, Sequence, Union

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from pgflow_cli.scenario import Mocap

log = logging.getLogger(__name__)

__all__ = [
    "Asset", "AssetDescription", "AnalogData", "CameraDescription", "ClientStats", "ConnectRequest",
    "DescriptorType", "DeviceDescription", "EchoRequest", "EchoResponse", "ForcePlateDescription",
    "FrameOfData", "LabeledMarker", "MarkerDescription", "MarkerSet", "MarkerSetDescription", "MessageId",
    "ModelDefinitions", "MotiveServer", "NatNetClient", "NatNetDecodeError", "RawMessage", "RigidBody",
    "RigidBodyDescription", "RigidBodyPose", "ServerInfo", "Skeleton", "SkeletonDescription",
    "decode_frame_of_data", "decode_header", "decode_message", "decode_model_definitions",
    "decode_server_info", "encode_connect", "encode_echo_request", "encode_echo_response",
    "encode_frame_of_data", "encode_model_definitions", "encode_packet", "encode_request",
    "encode_server_info", "enu_to_motive", "motive_to_enu", "yaw_from_quaternion",
]

# ----------------------------------------------------------------------------- constants


class MessageId(enum.IntEnum):
    """NatNet message ids (the u16 that starts every packet)."""

    CONNECT = 0
    SERVERINFO = 1
    REQUEST = 2
    RESPONSE = 3
    REQUEST_MODELDEF = 4
    MODELDEF = 5
    REQUEST_FRAMEOFDATA = 6
    FRAMEOFDATA = 7
    MESSAGESTRING = 8
    DISCONNECT = 9
    KEEPALIVE = 10
    DISCONNECTBYTIMEOUT = 11
    ECHOREQUEST = 12
    ECHORESPONSE = 13
    DISCOVERY = 14
    UNRECOGNIZED_REQUEST = 100


class DescriptorType(enum.IntEnum):
    """Type tags of the data descriptions inside MODELDEF."""

    MARKER_SET = 0
    RIGID_BODY = 1
    SKELETON = 2
    FORCE_PLATE = 3
    DEVICE = 4
    CAMERA = 5
    ASSET = 6


DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
DEFAULT_MULTICAST_GROUP = "239.255.42.99"

#: Fixed width of the sender-name field in CONNECT and SERVERINFO (NatNet MAX_NAMELENGTH).
NAME_FIELD_BYTES = 256
#: The payload size is a u16, so no NatNet packet payload can exceed this.
MAX_PAYLOAD_BYTES = 0xFFFF
#: Bit 0 of a rigid body's params word: Motive tracked the body in this frame.
RIGID_BODY_TRACKING_VALID = 0x01
#: Bits of a frame's params word.
FRAME_IS_RECORDING = 0x01
FRAME_TRACKED_MODELS_CHANGED = 0x02
#: Bits of a labelled marker's params word.
MARKER_OCCLUDED = 0x01
MARKER_POINT_CLOUD_SOLVED = 0x02
MARKER_MODEL_SOLVED = 0x04

NatNetVersion = tuple[int, int]
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

_I32 = struct.Struct("<i")
_U16 = struct.Struct("<H")
_U64 = struct.Struct("<Q")
_F32 = struct.Struct("<f")
_HEADER = struct.Struct("<HH")
_VEC3 = struct.Struct("<3f")
_QUAT = struct.Struct("<4f")
_VERSION4 = struct.Struct("<4B")
#: Frame rigid body / asset rigid body: id, x, y, z, qx, qy, qz, qw, mean error, params.
_RIGID_BODY = struct.Struct("<i3f4ffH")
#: Labelled marker / asset marker: id, x, y, z, size, params, residual.
_LABELED_MARKER = struct.Struct("<i3ffHf")
#: Frame suffix, 3.0 and 4.0: timecode, subframe, timestamp, 3 host stamps, params.
_SUFFIX_3 = struct.Struct("<IIdQQQH")
#: Frame suffix, 4.1 and later: the same with the precision timestamp before params.
_SUFFIX_41 = struct.Struct("<IIdQQQIIH")
_ID_PARENT_OFFSET = struct.Struct("<ii3f")
_MARKER_DESCRIPTION_TAIL = struct.Struct("<i3ffH")
_SERVER_CLOCK = struct.Struct("<Q")
_CONNECTION_INFO = struct.Struct("<HB4s")
_FORCE_PLATE_GEOMETRY = struct.Struct("<2f3f144f12f")
_TWO_I32 = struct.Struct("<ii")
_THREE_I32 = struct.Struct("<iii")
#: 4-byte frame trailer the SDK calls the "end of data tag" (always 0).
_END_OF_DATA = _I32

# Smallest encodings, used to bound counts against the bytes left.
_MIN_MARKER_SET = 1 + 4            # empty name + marker count
_MIN_SKELETON = 4 + 4              # id + rigid body count
_MIN_ASSET = 4 + 4 + 4             # id + rigid body count + marker count
_MIN_ANALOG = 4 + 4                # id + channel count
_MIN_CHANNEL = 4                   # frame count
_MIN_DESCRIPTION = 4               # type tag
_MIN_CSTRING = 1


class NatNetDecodeError(ValueError):
    """A NatNet packet is malformed, truncated, or of an unsupported version."""


# ----------------------------------------------------------------------------- decoded data


@dataclass(frozen=True, slots=True)
class MarkerSet:
    """A named marker set in a frame: positions (n, 3) in Motive metres."""

    name: str
    positions: tuple[Vec3, ...]


@dataclass(frozen=True, slots=True)
class RigidBody:
    """One rigid body in a frame (Motive frame, metres; quaternion (qx, qy, qz, qw))."""

    id: int
    position: Vec3
    quaternion: Quat
    mean_error: float = 0.0
    params: int = 0

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & RIGID_BODY_TRACKING_VALID)


@dataclass(frozen=True, slots=True)
class Skeleton:
    id: int
    rigid_bodies: tuple[RigidBody, ...]


@dataclass(frozen=True, slots=True)
class LabeledMarker:
    """A labelled marker; ``id`` packs the model id (high 16 bits) and marker id (low 16)."""

    id: int
    position: Vec3
    size: float
    params: int = 0
    residual: float = 0.0

    @property
    def model_id(self) -> int:
        return (self.id >> 16) & 0xFFFF

    @property
    def marker_id(self) -> int:
        return self.id & 0xFFFF

    @property
    def occluded(self) -> bool:
        return bool(self.params & MARKER_OCCLUDED)

    @property
    def point_cloud_solved(self) -> bool:
        return bool(self.params & MARKER_POINT_CLOUD_SOLVED)

    @property
    def model_solved(self) -> bool:
        return bool(self.params & MARKER_MODEL_SOLVED)


@dataclass(frozen=True, slots=True)
class Asset:
    """A NatNet 4.1 asset (e.g. a trained markerset): its rigid bodies and markers."""

    id: int
    rigid_bodies: tuple[RigidBody, ...]
    markers: tuple[LabeledMarker, ...]


@dataclass(frozen=True, slots=True)
class AnalogData:
    """A force plate or device: ``channels[c]`` holds that channel's samples in this frame."""

    id: int
    channels: tuple[tuple[float, ...], ...]


@dataclass(frozen=True, slots=True)
class FrameOfData:
    """One FRAMEOFDATA.  Positions in Motive's frame, metres; stamps in host clock ticks."""

    frame_number: int
    marker_sets: tuple[MarkerSet, ...] = ()
    unlabeled_markers: tuple[Vec3, ...] = ()
    rigid_bodies: tuple[RigidBody, ...] = ()
    skeletons: tuple[Skeleton, ...] = ()
    assets: tuple[Asset, ...] = ()
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogData, ...] = ()
    devices: tuple[AnalogData, ...] = ()
    timecode: int = 0
    timecode_subframe: int = 0
    timestamp: float = 0.0
    camera_mid_exposure_ticks: int = 0
    camera_data_received_ticks: int = 0
    transmit_ticks: int = 0
    precision_timestamp_secs: int = 0
    precision_timestamp_frac_secs: int = 0
    params: int = 0

    @property
    def is_recording(self) -> bool:
        return bool(self.params & FRAME_IS_RECORDING)

    @property
    def tracked_models_changed(self) -> bool:
        return bool(self.params & FRAME_TRACKED_MODELS_CHANGED)


@dataclass(frozen=True, slots=True)
class ServerInfo:
    """SERVERINFO: who streams, which NatNet version, and (when sent) how."""

    app_name: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_frequency_hz: int | None = None
    data_port: int | None = None
    multicast: bool | None = None
    multicast_group: str | None = None

    @property
    def version(self) -> NatNetVersion:
        """(major, minor) of the NatNet stream, the key every frame decoder needs."""
        return self.natnet_version[0], self.natnet_version[1]


@dataclass(frozen=True, slots=True)
class ConnectRequest:
    """CONNECT (or DISCOVERY) from a client: its name and the versions it announces."""

    client_name: str
    client_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    discovery: bool = False


@dataclass(frozen=True, slots=True)
class EchoRequest:
    client_ticks: int


@dataclass(frozen=True, slots=True)
class EchoResponse:
    client_ticks: int
    server_ticks: int


@dataclass(frozen=True, slots=True)
class RawMessage:
    """Any other message: its id and undecoded payload."""

    message_id: int
    payload: bytes


@dataclass(frozen=True, slots=True)
class MarkerSetDescription:
    name: str
    marker_names: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class RigidBodyDescription:
    """A rigid body's definition: markers (n, 3) in the body frame, metres.

    ``marker_names`` is sent from NatNet 4.0 and ``offset_quaternion`` from 4.2;
    for older versions they are ``()`` and the identity.
    """

    name: str
    id: int
    parent_id: int = -1
    offset: Vec3 = (0.0, 0.0, 0.0)
    offset_quaternion: Quat = (0.0, 0.0, 0.0, 1.0)
    marker_positions: tuple[Vec3, ...] = ()
    marker_labels: tuple[int, ...] = ()
    marker_names: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class SkeletonDescription:
    name: str
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...]


@dataclass(frozen=True, slots=True)
class ForcePlateDescription:
    """Force plate: ``calibration`` is the 12x12 matrix row-major, ``corners`` (4, 3)."""

    id: int
    serial: str
    width: float
    length: float
    origin: Vec3
    calibration: tuple[float, ...]
    corners: tuple[float, ...]
    plate_type: int
    channel_data_type: int
    channel_names: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class DeviceDescription:
    id: int
    name: str
    serial: str
    device_type: int
    channel_data_type: int
    channel_names: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class CameraDescription:
    name: str
    position: Vec3
    quaternion: Quat


@dataclass(frozen=True, slots=True)
class MarkerDescription:
    name: str
    id: int
    position: Vec3
    size: float
    params: int


@dataclass(frozen=True, slots=True)
class AssetDescription:
    name: str
    asset_type: int
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...]
    markers: tuple[MarkerDescription, ...]


Description = Union[MarkerSetDescription, RigidBodyDescription, SkeletonDescription, ForcePlateDescription,
                    DeviceDescription, CameraDescription, AssetDescription]
Message = Union[FrameOfData, "ModelDefinitions", ServerInfo, ConnectRequest, EchoRequest, EchoResponse, RawMessage]

_DESCRIPTOR_OF: dict[type, DescriptorType] = {
    MarkerSetDescription: DescriptorType.MARKER_SET,
    RigidBodyDescription: DescriptorType.RIGID_BODY,
    SkeletonDescription: DescriptorType.SKELETON,
    ForcePlateDescription: DescriptorType.FORCE_PLATE,
    DeviceDescription: DescriptorType.DEVICE,
    CameraDescription: DescriptorType.CAMERA,
    AssetDescription: DescriptorType.ASSET,
}


@dataclass(frozen=True, slots=True)
class ModelDefinitions:
    """MODELDEF: the data descriptions in wire order."""

    descriptions: tuple[Description, ...]

    @property
    def rigid_bodies(self) -> tuple[RigidBodyDescription, ...]:
        return tuple(d for d in self.descriptions if isinstance(d, RigidBodyDescription))

    @property
    def marker_sets(self) -> tuple[MarkerSetDescription, ...]:
        return tuple(d for d in self.descriptions if isinstance(d, MarkerSetDescription))

    def rigid_body_names(self) -> dict[int, str]:
        """Rigid body id -> name, the names a client shows for streamed ids."""
        return {d.id: d.name for d in self.rigid_bodies}


# ----------------------------------------------------------------------------- reading


def _version(version: Sequence[int] | None, what: str) -> NatNetVersion:
    if version is None:
        raise NatNetDecodeError(f"{what}: decoding needs the NatNet version (the client learns it from SERVERINFO)")
    try:
        major, minor = int(version[0]), int(version[1])
    except (TypeError, ValueError, IndexError) as exc:
        raise NatNetDecodeError(f"{what}: NatNet version must be (major, minor), got {version!r}") from exc
    if major not in (3, 4):
        raise NatNetDecodeError(f"{what}: NatNet {major}.{minor} is not supported (3.x and 4.x are)")
    return major, minor


class _Reader:
    """Bounds-checked little-endian cursor over ``data[pos:end]``."""

    __slots__ = ("data", "pos", "end", "context")

    def __init__(self, data: bytes, pos: int, end: int, context: str):
        self.data, self.pos, self.end, self.context = data, pos, end, context

    @property
    def left(self) -> int:
        return self.end - self.pos

    def _truncated(self, what: str, need: int) -> NatNetDecodeError:
        return NatNetDecodeError(
            f"{self.context}: truncated at byte {self.pos} reading {what} (need {need} bytes, {self.left} left)")

    def take(self, fmt: struct.Struct, what: str) -> tuple:
        if self.left < fmt.size:
            raise self._truncated(what, fmt.size)
        values = fmt.unpack_from(self.data, self.pos)
        self.pos += fmt.size
        return values

    def one(self, fmt: struct.Struct, what: str):
        return self.take(fmt, what)[0]

    def records(self, fmt: struct.Struct, n: int, what: str) -> list[tuple]:
        size = fmt.size * n
        if self.left < size:
            raise self._truncated(what, size)
        values = list(fmt.iter_unpack(self.data[self.pos:self.pos + size]))
        self.pos += size
        return values

    def count(self, what: str, min_item_bytes: int) -> int:
        """An i32 count, checked so that its items could fit in the bytes left."""
        n = self.one(_I32, what)
        if n < 0:
            raise NatNetDecodeError(f"{self.context}: negative {what} {n} at byte {self.pos - 4}")
        if n * min_item_bytes > self.left:
            raise NatNetDecodeError(
                f"{self.context}: {what} {n} needs at least {n * min_item_bytes} bytes, only {self.left} left")
        return n

    def cstring(self, what: str) -> str:
        nul = self.data.find(b"\0", self.pos, self.end)
        if nul < 0:
            raise NatNetDecodeError(f"{self.context}: unterminated {what} at byte {self.pos}")
        text = self.data[self.pos:nul].decode("utf-8", "replace")
        self.pos = nul + 1
        return text

    def fixed_string(self, size: int, what: str) -> str:
        if self.left < size:
            raise self._truncated(what, size)
        raw = self.data[self.pos:self.pos + size]
        self.pos += size
        return raw.split(b"\0", 1)[0].decode("utf-8", "replace")

    def section(self, what: str, min_item_bytes: int, byte_counts: bool) -> tuple[int, _Reader]:
        """A section's item count and a reader over its items (its own span when sized)."""
        n = self.count(f"{what} count", min_item_bytes)
        if not byte_counts:
            return n, self
        size = self.one(_I32, f"{what} byte count")
        if size < 0 or size > self.left:
            raise NatNetDecodeError(
                f"{self.context}: {what} byte count {size} does not fit the {self.left} bytes left")
        if n * min_item_bytes > size:
            raise NatNetDecodeError(f"{self.context}: {n} {what} items cannot fit in {size} bytes")
        return n, _Reader(self.data, self.pos, self.pos + size, f"{self.context} {what} section")

    def close_section(self, section: _Reader) -> None:
        """Continue after a sized section, skipping bytes a newer server may append."""
        if section is not self:
            self.pos = section.end


def decode_header(packet: bytes) -> tuple[int, bytes]:
    """Split a packet into (message id, payload), checking the declared payload size."""
    packet = bytes(packet)
    if len(packet) < _HEADER.size:
        raise NatNetDecodeError(f"packet of {len(packet)} bytes is shorter than the 4-byte NatNet header")
    message_id, size = _HEADER.unpack_from(packet)
    if size > len(packet) - _HEADER.size:
        raise NatNetDecodeError(
            f"message {message_id} declares {size} payload bytes but the packet holds {len(packet) - _HEADER.size}")
    return message_id, packet[_HEADER.size:_HEADER.size + size]


def _vec3(values: Sequence[float]) -> Vec3:
    return (values[0], values[1], values[2])


def _rigid_body(record: tuple) -> RigidBody:
    return RigidBody(record[0], record[1:4], record[4:8], record[8], record[9])


def _labeled_marker(record: tuple) -> LabeledMarker:
    return LabeledMarker(record[0], record[1:4], record[4], record[5], record[6])


def _read_rigid_bodies(r: _Reader, n: int, what: str) -> tuple[RigidBody, ...]:
    return tuple(_rigid_body(rec) for rec in r.records(_RIGID_BODY, n, what))


def _read_labeled_markers(r: _Reader, n: int, what: str) -> tuple[LabeledMarker, ...]:
    return tuple(_labeled_marker(rec) for rec in r.records(_LABELED_MARKER, n, what))


def _read_analog(r: _Reader, what: str) -> AnalogData:
    analog_id = r.one(_I32, f"{what} id")
    channels = []
    for _ in range(r.count(f"{what} channel count", _MIN_CHANNEL)):
        n = r.count(f"{what} channel sample count", _F32.size)
        channels.append(tuple(rec[0] for rec in r.records(_F32, n, f"{what} samples")))
    return AnalogData(analog_id, tuple(channels))


def decode_frame_of_data(payload: bytes, version: Sequence[int] | None) -> FrameOfData:
    """Decode a FRAMEOFDATA payload (the bytes after the 4-byte header).

    version : (major, minor) NatNet version the server streams.
    """
    v = _version(version, "FRAMEOFDATA")
    sized = v >= (4, 1)
    payload = bytes(payload)
    r = _Reader(payload, 0, len(payload), f"FRAMEOFDATA (NatNet {v[0]}.{v[1]})")
    frame_number = r.one(_I32, "frame number")

    n, s = r.section("marker set", _MIN_MARKER_SET, sized)
    marker_sets = []
    for _ in range(n):
        name = s.cstring("marker set name")
        count = s.count("marker set marker count", _VEC3.size)
        marker_sets.append(MarkerSet(name, tuple(s.records(_VEC3, count, "marker set positions"))))
    r.close_section(s)

    n, s = r.section("unlabeled marker", _VEC3.size, sized)
    unlabeled = tuple(s.records(_VEC3, n, "unlabeled marker positions"))
    r.close_section(s)

    n, s = r.section("rigid body", _RIGID_BODY.size, sized)
    rigid_bodies = _read_rigid_bodies(s, n, "rigid bodies")
    r.close_section(s)

    n, s = r.section("skeleton", _MIN_SKELETON, sized)
    skeletons = []
    for _ in range(n):
        skeleton_id = s.one(_I32, "skeleton id")
        count = s.count("skeleton rigid body count", _RIGID_BODY.size)
        skeletons.append(Skeleton(skeleton_id, _read_rigid_bodies(s, count, "skeleton rigid bodies")))
    r.close_section(s)

    assets = []
    if sized:
        n, s = r.section("asset", _MIN_ASSET, sized)
        for _ in range(n):
            asset_id = s.one(_I32, "asset id")
            count = s.count("asset rigid body count", _RIGID_BODY.size)
            bodies = _read_rigid_bodies(s, count, "asset rigid bodies")
            count = s.count("asset marker count", _LABELED_MARKER.size)
            assets.append(Asset(asset_id, bodies, _read_labeled_markers(s, count, "asset markers")))
        r.close_section(s)

    n, s = r.section("labeled marker", _LABELED_MARKER.size, sized)
    labeled = _read_labeled_markers(s, n, "labeled markers")
    r.close_section(s)

    n, s = r.section("force plate", _MIN_ANALOG, sized)
    force_plates = tuple(_read_analog(s, "force plate") for _ in range(n))
    r.close_section(s)

    n, s = r.section("device", _MIN_ANALOG, sized)
    devices = tuple(_read_analog(s, "device") for _ in range(n))
    r.close_section(s)

    if sized:
        (timecode, subframe, timestamp, mid, received, transmit,
         precision_secs, precision_frac, params) = r.take(_SUFFIX_41, "frame suffix")
    else:
        timecode, subframe, timestamp, mid, received, transmit, params = r.take(_SUFFIX_3, "frame suffix")
        precision_secs = precision_frac = 0
    # The SDK ends frames with a 4-byte end-of-data tag; tolerate senders that omit it.
    return FrameOfData(
        frame_number=frame_number, marker_sets=tuple(marker_sets), unlabeled_markers=unlabeled,
        rigid_bodies=rigid_bodies, skeletons=tuple(skeletons), assets=tuple(assets), labeled_markers=labeled,
        force_plates=force_plates, devices=devices, timecode=timecode, timecode_subframe=subframe,
        timestamp=timestamp, camera_mid_exposure_ticks=mid, camera_data_received_ticks=received,
        transmit_ticks=transmit, precision_timestamp_secs=precision_secs,
        precision_timestamp_frac_secs=precision_frac, params=params)


def _read_cstrings(r: _Reader, n: int, what: str) -> tuple[str, ...]:
    return tuple(r.cstring(what) for _ in range(n))


def _read_rigid_body_description(r: _Reader, v: NatNetVersion) -> RigidBodyDescription:
    name = r.cstring("rigid body name")
    body_id, parent_id, *offset = r.take(_ID_PARENT_OFFSET, "rigid body id, parent and offset")
    offset_quaternion = r.take(_QUAT, "rigid body offset quaternion") if v >= (4, 2) else (0.0, 0.0, 0.0, 1.0)
    named = v >= (4, 0)
    n = r.count("rigid body marker count", _VEC3.size + _I32.size + (_MIN_CSTRING if named else 0))
    positions = tuple(r.records(_VEC3, n, "rigid body marker positions"))
    labels = tuple(rec[0] for rec in r.records(_I32, n, "rigid body marker labels"))
    names = _read_cstrings(r, n, "rigid body marker name") if named else ()
    return RigidBodyDescription(name, body_id, parent_id, _vec3(offset), offset_quaternion, positions, labels, names)


def _read_marker_set_description(r: _Reader, v: NatNetVersion) -> MarkerSetDescription:
    name = r.cstring("marker set name")
    n = r.count("marker set marker count", _MIN_CSTRING)
    return MarkerSetDescription(name, _read_cstrings(r, n, "marker name"))


def _read_skeleton_description(r: _Reader, v: NatNetVersion) -> SkeletonDescription:
    name = r.cstring("skeleton name")
    skeleton_id = r.one(_I32, "skeleton id")
    n = r.count("skeleton rigid body count", _MIN_CSTRING + _ID_PARENT_OFFSET.size + _I32.size)
    return SkeletonDescription(name, skeleton_id, tuple(_read_rigid_body_description(r, v) for _ in range(n)))


def _read_force_plate_description(r: _Reader, v: NatNetVersion) -> ForcePlateDescription:
    plate_id = r.one(_I32, "force plate id")
    serial = r.cstring("force plate serial")
    geometry = r.take(_FORCE_PLATE_GEOMETRY, "force plate geometry")
    plate_type, data_type = r.take(_TWO_I32, "force plate types")
    n = r.count("force plate channel count", _MIN_CSTRING)
    return ForcePlateDescription(plate_id, serial, geometry[0], geometry[1], _vec3(geometry[2:5]),
                                 tuple(geometry[5:149]), tuple(geometry[149:161]), plate_type, data_type,
                                 _read_cstrings(r, n, "force plate channel name"))


def _read_device_description(r: _Reader, v: NatNetVersion) -> DeviceDescription:
    device_id = r.one(_I32, "device id")
    name = r.cstring("device name")
    serial = r.cstring("device serial")
    device_type, data_type = r.take(_TWO_I32, "device types")
    n = r.count("device channel count", _MIN_CSTRING)
    return DeviceDescription(device_id, name, serial, device_type, data_type,
                             _read_cstrings(r, n, "device channel name"))


def _read_camera_description(r: _Reader, v: NatNetVersion) -> CameraDescription:
    name = r.cstring("camera name")
    return CameraDescription(name, r.take(_VEC3, "camera position"), r.take(_QUAT, "camera orientation"))


def _read_asset_description(r: _Reader, v: NatNetVersion) -> AssetDescription:
    name = r.cstring("asset name")
    asset_type, asset_id = r.take(_TWO_I32, "asset type and id")
    n = r.count("asset rigid body count", _MIN_CSTRING + _ID_PARENT_OFFSET.size + _I32.size)
    bodies = tuple(_read_rigid_body_description(r, v) for _ in range(n))
    n = r.count("asset marker count", _MIN_CSTRING + _MARKER_DESCRIPTION_TAIL.size)
    markers = []
    for _ in range(n):
        marker_name = r.cstring("asset marker name")
        marker_id, *position, size, params = r.take(_MARKER_DESCRIPTION_TAIL, "asset marker")
        markers.append(MarkerDescription(marker_name, marker_id, _vec3(position), size, params))
    return AssetDescription(name, asset_type, asset_id, bodies, tuple(markers))


_DESCRIPTION_READERS: dict[int, Callable[[_Reader, NatNetVersion], Description]] = {
    DescriptorType.MARKER_SET: _read_marker_set_description,
    DescriptorType.RIGID_BODY: _read_rigid_body_description,
    DescriptorType.SKELETON: _read_skeleton_description,
    DescriptorType.FORCE_PLATE: _read_force_plate_description,
    DescriptorType.DEVICE: _read_device_description,
    DescriptorType.CAMERA: _read_camera_description,
    DescriptorType.ASSET: _read_asset_description,
}


def decode_model_definitions(payload: bytes, version: Sequence[int] | None) -> ModelDefinitions:
    """Decode a MODELDEF payload.  From NatNet 4.1 unknown description types are skipped."""
    v = _version(version, "MODELDEF")
    sized = v >= (4, 1)
    payload = bytes(payload)
    r = _Reader(payload, 0, len(payload), f"MODELDEF (NatNet {v[0]}.{v[1]})")
    descriptions = []
    for index in range(r.count("data description count", _MIN_DESCRIPTION)):
        kind = r.one(_I32, f"description {index} type")
        body = r
        if sized:
            size = r.one(_I32, f"description {index} byte count")
            if size < 0 or size > r.left:
                raise NatNetDecodeError(f"{r.context}: description {index} byte count {size} "
                                        f"does not fit the {r.left} bytes left")
            body = _Reader(payload, r.pos, r.pos + size, f"{r.context} description {index}")
        reader = _DESCRIPTION_READERS.get(kind)
        if reader is not None:
            descriptions.append(reader(body, v))
        elif not sized:
            raise NatNetDecodeError(f"{r.context}: unknown data description type {kind} (description {index})")
        else:
            log.debug("MODELDEF: skipping description %d of unknown type %d", index, kind)
        r.close_section(body)
    return ModelDefinitions(tuple(descriptions))


def _ipv4_text(raw: bytes) -> str:
    return ".".join(str(b) for b in raw)


def decode_server_info(payload: bytes) -> ServerInfo:
    """Decode SERVERINFO (same layout in 3.x and 4.x); connection info is optional."""
    payload = bytes(payload)
    r = _Reader(payload, 0, len(payload), "SERVERINFO")
    name = r.fixed_string(NAME_FIELD_BYTES, "application name")
    app_version = r.take(_VERSION4, "application version")
    natnet_version = r.take(_VERSION4, "NatNet version")
    if r.left == 0:
        return ServerInfo(name, app_version, natnet_version)
    clock = r.one(_SERVER_CLOCK, "high-resolution clock frequency")
    if r.left == 0:
        return ServerInfo(name, app_version, natnet_version, clock)
    data_port, multicast, group = r.take(_CONNECTION_INFO, "connection info")
    return ServerInfo(name, app_version, natnet_version, clock, data_port, bool(multicast), _ipv4_text(group))


def _decode_connect(payload: bytes, discovery: bool) -> ConnectRequest:
    # Clients differ (NatNetLib sends 264 bytes, some samples 271): read what is there.
    name_end = min(len(payload), NAME_FIELD_BYTES)
    name = payload[:name_end].split(b"\0", 1)[0].decode("utf-8", "replace")
    versions = payload[NAME_FIELD_BYTES:NAME_FIELD_BYTES + 8]
    client = tuple(versions[:4]) if len(versions) >= 4 else (0, 0, 0, 0)
    natnet = tuple(versions[4:8]) if len(versions) == 8 else (0, 0, 0, 0)
    return ConnectRequest(name, client, natnet, discovery)


def decode_message(packet: bytes, version: Sequence[int] | None = None) -> Message:
    """Decode any NatNet packet (header included) into its dataclass.

    version : (major, minor) NatNet version, needed for FRAMEOFDATA and MODELDEF.
    Messages without a dedicated class come back as :class:`RawMessage`.
    """
    message_id, payload = decode_header(packet)
    if message_id == MessageId.FRAMEOFDATA:
        return decode_frame_of_data(payload, version)
    if message_id == MessageId.MODELDEF:
        return decode_model_definitions(payload, version)
    if message_id == MessageId.SERVERINFO:
        return decode_server_info(payload)
    if message_id in (MessageId.CONNECT, MessageId.DISCOVERY):
        return _decode_connect(payload, discovery=message_id == MessageId.DISCOVERY)
    if message_id == MessageId.ECHOREQUEST:
        return EchoRequest(_Reader(payload, 0, len(payload), "ECHOREQUEST").one(_U64, "client ticks"))
    if message_id == MessageId.ECHORESPONSE:
        r = _Reader(payload, 0, len(payload), "ECHORESPONSE")
        return EchoResponse(r.one(_U64, "client ticks"), r.one(_U64, "server ticks"))
    return RawMessage(message_id, payload)


# ----------------------------------------------------------------------------- writing


def encode_packet(message_id: int, payload: bytes) -> bytes:
    """Prefix a payload with its NatNet header."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ValueError(f"NatNet payload of {len(payload)} bytes exceeds the u16 size field ({MAX_PAYLOAD_BYTES})")
    return _HEADER.pack(int(message_id), len(payload)) + payload


def _encoder_version(version: Sequence[int]) -> NatNetVersion:
    try:
        return _version(version, "encoder")
    except NatNetDecodeError as exc:
        raise ValueError(str(exc)) from None


def _cstring(text: str) -> bytes:
    raw = text.encode("utf-8")
    if b"\0" in raw:
        raise ValueError(f"NatNet strings cannot contain NUL: {text!r}")
    return raw + b"\0"


def _fixed_string(text: str, size: int) -> bytes:
    raw = _cstring(text)
    if len(raw) > size:
        raise ValueError(f"{text!r} does not fit NatNet's {size}-byte name field")
    return raw.ljust(size, b"\0")


def _section(parts: list[bytes], count: int, items: bytes, sized: bool) -> None:
    parts.append(_I32.pack(count))
    if sized:
        parts.append(_I32.pack(len(items)))
    parts.append(items)


def _pack_rigid_bodies(bodies: Iterable[RigidBody]) -> bytes:
    return b"".join(_RIGID_BODY.pack(b.id, *b.position, *b.quaternion, b.mean_error, b.params) for b in bodies)


def _pack_labeled_markers(markers: Iterable[LabeledMarker]) -> bytes:
    return b"".join(_LABELED_MARKER.pack(m.id, *m.position, m.size, m.params, m.residual) for m in markers)


def _pack_analog(sources: Iterable[AnalogData]) -> bytes:
    parts = []
    for source in sources:
        parts.append(_TWO_I32.pack(source.id, len(source.channels)))
        for channel in source.channels:
            parts.append(_I32.pack(len(channel)) + struct.pack(f"<{len(channel)}f", *channel))
    return b"".join(parts)


def encode_frame_of_data(frame: FrameOfData, version: Sequence[int]) -> bytes:
    """Encode a FRAMEOFDATA packet (header included) in the given NatNet layout.

    Raises ValueError if the frame holds data that layout cannot carry
    (assets or a precision timestamp before 4.1).
    """
    v = _encoder_version(version)
    sized = v >= (4, 1)
    if not sized and (frame.assets or frame.precision_timestamp_secs or frame.precision_timestamp_frac_secs):
        raise ValueError(f"NatNet {v[0]}.{v[1]} frames cannot carry assets or a precision timestamp (4.1 can)")
    parts = [_I32.pack(frame.frame_number)]
    _section(parts, len(frame.marker_sets), b"".join(
        _cstring(ms.name) + _I32.pack(len(ms.positions)) + b"".join(_VEC3.pack(*p) for p in ms.positions)
        for ms in frame.marker_sets), sized)
    _section(parts, len(frame.unlabeled_markers),
             b"".join(_VEC3.pack(*p) for p in frame.unlabeled_markers), sized)
    _section(parts, len(frame.rigid_bodies), _pack_rigid_bodies(frame.rigid_bodies), sized)
    _section(parts, len(frame.skeletons), b"".join(
        _TWO_I32.pack(sk.id, len(sk.rigid_bodies)) + _pack_rigid_bodies(sk.rigid_bodies)
        for sk in frame.skeletons), sized)
    if sized:
        _section(parts, len(frame.assets), b"".join(
            _TWO_I32.pack(a.id, len(a.rigid_bodies)) + _pack_rigid_bodies(a.rigid_bodies)
            + _I32.pack(len(a.markers)) + _pack_labeled_markers(a.markers) for a in frame.assets), sized)
    _section(parts, len(frame.labeled_markers), _pack_labeled_markers(frame.labeled_markers), sized)
    _section(parts, len(frame.force_plates), _pack_analog(frame.force_plates), sized)
    _section(parts, len(frame.devices), _pack_analog(frame.devices), sized)
    stamps = (frame.timecode, frame.timecode_subframe, frame.timestamp, frame.camera_mid_exposure_ticks,
              frame.camera_data_received_ticks, frame.transmit_ticks)
    if sized:
        parts.append(_SUFFIX_41.pack(*stamps, frame.precision_timestamp_secs,
                                     frame.precision_timestamp_frac_secs, frame.params))
    else:
        parts.append(_SUFFIX_3.pack(*stamps, frame.params))
    parts.append(_END_OF_DATA.pack(0))
    return encode_packet(MessageId.FRAMEOFDATA, b"".join(parts))


def _pack_cstrings(names: Iterable[str]) -> bytes:
    return b"".join(_cstring(n) for n in names)


def _pack_rigid_body_description(d: RigidBodyDescription, v: NatNetVersion) -> bytes:
    n = len(d.marker_positions)
    if len(d.marker_labels) != n:
        raise ValueError(f"rigid body {d.name!r}: {n} marker positions but {len(d.marker_labels)} labels")
    if v >= (4, 0) and len(d.marker_names) != n:
        raise ValueError(f"rigid body {d.name!r}: NatNet {v[0]}.{v[1]} needs one name per marker")
    if v < (4, 0) and d.marker_names:
        raise ValueError(f"rigid body {d.name!r}: NatNet {v[0]}.{v[1]} cannot carry marker names (4.0 can)")
    if v < (4, 2) and tuple(d.offset_quaternion) != (0.0, 0.0, 0.0, 1.0):
        raise ValueError(f"rigid body {d.name!r}: NatNet {v[0]}.{v[1]} cannot carry an offset rotation (4.2 can)")
    parts = [_cstring(d.name), _ID_PARENT_OFFSET.pack(d.id, d.parent_id, *d.offset)]
    if v >= (4, 2):
        parts.append(_QUAT.pack(*d.offset_quaternion))
    parts.append(_I32.pack(n))
    parts.extend(_VEC3.pack(*p) for p in d.marker_positions)
    parts.extend(_I32.pack(label) for label in d.marker_labels)
    if v >= (4, 0):
        parts.append(_pack_cstrings(d.marker_names))
    return b"".join(parts)


def _pack_description(d: Description, v: NatNetVersion) -> bytes:
    if isinstance(d, RigidBodyDescription):
        return _pack_rigid_body_description(d, v)
    if isinstance(d, MarkerSetDescription):
        return _cstring(d.name) + _I32.pack(len(d.marker_names)) + _pack_cstrings(d.marker_names)
    if isinstance(d, SkeletonDescription):
        return (_cstring(d.name) + _TWO_I32.pack(d.id, len(d.rigid_bodies))
                + b"".join(_pack_rigid_body_description(b, v) for b in d.rigid_bodies))
    if isinstance(d, ForcePlateDescription):
        return (_I32.pack(d.id) + _cstring(d.serial)
                + _FORCE_PLATE_GEOMETRY.pack(d.width, d.length, *d.origin, *d.calibration, *d.corners)
                + _THREE_I32.pack(d.plate_type, d.channel_data_type, len(d.channel_names))
                + _pack_cstrings(d.channel_names))
    if isinstance(d, DeviceDescription):
        return (_I32.pack(d.id) + _cstring(d.name) + _cstring(d.serial)
                + _THREE_I32.pack(d.device_type, d.channel_data_type, len(d.channel_names))
                + _pack_cstrings(d.channel_names))
    if isinstance(d, CameraDescription):
        return _cstring(d.name) + _VEC3.pack(*d.position) + _QUAT.pack(*d.quaternion)
    if isinstance(d, AssetDescription):
        return (_cstring(d.name) + _THREE_I32.pack(d.asset_type, d.id, len(d.rigid_bodies))
                + b"".join(_pack_rigid_body_description(b, v) for b in d.rigid_bodies)
                + _I32.pack(len(d.markers))
                + b"".join(_cstring(m.name) + _MARKER_DESCRIPTION_TAIL.pack(m.id, *m.position, m.size, m.params)
                           for m in d.markers))
    raise ValueError(f"not a NatNet data description: {d!r}")


def encode_model_definitions(model: ModelDefinitions, version: Sequence[int]) -> bytes:
    """Encode a MODELDEF packet (header included) in the given NatNet layout."""
    v = _encoder_version(version)
    parts = [_I32.pack(len(model.descriptions))]
    for d in model.descriptions:
        body = _pack_description(d, v)
        parts.append(_I32.pack(_DESCRIPTOR_OF[type(d)]))
        if v >= (4, 1):
            parts.append(_I32.pack(len(body)))
        parts.append(body)
    return encode_packet(MessageId.MODELDEF, b"".join(parts))


def encode_server_info(info: ServerInfo) -> bytes:
    """Encode SERVERINFO; clock and connection info are written when present."""
    parts = [_fixed_string(info.app_name, NAME_FIELD_BYTES), _VERSION4.pack(*info.app_version),
             _VERSION4.pack(*info.natnet_version)]
    if info.clock_frequency_hz is not None:
        parts.append(_SERVER_CLOCK.pack(info.clock_frequency_hz))
        if info.data_port is not None:
            parts.append(_CONNECTION_INFO.pack(info.data_port, bool(info.multicast),
                                               socket.inet_aton(info.multicast_group or "0.0.0.0")))
    return encode_packet(MessageId.SERVERINFO, b"".join(parts))


def encode_connect(client_name: str = "pgflow", client_version: Sequence[int] = (0, 0, 0, 0),
                   natnet_version: Sequence[int] = (0, 0, 0, 0), *, discovery: bool = False) -> bytes:
    """Encode CONNECT (or DISCOVERY) with NatNetLib's sender block (name, versions)."""
    payload = (_fixed_string(client_name, NAME_FIELD_BYTES) + _VERSION4.pack(*client_version)
               + _VERSION4.pack(*natnet_version))
    return encode_packet(MessageId.DISCOVERY if discovery else MessageId.CONNECT, payload)


def encode_request(message_id: int) -> bytes:
    """Encode a request without payload (REQUEST_MODELDEF, KEEPALIVE, DISCONNECT, ...)."""
    return encode_packet(message_id, b"")


def encode_echo_request(client_ticks: int) -> bytes:
    return encode_packet(MessageId.ECHOREQUEST, _U64.pack(client_ticks))


def encode_echo_response(client_ticks: int, server_ticks: int) -> bytes:
    return encode_packet(MessageId.ECHORESPONSE, _U64.pack(client_ticks) + _U64.pack(server_ticks))


# ----------------------------------------------------------------------------- frames


def _check_up_axis(up_axis: str) -> None:
    if up_axis not in ("y", "z"):
        raise ValueError(f"up_axis must be 'y' or 'z', got {up_axis!r}")


def motive_to_enu(positions: ArrayLike, quaternions: ArrayLike, up_axis: str = "y") -> tuple[np.ndarray, np.ndarray]:
    """Motive frame -> ENU.

    positions : (..., 3) metres; quaternions : (..., 4) (qx, qy, qz, qw).
    ``up_axis="y"`` (Motive's default) maps (x, y, z) to (x, -z, y), a +90 deg
    rotation about x; the quaternion's vector part rotates the same way, so a
    body level and facing Motive's +x stays level and faces east.
    ``up_axis="z"`` returns copies.  Returns (positions_enu, quaternions_enu).
    """
    _check_up_axis(up_axis)
    p = np.array(positions, dtype=float)
    q = np.array(quaternions, dtype=float)
    if up_axis == "z":
        return p, q
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1), \
        np.stack([q[..., 0], -q[..., 2], q[..., 1], q[..., 3]], axis=-1)


def enu_to_motive(positions: ArrayLike, quaternions: ArrayLike, up_axis: str = "y") -> tuple[np.ndarray, np.ndarray]:
    """ENU -> Motive frame, the inverse of :func:`motive_to_enu` (same shapes)."""
    _check_up_axis(up_axis)
    p = np.array(positions, dtype=float)
    q = np.array(quaternions, dtype=float)
    if up_axis == "z":
        return p, q
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1), \
        np.stack([q[..., 0], q[..., 2], -q[..., 1], q[..., 3]], axis=-1)


def yaw_from_quaternion(quaternions: ArrayLike) -> np.ndarray:
    """Yaw (rad, about ENU z, counter-clockwise from east) of (..., 4) (qx, qy, qz, qw)."""
    q = np.asarray(quaternions, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# ----------------------------------------------------------------------------- sockets

#: How often blocking loops wake to notice close(), s.
_POLL_S = 0.05
#: Receive buffer asked of the kernel, so bursts at 240 Hz are not dropped, bytes.
_RECEIVE_BUFFER_BYTES = 1 << 20
#: Largest UDP datagram.
_MAX_DATAGRAM = 65535 + 28
#: Log the first decode error and then one in this many.
_DECODE_ERROR_LOG_EVERY = 100
#: Packets handled per socket before the loop looks at its clock again.
_MAX_DRAIN = 256
#: How long close() waits for a thread before giving up on it, s.
_JOIN_TIMEOUT_S = 2.0
#: The server stamps frames with time.perf_counter_ns(), so its clock runs at 1 GHz.
_SERVER_CLOCK_HZ = 1_000_000_000
#: Fastest stream the server accepts (Motive cameras top out well below), Hz.
_MAX_RATE_HZ = 1000.0


def _udp_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RECEIVE_BUFFER_BYTES)
    except OSError:
        log.debug("could not enlarge the UDP receive buffer")
    return sock


def _send(sock: socket.socket, packet: bytes, address: tuple[str, int]) -> bool:
    try:
        sock.sendto(packet, address)
        return True
    except OSError as exc:
        log.debug("sendto %s:%d failed: %s", address[0], address[1], exc)
        return False


# ----------------------------------------------------------------------------- server

PoseSample = tuple[int, "ArrayLike", "ArrayLike", bool]


class MotiveServer:
    """A Motive-like NatNet server for tests and ``pgflow arena``.

    Binds its command socket to ``(address, command_port)`` (0 picks a free
    port), answers CONNECT/DISCOVERY with SERVERINFO, REQUEST_MODELDEF with
    MODELDEF, ECHOREQUEST with ECHORESPONSE, and streams FRAMEOFDATA at
    ``rate_hz`` in the ``natnet_version`` layout, (3, 0) or (4, 1):

    * unicast: to every client endpoint that sent CONNECT or a keep-alive in
      the last ``client_timeout_s``, from the command socket, as Motive does;
    * multicast: to ``(group, data_port)`` out of the interface ``address``
      (a 127.0.0.x address keeps it on loopback).

    poses : called once per frame; returns (id, position (3,), quaternion (4,)
        (qx, qy, qz, qw), tracking_valid) per rigid body, in Motive's frame, m.
    rigid_bodies : id -> name for MODELDEF; by default the ids seen, named rb<id>.
    """

    def __init__(self, address: str, poses: Callable[[], Iterable[PoseSample]], *,
                 rigid_bodies: Mapping[int, str] | None = None, natnet_version: Sequence[int] = (3, 0),
                 command_port: int = DEFAULT_COMMAND_PORT, rate_hz: float = 120.0, multicast: bool = False,
                 group: str = DEFAULT_MULTICAST_GROUP, data_port: int = DEFAULT_DATA_PORT,
                 app_name: str = "Motive", app_version: Sequence[int] | None = None,
                 client_timeout_s: float = 10.0):
        self._version = _encoder_version(natnet_version)
        if not 0 < rate_hz <= _MAX_RATE_HZ:
            raise ValueError(f"rate_hz must be in (0, {_MAX_RATE_HZ:g}], got {rate_hz}")
        self._poses = poses
        self._names = dict(rigid_bodies) if rigid_bodies is not None else None
        self._seen_ids: set[int] = set()
        self._rate_hz = float(rate_hz)
        self._multicast = bool(multicast)
        self._group, self._data_port = group, int(data_port)
        self._client_timeout_s = client_timeout_s
        # Motive 2.1 streams NatNet 3.0; Motive 3.1 introduced NatNet 4.1.
        default_app = (2, 1, 0, 0) if self._version < (4, 0) else (3, 1, 0, 0)
        self._app_name = app_name
        self._app_version = tuple(app_version) if app_version is not None else default_app
        self._clients: dict[tuple[str, int], float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._frames_sent = 0
        self._pose_errors = 0
        self._sockets: list[socket.socket] = []
        try:
            self._command = _udp_socket()
            self._sockets.append(self._command)
            self._command.bind((address, command_port))
            self._command.settimeout(_POLL_S)
            self._data = self._command
            if self._multicast:
                self._data = _udp_socket()
                self._sockets.append(self._data)
                self._data.bind((address, 0))
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(address))
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                # One hop: the stream stays on the mocap network segment.
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
        except OSError:
            self._close_sockets()
            raise
        self._address = address
        self._command_port = self._command.getsockname()[1]
        self._threads = [threading.Thread(target=self._serve_commands, name="natnet-server-commands", daemon=True),
                         threading.Thread(target=self._stream, name="natnet-server-stream", daemon=True)]
        for thread in self._threads:
            thread.start()
        log.info("Motive-like NatNet %d.%d server on %s:%d, %s at %g Hz", *self._version, address,
                 self._command_port, f"multicast {group}:{data_port}" if multicast else "unicast", rate_hz)

    # -- public
    @property
    def address(self) -> str:
        return self._address

    @property
    def command_port(self) -> int:
        """The bound command port (the real one when 0 was asked for)."""
        return self._command_port

    @property
    def data_port(self) -> int:
        return self._data_port

    @property
    def natnet_version(self) -> NatNetVersion:
        return self._version

    @property
    def frames_sent(self) -> int:
        return self._frames_sent

    @property
    def clients(self) -> tuple[tuple[str, int], ...]:
        """Unicast client endpoints currently streamed to."""
        with self._lock:
            return tuple(self._clients)

    def server_info(self) -> ServerInfo:
        return ServerInfo(self._app_name, self._app_version, (*self._version, 0, 0),
                          clock_frequency_hz=_SERVER_CLOCK_HZ, data_port=self._data_port,
                          multicast=self._multicast, multicast_group=self._group)

    def model_definitions(self) -> ModelDefinitions:
        names = self._names if self._names is not None else {i: f"rb{i}" for i in sorted(self._seen_ids)}
        return ModelDefinitions(tuple(RigidBodyDescription(name, body_id) for body_id, name in names.items()))

    def close(self) -> None:
        """Stop streaming and answering, close the sockets (idempotent)."""
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(_JOIN_TIMEOUT_S)
        self._close_sockets()

    def __enter__(self) -> MotiveServer:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # -- internals
    def _close_sockets(self) -> None:
        for sock in self._sockets:
            sock.close()

    def _serve_commands(self) -> None:
        while not self._stop.is_set():
            try:
                packet, sender = self._command.recvfrom(_MAX_DATAGRAM)
            except (socket.timeout, BlockingIOError):
                continue
            except OSError as exc:
                if self._stop.is_set():
                    return
                log.debug("server command socket: %s", exc)
                continue
            try:
                self._answer(packet, sender)
            except NatNetDecodeError as exc:
                log.warning("server: ignoring bad packet from %s:%d: %s", sender[0], sender[1], exc)
            except Exception:
                log.exception("server: failed to answer %s:%d", sender[0], sender[1])

    def _answer(self, packet: bytes, sender: tuple[str, int]) -> None:
        message_id, payload = decode_header(packet)
        now = time.monotonic()
        if message_id == MessageId.CONNECT:
            with self._lock:
                self._clients[sender] = now
            _send(self._command, encode_server_info(self.server_info()), sender)
        elif message_id == MessageId.DISCOVERY:
            _send(self._command, encode_server_info(self.server_info()), sender)
        elif message_id == MessageId.KEEPALIVE:
            with self._lock:
                self._clients[sender] = now
        elif message_id == MessageId.DISCONNECT:
            with self._lock:
                self._clients.pop(sender, None)
        elif message_id == MessageId.REQUEST_MODELDEF:
            _send(self._command, encode_model_definitions(self.model_definitions(), self._version), sender)
        elif message_id == MessageId.REQUEST_FRAMEOFDATA:
            frame = self._frame(self._frames_sent, time.perf_counter_ns())
            if frame is not None:
                _send(self._command, frame, sender)
        elif message_id == MessageId.ECHOREQUEST:
            request = decode_message(packet)
            _send(self._command, encode_echo_response(request.client_ticks, time.perf_counter_ns()), sender)
        else:
            _send(self._command, encode_request(MessageId.UNRECOGNIZED_REQUEST), sender)

    def _frame(self, frame_number: int, exposure_ticks: int) -> bytes | None:
        try:
            bodies = tuple(
                RigidBody(int(body_id), tuple(float(c) for c in np.reshape(position, 3)),
                          tuple(float(c) for c in np.reshape(quaternion, 4)), 0.0,
                          RIGID_BODY_TRACKING_VALID if tracking_valid else 0)
                for body_id, position, quaternion, tracking_valid in self._poses())
            self._seen_ids.update(b.id for b in bodies)
            frame = FrameOfData(frame_number=frame_number, rigid_bodies=bodies, timestamp=frame_number / self._rate_hz,
                                camera_mid_exposure_ticks=exposure_ticks, camera_data_received_ticks=exposure_ticks,
                                transmit_ticks=time.perf_counter_ns())
            return encode_frame_of_data(frame, self._version)
        except Exception:
            self._pose_errors += 1
            if self._pose_errors % _DECODE_ERROR_LOG_EVERY == 1:
                log.exception("server: could not build frame %d from poses() (%d failures)",
                              frame_number, self._pose_errors)
            return None

    def _targets(self, now: float) -> list[tuple[str, int]]:
        if self._multicast:
            return [(self._group, self._data_port)]
        with self._lock:
            for endpoint, heard in list(self._clients.items()):
                if now - heard > self._client_timeout_s:
                    log.info("server: dropping silent unicast client %s:%d", *endpoint)
                    del self._clients[endpoint]
            return list(self._clients)

    def _stream(self) -> None:
        period = 1.0 / self._rate_hz
        next_due = time.monotonic()
        frame_number = 0
        while not self._stop.wait(max(0.0, next_due - time.monotonic())):
            now = time.monotonic()
            targets = self._targets(now)
            if targets:
                packet = self._frame(frame_number, time.perf_counter_ns())
                if packet is not None:
                    for target in targets:
                        _send(self._data, packet, target)
                    self._frames_sent += 1
            frame_number += 1
            next_due += period
            # Fell behind (a stalled thread): skip frames, as cameras would, instead of bursting.
            if now - next_due > period:
                next_due = now + period


# ----------------------------------------------------------------------------- client


@dataclass(frozen=True, eq=False)
class RigidBodyPose:
    """The latest valid sample of one rigid body, in ENU.

    position_enu : (3,) m, NaN until a tracked sample arrives.
    quaternion_enu : (4,) (qx, qy, qz, qw).
    yaw_rad : ENU yaw of quaternion_enu.
    tracking_valid : whether the most recent frame that held the body had it
        tracked; an untracked frame does not move the pose.
    frame : Motive frame number of the latest valid sample; frames : how many
        valid samples arrived; received_monotonic : ``time.monotonic()`` of the
        latest valid sample (NaN if none); rate_hz : valid samples per second
        over the client's rate window.
    """

    id: int
    name: str
    position_enu: np.ndarray
    quaternion_enu: np.ndarray
    yaw_rad: float
    mean_error: float
    tracking_valid: bool
    frame: int
    frames: int
    received_monotonic: float
    rate_hz: float


@dataclass(frozen=True)
class ClientStats:
    """Counters of a :class:`NatNetClient` (rates over its rate window)."""

    frames_received: int
    frames_without_version: int
    decode_errors: int
    last_frame_number: int | None
    last_frame_monotonic: float
    frame_rate_hz: float


class _RateWindow:
    """Receive times within the last ``window_s``, and the rate they imply."""

    def __init__(self, window_s: float):
        self.window_s = window_s
        self.times: collections.deque[float] = collections.deque()

    def add(self, t: float) -> None:
        self.times.append(t)
        self.prune(t)

    def prune(self, now: float) -> None:
        while self.times and now - self.times[0] > self.window_s:
            self.times.popleft()

    def rate_hz(self, now: float) -> float:
        self.prune(now)
        if len(self.times) < 2 or self.times[-1] <= self.times[0]:
            return 0.0
        return (len(self.times) - 1) / (self.times[-1] - self.times[0])


class _BodyTrack:
    __slots__ = ("pose", "rate")

    def __init__(self, pose: RigidBodyPose, window_s: float):
        self.pose = pose
        self.rate = _RateWindow(window_s)


class NatNetClient:
    """Threaded NatNet receiver keeping the latest ENU pose of every rigid body.

    Unicast (``multicast=False``): one command socket bound to ``(local, 0)``
    sends CONNECT to ``(server, command_port)`` and keep-alives every
    ``keepalive_interval_s``; Motive streams frames back to that endpoint.
    Multicast: CONNECT and REQUEST_MODELDEF still go out of the command socket
    (to learn the NatNet version and body names); frames arrive on a socket
    bound to ``(group, data_port)`` that joined ``group`` on the interface
    ``local``.  Frames are decoded once SERVERINFO gave the version, unless
    ``natnet_version`` forces one.  A bad packet is counted and logged; it
    never stops the receiver.  Starts on construction; ``close()`` stops it.
    """

    def __init__(self, server: str, *, local: str = "0.0.0.0", multicast: bool = True,
                 group: str = DEFAULT_MULTICAST_GROUP, command_port: int = DEFAULT_COMMAND_PORT,
                 data_port: int = DEFAULT_DATA_PORT, up_axis: str = "y",
                 natnet_version: Sequence[int] | None = None, keepalive_interval_s: float = 1.0,
                 rate_window_s: float = 1.0, client_name: str = "pgflow"):
        _check_up_axis(up_axis)
        self._server = (server, int(command_port))
        self._multicast = bool(multicast)
        self._up_axis = up_axis
        self._forced_version = _encoder_version(natnet_version) if natnet_version is not None else None
        self._keepalive_interval_s = keepalive_interval_s
        self._rate_window_s = rate_window_s
        self._client_name = client_name
        self._lock = threading.Lock()
        self._frame_arrived = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._server_info: ServerInfo | None = None
        self._model: ModelDefinitions | None = None
        self._names: dict[int, str] = {}
        self._tracks: dict[int, _BodyTrack] = {}
        self._frame_rate = _RateWindow(rate_window_s)
        self._frames_received = 0
        self._frames_without_version = 0
        self._decode_errors = 0
        self._last_frame_number: int | None = None
        self._last_frame_monotonic = math.nan
        self._model_wanted = True
        self._sockets: list[socket.socket] = []
        try:
            self._command = _udp_socket()
            self._sockets.append(self._command)
            self._command.bind((local, 0))
            self._command.setblocking(False)
            self._data: socket.socket | None = None
            if self._multicast:
                self._data = _udp_socket()
                self._sockets.append(self._data)
                self._data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                # Linux delivers multicast by destination address, so bind the group
                # itself; Windows cannot bind a group address and takes the interface.
                self._data.bind((local if sys.platform == "win32" else group, int(data_port)))
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                                      socket.inet_aton(group) + socket.inet_aton(local))
                self._data.setblocking(False)
        except OSError:
            self._close_sockets()
            raise
        self._local_address = self._command.getsockname()
        self._thread = threading.Thread(target=self._run, name="natnet-client", daemon=True)
        self._thread.start()
        log.info("NatNet client for %s:%d on %s:%d (%s)", server, command_port, *self._local_address,
                 f"multicast {group}:{data_port}" if multicast else "unicast")

    @classmethod
    def from_mocap(cls, mocap: Mocap, **overrides) -> NatNetClient:
        """A client for a scenario's ``arena.mocap`` block (keywords override it)."""
        settings = dict(server=mocap.server, local=mocap.local, multicast=mocap.multicast, group=mocap.group,
                        command_port=mocap.command_port, data_port=mocap.data_port, up_axis=mocap.up_axis)
        settings.update(overrides)
        return cls(**settings)

    # -- public
    @property
    def local_address(self) -> tuple[str, int]:
        """The command socket's endpoint (where unicast frames arrive)."""
        return self._local_address

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    @property
    def server_info(self) -> ServerInfo | None:
        with self._lock:
            return self._server_info

    @property
    def model(self) -> ModelDefinitions | None:
        with self._lock:
            return self._model

    @property
    def natnet_version(self) -> NatNetVersion | None:
        """The version frames are decoded with (forced, or from SERVERINFO)."""
        with self._lock:
            return self._decode_version()

    def stats(self) -> ClientStats:
        with self._lock:
            return ClientStats(self._frames_received, self._frames_without_version, self._decode_errors,
                               self._last_frame_number, self._last_frame_monotonic,
                               self._frame_rate.rate_hz(time.monotonic()))

    def latest(self) -> dict[int, RigidBodyPose]:
        """Rigid body id -> its latest pose, names and rates as of now."""
        now = time.monotonic()
        with self._lock:
            return {body_id: replace(track.pose, name=self._names.get(body_id, track.pose.name),
                                     rate_hz=track.rate.rate_hz(now))
                    for body_id, track in self._tracks.items()}

    def wait_for_server_info(self, timeout_s: float) -> ServerInfo | None:
        """Block until SERVERINFO arrived (or timeout); returns it or None."""
        deadline = time.monotonic() + timeout_s
        with self._frame_arrived:
            while self._server_info is None and not self._stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._frame_arrived.wait(left)
            return self._server_info

    def wait_for_frames(self, count: int, timeout_s: float) -> bool:
        """Block until ``count`` more frames were decoded; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._frame_arrived:
            target = self._frames_received + count
            while self._frames_received < target and not self._stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._frame_arrived.wait(left)
            return self._frames_received >= target

    def close(self) -> None:
        """Stop the receiver thread and close the sockets (idempotent)."""
        if not self._stop.is_set():
            self._stop.set()
            if self._server_info is not None and not self._multicast:
                _send(self._command, encode_request(MessageId.DISCONNECT), self._server)
        with self._frame_arrived:
            self._frame_arrived.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(_JOIN_TIMEOUT_S)
        self._close_sockets()

    def __enter__(self) -> NatNetClient:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # -- internals
    def _close_sockets(self) -> None:
        for sock in self._sockets:
            sock.close()

    def _decode_version(self) -> NatNetVersion | None:
        if self._forced_version is not None:
            return self._forced_version
        return self._server_info.version if self._server_info is not None else None

    def _run(self) -> None:
        selector = selectors.DefaultSelector()
        for sock in self._sockets:
            selector.register(sock, selectors.EVENT_READ)
        next_periodic = 0.0
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_periodic:
                    self._send_periodic()
                    next_periodic = now + self._keepalive_interval_s
                for key, _ in selector.select(min(_POLL_S, max(0.0, next_periodic - now))):
                    self._drain(key.fileobj)
        finally:
            selector.close()

    def _send_periodic(self) -> None:
        with self._lock:
            connected = self._server_info is not None
            want_model = self._model_wanted
        if not connected:
            _send(self._command, encode_connect(self._client_name), self._server)
            return
        if not self._multicast:
            _send(self._command, encode_request(MessageId.KEEPALIVE), self._server)
        if want_model:
            _send(self._command, encode_request(MessageId.REQUEST_MODELDEF), self._server)

    def _drain(self, sock: socket.socket) -> None:
        for _ in range(_MAX_DRAIN):
            try:
                packet = sock.recv(_MAX_DATAGRAM)
            except BlockingIOError:
                return
            except OSError as exc:
                # e.g. ECONNREFUSED from an ICMP reply while the server is not up yet.
                log.debug("client socket: %s", exc)
                return
            try:
                self._handle(packet, time.monotonic())
            except NatNetDecodeError as exc:
                with self._lock:
                    self._decode_errors += 1
                    errors = self._decode_errors
                if errors % _DECODE_ERROR_LOG_EVERY == 1:
                    log.warning("NatNet decode error (%d so far): %s", errors, exc)
            except Exception:
                with self._lock:
                    self._decode_errors += 1
                log.exception("NatNet client: failed to handle a packet")

    def _handle(self, packet: bytes, now: float) -> None:
        message_id, payload = decode_header(packet)
        if message_id == MessageId.FRAMEOFDATA:
            with self._lock:
                version = self._decode_version()
                if version is None:
                    self._frames_without_version += 1
                    return
            self._on_frame(decode_frame_of_data(payload, version), now)
        elif message_id == MessageId.SERVERINFO:
            info = decode_server_info(payload)
            _version(info.version, "SERVERINFO")
            with self._frame_arrived:
                first = self._server_info is None
                self._server_info = info
                self._frame_arrived.notify_all()
            if first:
                log.info("NatNet server %s %s streams NatNet %s", info.app_name,
                         ".".join(map(str, info.app_version)), ".".join(map(str, info.natnet_version)))
                _send(self._command, encode_request(MessageId.REQUEST_MODELDEF), self._server)
        elif message_id == MessageId.MODELDEF:
            with self._lock:
                version = self._decode_version()
            if version is None:
                return
            model = decode_model_definitions(payload, version)
            with self._lock:
                self._model = model
                self._names = model.rigid_body_names()
                self._model_wanted = False
        else:
            log.debug("NatNet client: ignoring message %d (%d bytes)", message_id, len(payload))

    def _on_frame(self, frame: FrameOfData, now: float) -> None:
        bodies = frame.rigid_bodies
        if bodies:
            positions, quaternions = motive_to_enu([b.position for b in bodies], [b.quaternion for b in bodies],
                                                   self._up_axis)
            yaws = yaw_from_quaternion(quaternions)
            # Poses hand out views of these arrays: make them read-only so no caller can alter another's.
            positions.setflags(write=False)
            quaternions.setflags(write=False)
        with self._frame_arrived:
            self._frames_received += 1
            self._last_frame_number = frame.frame_number
            self._last_frame_monotonic = now
            self._frame_rate.add(now)
            if frame.tracked_models_changed:
                self._model_wanted = True
            for index, body in enumerate(bodies):
                track = self._tracks.get(body.id)
                if body.tracking_valid:
                    frames = track.pose.frames + 1 if track is not None else 1
                    pose = RigidBodyPose(body.id, self._names.get(body.id, ""), positions[index], quaternions[index],
                                         float(yaws[index]), body.mean_error, True, frame.frame_number, frames,
                                         now, 0.0)
                elif track is not None:
                    pose = replace(track.pose, tracking_valid=False)
                else:
                    pose = RigidBodyPose(body.id, self._names.get(body.id, ""), np.full(3, np.nan),
                                         np.full(4, np.nan), math.nan, body.mean_error, False, frame.frame_number,
                                         0, math.nan, 0.0)
                if track is None:
                    track = self._tracks[body.id] = _BodyTrack(pose, self._rate_window_s)
                else:
                    track.pose = pose
                if body.tracking_valid:
                    track.rate.add(now)
            self._frame_arrived.notify_all()
