"""Byte layouts of NatNet fields, shared by the decoder and the encoder (all little endian)."""

from __future__ import annotations

import struct


I32 = struct.Struct("<i")
U64 = struct.Struct("<Q")
F32 = struct.Struct("<f")
HEADER = struct.Struct("<HH")
VEC3 = struct.Struct("<3f")
QUAT = struct.Struct("<4f")
VERSION4 = struct.Struct("<4B")
#: Frame rigid body / asset rigid body: id, x, y, z, qx, qy, qz, qw, mean error, params.
RIGID_BODY = struct.Struct("<i3f4ffH")
#: Labelled marker / asset marker: id, x, y, z, size, params, residual.
LABELED_MARKER = struct.Struct("<i3ffHf")
#: Frame suffix, 3.0 and 4.0: timecode, subframe, timestamp, 3 host stamps, params.
SUFFIX_3 = struct.Struct("<IIdQQQH")
#: Frame suffix, 4.1 and later: the same with the precision timestamp before params.
SUFFIX_41 = struct.Struct("<IIdQQQIIH")
ID_PARENT_OFFSET = struct.Struct("<ii3f")
MARKER_DESCRIPTION_TAIL = struct.Struct("<i3ffH")
SERVER_CLOCK = struct.Struct("<Q")
CONNECTION_INFO = struct.Struct("<HB4s")
FORCE_PLATE_GEOMETRY = struct.Struct("<2f3f144f12f")
TWO_I32 = struct.Struct("<ii")
THREE_I32 = struct.Struct("<iii")
#: 4-byte frame trailer the SDK calls the "end of data tag" (always 0).
END_OF_DATA = I32
