"""NatNet decoders: bytes -> the dataclasses of :mod:`.messages`.

They raise only :class:`NatNetDecodeError`; every count is checked against the
bytes left, so no input can make them loop long or allocate much.
"""

from __future__ import annotations

import logging
import struct
from typing import Callable, Sequence

from .messages import (
    NAME_FIELD_BYTES, AnalogData, Asset, AssetDescription, CameraDescription, ConnectRequest, Description,
    DescriptorType, DeviceDescription, EchoRequest, EchoResponse, ForcePlateDescription, FrameOfData, LabeledMarker,
    MarkerDescription, MarkerSet, MarkerSetDescription, Message, MessageId, ModelDefinitions, NatNetDecodeError,
    NatNetVersion, RawMessage, RigidBody, RigidBodyDescription, ServerInfo, Skeleton, SkeletonDescription, Vec3,
    checked_version,
)
from .wire import (
    CONNECTION_INFO, F32, FORCE_PLATE_GEOMETRY, HEADER, I32, ID_PARENT_OFFSET, LABELED_MARKER,
    MARKER_DESCRIPTION_TAIL, QUAT, RIGID_BODY, SERVER_CLOCK, SUFFIX_3, SUFFIX_41, TWO_I32, U64, VEC3, VERSION4,
)

log = logging.getLogger(__name__)

# Smallest encodings, used to bound counts against the bytes left.
_MIN_MARKER_SET = 1 + 4            # empty name + marker count
_MIN_SKELETON = 4 + 4              # id + rigid body count
_MIN_ASSET = 4 + 4 + 4             # id + rigid body count + marker count
_MIN_ANALOG = 4 + 4                # id + channel count
_MIN_CHANNEL = 4                   # frame count
_MIN_DESCRIPTION = 4               # type tag
_MIN_CSTRING = 1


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
        n = self.one(I32, what)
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
        size = self.one(I32, f"{what} byte count")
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
    if len(packet) < HEADER.size:
        raise NatNetDecodeError(f"packet of {len(packet)} bytes is shorter than the 4-byte NatNet header")
    message_id, size = HEADER.unpack_from(packet)
    if size > len(packet) - HEADER.size:
        raise NatNetDecodeError(
            f"message {message_id} declares {size} payload bytes but the packet holds {len(packet) - HEADER.size}")
    return message_id, packet[HEADER.size:HEADER.size + size]


def _vec3(values: Sequence[float]) -> Vec3:
    return (values[0], values[1], values[2])


def _rigid_body(record: tuple) -> RigidBody:
    return RigidBody(record[0], record[1:4], record[4:8], record[8], record[9])


def _labeled_marker(record: tuple) -> LabeledMarker:
    return LabeledMarker(record[0], record[1:4], record[4], record[5], record[6])


def _read_rigid_bodies(r: _Reader, n: int, what: str) -> tuple[RigidBody, ...]:
    return tuple(_rigid_body(rec) for rec in r.records(RIGID_BODY, n, what))


def _read_labeled_markers(r: _Reader, n: int, what: str) -> tuple[LabeledMarker, ...]:
    return tuple(_labeled_marker(rec) for rec in r.records(LABELED_MARKER, n, what))


def _read_analog(r: _Reader, what: str) -> AnalogData:
    analog_id = r.one(I32, f"{what} id")
    channels = []
    for _ in range(r.count(f"{what} channel count", _MIN_CHANNEL)):
        n = r.count(f"{what} channel sample count", F32.size)
        channels.append(tuple(rec[0] for rec in r.records(F32, n, f"{what} samples")))
    return AnalogData(analog_id, tuple(channels))


def decode_frame_of_data(payload: bytes, version: Sequence[int] | None) -> FrameOfData:
    """Decode a FRAMEOFDATA payload (the bytes after the 4-byte header).

    version : (major, minor) NatNet version the server streams.
    """
    v = checked_version(version, "FRAMEOFDATA")
    sized = v >= (4, 1)
    payload = bytes(payload)
    r = _Reader(payload, 0, len(payload), f"FRAMEOFDATA (NatNet {v[0]}.{v[1]})")
    frame_number = r.one(I32, "frame number")

    n, s = r.section("marker set", _MIN_MARKER_SET, sized)
    marker_sets = []
    for _ in range(n):
        name = s.cstring("marker set name")
        count = s.count("marker set marker count", VEC3.size)
        marker_sets.append(MarkerSet(name, tuple(s.records(VEC3, count, "marker set positions"))))
    r.close_section(s)

    n, s = r.section("unlabeled marker", VEC3.size, sized)
    unlabeled = tuple(s.records(VEC3, n, "unlabeled marker positions"))
    r.close_section(s)

    n, s = r.section("rigid body", RIGID_BODY.size, sized)
    rigid_bodies = _read_rigid_bodies(s, n, "rigid bodies")
    r.close_section(s)

    n, s = r.section("skeleton", _MIN_SKELETON, sized)
    skeletons = []
    for _ in range(n):
        skeleton_id = s.one(I32, "skeleton id")
        count = s.count("skeleton rigid body count", RIGID_BODY.size)
        skeletons.append(Skeleton(skeleton_id, _read_rigid_bodies(s, count, "skeleton rigid bodies")))
    r.close_section(s)

    assets = []
    if sized:
        n, s = r.section("asset", _MIN_ASSET, sized)
        for _ in range(n):
            asset_id = s.one(I32, "asset id")
            count = s.count("asset rigid body count", RIGID_BODY.size)
            bodies = _read_rigid_bodies(s, count, "asset rigid bodies")
            count = s.count("asset marker count", LABELED_MARKER.size)
            assets.append(Asset(asset_id, bodies, _read_labeled_markers(s, count, "asset markers")))
        r.close_section(s)

    n, s = r.section("labeled marker", LABELED_MARKER.size, sized)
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
         precision_secs, precision_frac, params) = r.take(SUFFIX_41, "frame suffix")
    else:
        timecode, subframe, timestamp, mid, received, transmit, params = r.take(SUFFIX_3, "frame suffix")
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
    body_id, parent_id, *offset = r.take(ID_PARENT_OFFSET, "rigid body id, parent and offset")
    offset_quaternion = r.take(QUAT, "rigid body offset quaternion") if v >= (4, 2) else (0.0, 0.0, 0.0, 1.0)
    named = v >= (4, 0)
    n = r.count("rigid body marker count", VEC3.size + I32.size + (_MIN_CSTRING if named else 0))
    positions = tuple(r.records(VEC3, n, "rigid body marker positions"))
    labels = tuple(rec[0] for rec in r.records(I32, n, "rigid body marker labels"))
    names = _read_cstrings(r, n, "rigid body marker name") if named else ()
    return RigidBodyDescription(name, body_id, parent_id, _vec3(offset), offset_quaternion, positions, labels, names)


def _read_marker_set_description(r: _Reader, v: NatNetVersion) -> MarkerSetDescription:
    name = r.cstring("marker set name")
    n = r.count("marker set marker count", _MIN_CSTRING)
    return MarkerSetDescription(name, _read_cstrings(r, n, "marker name"))


def _read_skeleton_description(r: _Reader, v: NatNetVersion) -> SkeletonDescription:
    name = r.cstring("skeleton name")
    skeleton_id = r.one(I32, "skeleton id")
    n = r.count("skeleton rigid body count", _MIN_CSTRING + ID_PARENT_OFFSET.size + I32.size)
    return SkeletonDescription(name, skeleton_id, tuple(_read_rigid_body_description(r, v) for _ in range(n)))


def _read_force_plate_description(r: _Reader, v: NatNetVersion) -> ForcePlateDescription:
    plate_id = r.one(I32, "force plate id")
    serial = r.cstring("force plate serial")
    geometry = r.take(FORCE_PLATE_GEOMETRY, "force plate geometry")
    plate_type, data_type = r.take(TWO_I32, "force plate types")
    n = r.count("force plate channel count", _MIN_CSTRING)
    return ForcePlateDescription(plate_id, serial, geometry[0], geometry[1], _vec3(geometry[2:5]),
                                 tuple(geometry[5:149]), tuple(geometry[149:161]), plate_type, data_type,
                                 _read_cstrings(r, n, "force plate channel name"))


def _read_device_description(r: _Reader, v: NatNetVersion) -> DeviceDescription:
    device_id = r.one(I32, "device id")
    name = r.cstring("device name")
    serial = r.cstring("device serial")
    device_type, data_type = r.take(TWO_I32, "device types")
    n = r.count("device channel count", _MIN_CSTRING)
    return DeviceDescription(device_id, name, serial, device_type, data_type,
                             _read_cstrings(r, n, "device channel name"))


def _read_camera_description(r: _Reader, v: NatNetVersion) -> CameraDescription:
    name = r.cstring("camera name")
    return CameraDescription(name, r.take(VEC3, "camera position"), r.take(QUAT, "camera orientation"))


def _read_asset_description(r: _Reader, v: NatNetVersion) -> AssetDescription:
    name = r.cstring("asset name")
    asset_type, asset_id = r.take(TWO_I32, "asset type and id")
    n = r.count("asset rigid body count", _MIN_CSTRING + ID_PARENT_OFFSET.size + I32.size)
    bodies = tuple(_read_rigid_body_description(r, v) for _ in range(n))
    n = r.count("asset marker count", _MIN_CSTRING + MARKER_DESCRIPTION_TAIL.size)
    markers = []
    for _ in range(n):
        marker_name = r.cstring("asset marker name")
        marker_id, *position, size, params = r.take(MARKER_DESCRIPTION_TAIL, "asset marker")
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
    v = checked_version(version, "MODELDEF")
    sized = v >= (4, 1)
    payload = bytes(payload)
    r = _Reader(payload, 0, len(payload), f"MODELDEF (NatNet {v[0]}.{v[1]})")
    descriptions = []
    for index in range(r.count("data description count", _MIN_DESCRIPTION)):
        kind = r.one(I32, f"description {index} type")
        body = r
        if sized:
            size = r.one(I32, f"description {index} byte count")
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
    app_version = r.take(VERSION4, "application version")
    natnet_version = r.take(VERSION4, "NatNet version")
    if r.left == 0:
        return ServerInfo(name, app_version, natnet_version)
    clock = r.one(SERVER_CLOCK, "high-resolution clock frequency")
    if r.left == 0:
        return ServerInfo(name, app_version, natnet_version, clock)
    data_port, multicast, group = r.take(CONNECTION_INFO, "connection info")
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
        return EchoRequest(_Reader(payload, 0, len(payload), "ECHOREQUEST").one(U64, "client ticks"))
    if message_id == MessageId.ECHORESPONSE:
        r = _Reader(payload, 0, len(payload), "ECHORESPONSE")
        return EchoResponse(r.one(U64, "client ticks"), r.one(U64, "server ticks"))
    return RawMessage(message_id, payload)
