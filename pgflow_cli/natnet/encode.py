"""NatNet encoders, the exact inverses of :mod:`.decode` (used by the server and the round-trip tests)."""

from __future__ import annotations

import socket
import struct
from typing import Iterable, Sequence

from .messages import (
    MAX_PAYLOAD_BYTES, NAME_FIELD_BYTES, AnalogData, AssetDescription, CameraDescription, Description,
    DescriptorType, DeviceDescription, ForcePlateDescription, FrameOfData, LabeledMarker, MarkerSetDescription,
    MessageId, ModelDefinitions, NatNetDecodeError, NatNetVersion, RigidBody, RigidBodyDescription, ServerInfo,
    SkeletonDescription, checked_version,
)
from .wire import (
    CONNECTION_INFO, END_OF_DATA, FORCE_PLATE_GEOMETRY, HEADER, I32, ID_PARENT_OFFSET, LABELED_MARKER,
    MARKER_DESCRIPTION_TAIL, QUAT, RIGID_BODY, SERVER_CLOCK, SUFFIX_3, SUFFIX_41, THREE_I32, TWO_I32, U64, VEC3,
    VERSION4,
)

_DESCRIPTOR_OF: dict[type, DescriptorType] = {
    MarkerSetDescription: DescriptorType.MARKER_SET,
    RigidBodyDescription: DescriptorType.RIGID_BODY,
    SkeletonDescription: DescriptorType.SKELETON,
    ForcePlateDescription: DescriptorType.FORCE_PLATE,
    DeviceDescription: DescriptorType.DEVICE,
    CameraDescription: DescriptorType.CAMERA,
    AssetDescription: DescriptorType.ASSET,
}


def encode_packet(message_id: int, payload: bytes) -> bytes:
    """Prefix a payload with its NatNet header."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ValueError(f"NatNet payload of {len(payload)} bytes exceeds the u16 size field ({MAX_PAYLOAD_BYTES})")
    return HEADER.pack(int(message_id), len(payload)) + payload


def encoder_version(version: Sequence[int]) -> NatNetVersion:
    """(major, minor) of ``version`` for the encoders: :func:`checked_version` raising ValueError."""
    try:
        return checked_version(version, "encoder")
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
    parts.append(I32.pack(count))
    if sized:
        parts.append(I32.pack(len(items)))
    parts.append(items)


def _pack_rigid_bodies(bodies: Iterable[RigidBody]) -> bytes:
    return b"".join(RIGID_BODY.pack(b.id, *b.position, *b.quaternion, b.mean_error, b.params) for b in bodies)


def _pack_labeled_markers(markers: Iterable[LabeledMarker]) -> bytes:
    return b"".join(LABELED_MARKER.pack(m.id, *m.position, m.size, m.params, m.residual) for m in markers)


def _pack_analog(sources: Iterable[AnalogData]) -> bytes:
    parts = []
    for source in sources:
        parts.append(TWO_I32.pack(source.id, len(source.channels)))
        for channel in source.channels:
            parts.append(I32.pack(len(channel)) + struct.pack(f"<{len(channel)}f", *channel))
    return b"".join(parts)


def encode_frame_of_data(frame: FrameOfData, version: Sequence[int]) -> bytes:
    """Encode a FRAMEOFDATA packet (header included) in the given NatNet layout.

    Raises ValueError if the frame holds data that layout cannot carry
    (assets or a precision timestamp before 4.1).
    """
    v = encoder_version(version)
    sized = v >= (4, 1)
    if not sized and (frame.assets or frame.precision_timestamp_secs or frame.precision_timestamp_frac_secs):
        raise ValueError(f"NatNet {v[0]}.{v[1]} frames cannot carry assets or a precision timestamp (4.1 can)")
    parts = [I32.pack(frame.frame_number)]
    _section(parts, len(frame.marker_sets), b"".join(
        _cstring(ms.name) + I32.pack(len(ms.positions)) + b"".join(VEC3.pack(*p) for p in ms.positions)
        for ms in frame.marker_sets), sized)
    _section(parts, len(frame.unlabeled_markers),
             b"".join(VEC3.pack(*p) for p in frame.unlabeled_markers), sized)
    _section(parts, len(frame.rigid_bodies), _pack_rigid_bodies(frame.rigid_bodies), sized)
    _section(parts, len(frame.skeletons), b"".join(
        TWO_I32.pack(sk.id, len(sk.rigid_bodies)) + _pack_rigid_bodies(sk.rigid_bodies)
        for sk in frame.skeletons), sized)
    if sized:
        _section(parts, len(frame.assets), b"".join(
            TWO_I32.pack(a.id, len(a.rigid_bodies)) + _pack_rigid_bodies(a.rigid_bodies)
            + I32.pack(len(a.markers)) + _pack_labeled_markers(a.markers) for a in frame.assets), sized)
    _section(parts, len(frame.labeled_markers), _pack_labeled_markers(frame.labeled_markers), sized)
    _section(parts, len(frame.force_plates), _pack_analog(frame.force_plates), sized)
    _section(parts, len(frame.devices), _pack_analog(frame.devices), sized)
    stamps = (frame.timecode, frame.timecode_subframe, frame.timestamp, frame.camera_mid_exposure_ticks,
              frame.camera_data_received_ticks, frame.transmit_ticks)
    if sized:
        parts.append(SUFFIX_41.pack(*stamps, frame.precision_timestamp_secs,
                                     frame.precision_timestamp_frac_secs, frame.params))
    else:
        parts.append(SUFFIX_3.pack(*stamps, frame.params))
    parts.append(END_OF_DATA.pack(0))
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
    parts = [_cstring(d.name), ID_PARENT_OFFSET.pack(d.id, d.parent_id, *d.offset)]
    if v >= (4, 2):
        parts.append(QUAT.pack(*d.offset_quaternion))
    parts.append(I32.pack(n))
    parts.extend(VEC3.pack(*p) for p in d.marker_positions)
    parts.extend(I32.pack(label) for label in d.marker_labels)
    if v >= (4, 0):
        parts.append(_pack_cstrings(d.marker_names))
    return b"".join(parts)


def _pack_description(d: Description, v: NatNetVersion) -> bytes:
    if isinstance(d, RigidBodyDescription):
        return _pack_rigid_body_description(d, v)
    if isinstance(d, MarkerSetDescription):
        return _cstring(d.name) + I32.pack(len(d.marker_names)) + _pack_cstrings(d.marker_names)
    if isinstance(d, SkeletonDescription):
        return (_cstring(d.name) + TWO_I32.pack(d.id, len(d.rigid_bodies))
                + b"".join(_pack_rigid_body_description(b, v) for b in d.rigid_bodies))
    if isinstance(d, ForcePlateDescription):
        return (I32.pack(d.id) + _cstring(d.serial)
                + FORCE_PLATE_GEOMETRY.pack(d.width, d.length, *d.origin, *d.calibration, *d.corners)
                + THREE_I32.pack(d.plate_type, d.channel_data_type, len(d.channel_names))
                + _pack_cstrings(d.channel_names))
    if isinstance(d, DeviceDescription):
        return (I32.pack(d.id) + _cstring(d.name) + _cstring(d.serial)
                + THREE_I32.pack(d.device_type, d.channel_data_type, len(d.channel_names))
                + _pack_cstrings(d.channel_names))
    if isinstance(d, CameraDescription):
        return _cstring(d.name) + VEC3.pack(*d.position) + QUAT.pack(*d.quaternion)
    if isinstance(d, AssetDescription):
        return (_cstring(d.name) + THREE_I32.pack(d.asset_type, d.id, len(d.rigid_bodies))
                + b"".join(_pack_rigid_body_description(b, v) for b in d.rigid_bodies)
                + I32.pack(len(d.markers))
                + b"".join(_cstring(m.name) + MARKER_DESCRIPTION_TAIL.pack(m.id, *m.position, m.size, m.params)
                           for m in d.markers))
    raise ValueError(f"not a NatNet data description: {d!r}")


def encode_model_definitions(model: ModelDefinitions, version: Sequence[int]) -> bytes:
    """Encode a MODELDEF packet (header included) in the given NatNet layout."""
    v = encoder_version(version)
    parts = [I32.pack(len(model.descriptions))]
    for d in model.descriptions:
        body = _pack_description(d, v)
        parts.append(I32.pack(_DESCRIPTOR_OF[type(d)]))
        if v >= (4, 1):
            parts.append(I32.pack(len(body)))
        parts.append(body)
    return encode_packet(MessageId.MODELDEF, b"".join(parts))


def encode_server_info(info: ServerInfo) -> bytes:
    """Encode SERVERINFO; clock and connection info are written when present."""
    parts = [_fixed_string(info.app_name, NAME_FIELD_BYTES), VERSION4.pack(*info.app_version),
             VERSION4.pack(*info.natnet_version)]
    if info.clock_frequency_hz is not None:
        parts.append(SERVER_CLOCK.pack(info.clock_frequency_hz))
        if info.data_port is not None:
            parts.append(CONNECTION_INFO.pack(info.data_port, bool(info.multicast),
                                               socket.inet_aton(info.multicast_group or "0.0.0.0")))
    return encode_packet(MessageId.SERVERINFO, b"".join(parts))


def encode_connect(client_name: str = "pgflow", client_version: Sequence[int] = (0, 0, 0, 0),
                   natnet_version: Sequence[int] = (0, 0, 0, 0), *, discovery: bool = False) -> bytes:
    """Encode CONNECT (or DISCOVERY) with NatNetLib's sender block (name, versions)."""
    payload = (_fixed_string(client_name, NAME_FIELD_BYTES) + VERSION4.pack(*client_version)
               + VERSION4.pack(*natnet_version))
    return encode_packet(MessageId.DISCOVERY if discovery else MessageId.CONNECT, payload)


def encode_request(message_id: int) -> bytes:
    """Encode a request without payload (REQUEST_MODELDEF, KEEPALIVE, DISCONNECT, ...)."""
    return encode_packet(message_id, b"")


def encode_echo_request(client_ticks: int) -> bytes:
    return encode_packet(MessageId.ECHOREQUEST, U64.pack(client_ticks))


def encode_echo_response(client_ticks: int, server_ticks: int) -> bytes:
    return encode_packet(MessageId.ECHORESPONSE, U64.pack(client_ticks) + U64.pack(server_ticks))
