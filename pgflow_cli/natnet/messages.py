"""NatNet messages: ids, protocol constants and the frozen dataclasses a packet decodes to.

Positions are in Motive's frame, metres; quaternions are (qx, qy, qz, qw).
Which NatNet versions exist for the codec is decided here too
(:func:`checked_version`): 3.x and 4.x.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Sequence, Union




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


# ----------------------------------------------------------------------------- versions


def checked_version(version: Sequence[int] | None, what: str) -> NatNetVersion:
    """(major, minor) of ``version``; NatNetDecodeError naming ``what`` unless it is a 3.x or 4.x."""
    if version is None:
        raise NatNetDecodeError(f"{what}: decoding needs the NatNet version (the client learns it from SERVERINFO)")
    try:
        major, minor = int(version[0]), int(version[1])
    except (TypeError, ValueError, IndexError) as exc:
        raise NatNetDecodeError(f"{what}: NatNet version must be (major, minor), got {version!r}") from exc
    if major not in (3, 4):
        raise NatNetDecodeError(f"{what}: NatNet {major}.{minor} is not supported (3.x and 4.x are)")
    return major, minor
