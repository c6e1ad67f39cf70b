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

Modules, pure first:

* :mod:`.messages`: message ids, protocol constants and the frozen dataclasses;
  :mod:`.wire`: the byte layouts of their fields;
* :mod:`.decode` (:func:`decode_message` and the per-message functions) turns
  bytes into those dataclasses and raises only :class:`NatNetDecodeError`;
* :mod:`.encode` (:func:`encode_frame_of_data`, ...) holds the exact inverses,
  used by :class:`MotiveServer` and the round-trip tests;
* :mod:`.frames`: :func:`motive_to_enu` / :func:`enu_to_motive` /
  :func:`yaw_from_quaternion` (vectorised numpy);
* :mod:`.udp`: sockets and sends shared by the two ends;
* :mod:`.server`: :class:`MotiveServer` impersonates Motive on the addresses it is given;
* :mod:`.client`: :class:`NatNetClient` receives unicast or multicast frames in
  a thread and keeps the latest ENU pose of every rigid body.
"""

from .client import ClientStats, NatNetClient, RigidBodyPose
from .decode import (decode_frame_of_data, decode_header, decode_message, decode_model_definitions,
                     decode_server_info)
from .encode import (encode_connect, encode_echo_request, encode_echo_response, encode_frame_of_data,
                     encode_model_definitions, encode_packet, encode_request, encode_server_info)
from .frames import enu_to_motive, motive_to_enu, yaw_from_quaternion
from .messages import (AnalogData, Asset, AssetDescription, CameraDescription, ConnectRequest, DescriptorType,
                       DeviceDescription, EchoRequest, EchoResponse, ForcePlateDescription, FrameOfData,
                       LabeledMarker, MarkerDescription, MarkerSet, MarkerSetDescription, MessageId,
                       ModelDefinitions, NatNetDecodeError, RawMessage, RigidBody, RigidBodyDescription, ServerInfo,
                       Skeleton, SkeletonDescription)
from .server import MotiveServer
from .udp import describe_stream

__all__ = [
    "Asset", "AssetDescription", "AnalogData", "CameraDescription", "ClientStats", "ConnectRequest",
    "DescriptorType", "DeviceDescription", "EchoRequest", "EchoResponse", "ForcePlateDescription",
    "FrameOfData", "LabeledMarker", "MarkerDescription", "MarkerSet", "MarkerSetDescription", "MessageId",
    "ModelDefinitions", "MotiveServer", "NatNetClient", "NatNetDecodeError", "RawMessage", "RigidBody",
    "RigidBodyDescription", "RigidBodyPose", "ServerInfo", "Skeleton", "SkeletonDescription",
    "decode_frame_of_data", "decode_header", "decode_message", "decode_model_definitions",
    "decode_server_info", "describe_stream", "encode_connect", "encode_echo_request", "encode_echo_response",
    "encode_frame_of_data", "encode_model_definitions", "encode_packet", "encode_request",
    "encode_server_info", "enu_to_motive", "motive_to_enu", "yaw_from_quaternion",
]
