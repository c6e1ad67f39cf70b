"""NatNet decoder/encoder: real Motive 2.1 / NatNet 3.0 packets, 4.x round trips, fuzzing.

The captured packets are vendored in tests/fixtures/natnet (BSD-3, the licence
beside them), so these tests run in every clone: a missing file fails them.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import natnet_fixtures
from natnet_fixtures import fixtures_dir, missing_files
from pgflow_cli.natnet import (
    AnalogData, Asset, AssetDescription, CameraDescription, ConnectRequest, DeviceDescription, EchoRequest,
    EchoResponse, ForcePlateDescription, FrameOfData, LabeledMarker, MarkerDescription, MarkerSet,
    MarkerSetDescription, MessageId, ModelDefinitions, NatNetDecodeError, RawMessage, RigidBody,
    RigidBodyDescription, ServerInfo, Skeleton, SkeletonDescription, decode_frame_of_data, decode_message,
    decode_model_definitions, encode_connect, encode_echo_request, encode_echo_response,
    encode_frame_of_data, encode_model_definitions, encode_request, encode_server_info, enu_to_motive,
    motive_to_enu, yaw_from_quaternion,
)


FIXTURES = natnet_fixtures.FIXTURES
SINGLE = FIXTURES / natnet_fixtures.SINGLE
STREAM = FIXTURES / natnet_fixtures.STREAM

V30, V40, V41, V42 = (3, 0), (4, 0), (4, 1), (4, 2)


def _packet(name: str) -> bytes:
    return (SINGLE / name).read_bytes()


def _stream_packets() -> list[bytes]:
    return [(STREAM / f"{i:04d}.bin").read_bytes() for i in range(natnet_fixtures.STREAM_PACKETS)]


def _f32_bits(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float32).view(np.uint32)


def _sample_client_text() -> str:
    return (FIXTURES / natnet_fixtures.SAMPLE_CLIENT).read_text()


# ----------------------------------------------------------------------------- the vendored captures


def test_the_captures_the_tests_read_ship_in_the_repository_with_their_licence():
    root = Path(__file__).resolve().parents[1]
    assert FIXTURES.is_relative_to(root / "tests")
    assert missing_files() == []
    on_disk = {p.relative_to(FIXTURES).as_posix() for p in FIXTURES.rglob("*") if p.is_file()}
    assert on_disk == set(natnet_fixtures.needed_files())          # nothing the tests do not read
    assert sum((FIXTURES / name).stat().st_size for name in on_disk) < 400_000
    licence = (FIXTURES / natnet_fixtures.LICENCE).read_text()
    assert licence.startswith("BSD 3-Clause License") and "Copyright (c) 2017, Matthew Edwards" in licence
    if (root / ".git").exists():                                   # a clone gets them only if git tracks them
        tracked = subprocess.run(["git", "ls-files", "--", "tests/fixtures/natnet"], cwd=root, capture_output=True,
                                 text=True, check=True).stdout.split()
        assert {Path(t).relative_to("tests/fixtures/natnet").as_posix() for t in tracked} == on_disk


def test_a_missing_capture_is_a_failure_that_names_it(tmp_path):
    shutil.copytree(FIXTURES, tmp_path / "natnet")
    assert fixtures_dir(tmp_path / "natnet") == tmp_path / "natnet"
    (tmp_path / "natnet" / natnet_fixtures.STREAM / "0100.bin").unlink()
    with pytest.raises(FileNotFoundError, match=r"missing under .*: v3-motive-2.1-stream/0100\.bin$"):
        fixtures_dir(tmp_path / "natnet")
    with pytest.raises(FileNotFoundError, match=r"LICENSE-python_natnet, README.md, .* and 528 more$"):
        fixtures_dir(tmp_path / "nowhere")


# ----------------------------------------------------------------------------- real packets vs SampleClient


def test_server_info_matches_vendor_sample_client():
    info = decode_message(_packet("serverinfo_packet_v3.bin"))
    text = _sample_client_text()
    app, app_version = re.search(r"Application: (\S+) \(ver\. ([\d.]+)\)", text).groups()
    natnet_version = re.search(r"NatNet Version: ([\d.]+)", text).group(1)
    assert isinstance(info, ServerInfo)
    assert info.app_name == app == "Motive"
    assert ".".join(map(str, info.app_version)) == app_version == "2.1.0.0"
    assert ".".join(map(str, info.natnet_version)) == natnet_version == "3.0.0.0"
    assert info.version == (3, 0)
    # Connection info, read by hand from the hex: 93 8c 32 00.. e7 05 01 ef ff 2a 63.
    assert info.clock_frequency_hz == 0x328C93
    assert (info.data_port, info.multicast, info.multicast_group) == (1511, True, "239.255.42.99")


def _first_frame_block(text: str) -> list[str]:
    lines = text.splitlines()
    start = lines.index("FrameID : 162734")
    end = next(i for i in range(start, len(lines)) if lines[i].startswith("Device [Count="))
    return lines[start:end + 1]


def test_first_frame_matches_vendor_sample_client():
    frame = decode_message(_packet("mocapframe_packet_v3.bin"), V30)
    info = decode_message(_packet("serverinfo_packet_v3.bin"))
    block = _first_frame_block(_sample_client_text())
    printed = dict(line.split(" : ", 1) for line in block if " : " in line and "Marker" not in line)
    assert isinstance(frame, FrameOfData)
    assert frame.frame_number == int(printed["FrameID"]) == 162734
    assert f"{frame.timestamp:.2f}" == printed["Timestamp"]
    # SampleClient's latencies are host-clock tick differences over the SERVERINFO clock frequency.
    software_ms = (frame.transmit_ticks - frame.camera_data_received_ticks) * 1000 / info.clock_frequency_hz
    system_ms = (frame.transmit_ticks - frame.camera_mid_exposure_ticks) * 1000 / info.clock_frequency_hz
    assert f"{software_ms:.2f} milliseconds" == printed["Software latency"] == "0.88 milliseconds"
    assert f"{system_ms:.2f} milliseconds" == printed["System latency"] == "5.50 milliseconds"
    assert (frame.timecode, frame.timecode_subframe) == (0, 0) and printed["Timecode"] == "00:00:00:00.0"

    others = [line for line in block if line.startswith("Other Marker ")]
    assert len(frame.unlabeled_markers) == len(others) == 5
    for marker, line in zip(frame.unlabeled_markers, others):
        assert line.split(" : ")[1] == "\t".join(f"{c:.2f}" for c in marker)

    assert len(frame.rigid_bodies) == 1
    body = frame.rigid_bodies[0]
    header = next(line for line in block if line.startswith("Rigid Body [ID="))
    assert header == f"Rigid Body [ID={body.id}  Error={body.mean_error:.2f}  Valid={int(body.tracking_valid)}]"
    assert body.id == 2 and body.tracking_valid
    values = block[block.index(header) + 2].split("\t")[1:]
    assert values == [f"{c:.2f}" for c in (*body.position, *body.quaternion)]

    labeled = [line for line in block if line.startswith("Labeled Marker [")]
    assert len(frame.labeled_markers) == len(labeled) == 6
    for marker, line in zip(frame.labeled_markers, labeled):
        assert line == (f"Labeled Marker [ModelID={marker.model_id}, MarkerID={marker.marker_id}, "
                        f"Occluded={int(marker.occluded)}, PCSolved={int(marker.point_cloud_solved)}, "
                        f"ModelSolved={int(marker.model_solved)}] [size={marker.size:.2f}] "
                        f"[pos={','.join(f'{c:.2f}' for c in marker.position)}]")
    assert (frame.labeled_markers[-1].model_id, frame.labeled_markers[-1].marker_id) == (0, 50007)
    assert "Skeletons [Count=0]" in block and not frame.skeletons
    assert "Force Plate [Count=0]" in block and not frame.force_plates
    assert "Device [Count=0]" in block and not frame.devices


def test_model_definitions_match_vendor_sample_client():
    model = decode_message(_packet("modeldef_packet_v3.bin"), V30)
    lines = _sample_client_text().splitlines()
    start = next(i for i, line in enumerate(lines) if "Received 3 Data Descriptions" in line)
    block = lines[start + 1:start + 30]
    assert isinstance(model, ModelDefinitions) and len(model.descriptions) == 3
    body = model.descriptions[0]
    assert isinstance(body, RigidBodyDescription)
    assert f"RigidBody Name : {body.name}" in block and body.name == "RaceQuad"
    assert f"RigidBody ID : {body.id}" in block and body.id == 2
    assert f"RigidBody Parent ID : {body.parent_id}" in block and body.parent_id == -1
    assert f"Parent Offset : {','.join(f'{c:.2f}' for c in body.offset)}" in block
    printed = [line.strip() for line in block if line.strip().startswith("Position:")]
    assert printed == [f"Position: {', '.join(f'{c:.2f}' for c in p)}" for p in body.marker_positions]
    assert len(body.marker_positions) == 5 and body.marker_labels == (0,) * 5 and body.marker_names == ()
    sets = model.marker_sets
    assert [s.name for s in sets] == ["RaceQuad", "all"]
    assert sets[0].marker_names == tuple(f"Marker{i}" for i in range(1, 6))
    assert sets[1].marker_names == tuple(f"RaceQuad_{i}" for i in range(1, 6))
    for s in sets:
        names_at = block.index(f"MarkerSet Name : {s.name}")
        assert tuple(block[names_at + 1:names_at + 6]) == s.marker_names
    assert model.rigid_body_names() == {2: "RaceQuad"}


def test_occluded_marker_frame_matches_hand_decoded_hex():
    frame = decode_message(_packet("mocapframe_packet_occluded_v3.bin"), V30)
    assert frame.frame_number == 0x041ACF
    assert [(s.name, len(s.positions)) for s in frame.marker_sets] == [("FakeTree", 5), ("all", 5)]
    assert frame.unlabeled_markers == ()
    (body,) = frame.rigid_bodies
    # Bytes 0xa5.. of the packet: id 07000000, x y z, qx qy qz qw, error 5555d531, params 0100.
    raw = bytes.fromhex("aad41dbe24de903eeafaf03e2d13afb98f691bb93ffcab3b18ff7fbf5555d531")
    assert body.id == 7 and body.tracking_valid
    assert np.array_equal(_f32_bits((*body.position, *body.quaternion, body.mean_error)),
                          np.frombuffer(raw, "<u4"))
    markers = frame.labeled_markers
    assert [(m.model_id, m.marker_id) for m in markers] == [(7, 2), (7, 3), (7, 4), (7, 5)]
    assert [m.occluded for m in markers] == [True, False, False, False]
    assert [m.params for m in markers] == [0x0B, 0x0A, 0x0A, 0x0A]
    assert frame.camera_mid_exposure_ticks == int.from_bytes(bytes.fromhex("e3f83d30dc070000"), "little")
    assert f"{frame.timestamp:.1f}" == "8966.9"


def test_other_captured_messages():
    connect = decode_message(_packet("connect_packet_v3.bin"))
    discovery = decode_message(_packet("discovery_packet_v3.bin"))
    assert connect == ConnectRequest("NatNetLib", (3, 0, 0, 0), (3, 0, 0, 0), discovery=False)
    assert discovery == ConnectRequest("NatNetLib", (3, 0, 0, 0), (3, 0, 0, 0), discovery=True)
    assert decode_message(_packet("echorequest_packet_v3.bin")) == EchoRequest(0x109A664E)
    assert decode_message(_packet("echoresponse_packet_v3.bin")) == EchoResponse(0x109A664E, 0x0149CDE48504)
    assert decode_message(_packet("requestmodeldef_packet_v3.bin")) == RawMessage(MessageId.REQUEST_MODELDEF, b"")


def test_all_518_stream_frames_match_reference_bit_for_bit():
    expected = json.loads((STREAM / "expected_rigid_bodies.json").read_text())
    packets = _stream_packets()
    assert len(packets) == len(expected) == 518
    for packet, reference in zip(packets, expected):
        frame = decode_message(packet, V30)
        assert frame.frame_number == reference["frame"]
        assert frame.timestamp == reference["ts"]
        assert [b.id for b in frame.rigid_bodies] == [rb[0] for rb in reference["rbs"]]
        assert [b.tracking_valid for b in frame.rigid_bodies] == [rb[4] for rb in reference["rbs"]]
        got = [(*b.position, *b.quaternion, b.mean_error) for b in frame.rigid_bodies]
        want = [(*rb[1], *rb[2], rb[3]) for rb in reference["rbs"]]
        assert np.array_equal(_f32_bits(got), _f32_bits(want))


def test_reencoding_captured_packets_is_byte_identical():
    frames = [*_stream_packets(), _packet("mocapframe_packet_v3.bin"), _packet("mocapframe_packet_occluded_v3.bin")]
    for packet in frames:
        assert encode_frame_of_data(decode_message(packet, V30), V30) == packet
    assert encode_model_definitions(decode_message(_packet("modeldef_packet_v3.bin"), V30), V30) == \
        _packet("modeldef_packet_v3.bin")
    assert encode_connect("NatNetLib", (3, 0, 0, 0), (3, 0, 0, 0)) == _packet("connect_packet_v3.bin")
    assert encode_connect("NatNetLib", (3, 0, 0, 0), (3, 0, 0, 0), discovery=True) == \
        _packet("discovery_packet_v3.bin")
    assert encode_echo_request(0x109A664E) == _packet("echorequest_packet_v3.bin")
    assert encode_echo_response(0x109A664E, 0x0149CDE48504) == _packet("echoresponse_packet_v3.bin")
    assert encode_request(MessageId.REQUEST_MODELDEF) == _packet("requestmodeldef_packet_v3.bin")
    # The captured SERVERINFO name field holds stale bytes after its NUL; the fields survive.
    info = decode_message(_packet("serverinfo_packet_v3.bin"))
    reencoded = encode_server_info(info)
    assert decode_message(reencoded) == info and len(reencoded) == len(_packet("serverinfo_packet_v3.bin"))


def test_real_rigid_bodies_survive_a_41_round_trip():
    for packet in _stream_packets()[::37]:
        real = decode_message(packet, V30)
        again = decode_message(encode_frame_of_data(FrameOfData(
            frame_number=real.frame_number, rigid_bodies=real.rigid_bodies, timestamp=real.timestamp), V41), V41)
        assert again.rigid_bodies == real.rigid_bodies
        assert (again.frame_number, again.timestamp) == (real.frame_number, real.timestamp)
        assert np.array_equal(_f32_bits([b.position for b in again.rigid_bodies]),
                              _f32_bits([b.position for b in real.rigid_bodies]))


# ----------------------------------------------------------------------------- 4.x layout


def _rich_frame(version) -> FrameOfData:
    # Dyadic values: exact in float32, so equality after a round trip is exact.
    body = RigidBody(3, (1.0, 2.0, -3.5), (0.0, 0.625, 0.0, 0.75), 2.0**-10, 1)
    marker = LabeledMarker((3 << 16) | 2, (0.25, 0.5, 0.75), 2.0**-6, 0x0A, 2.0**-12)
    return FrameOfData(
        frame_number=4242,
        marker_sets=(MarkerSet("quad", ((1.0, 2.0, 3.0), (4.0, 5.0, 6.0))), MarkerSet("all", ())),
        unlabeled_markers=((0.5, 0.5, 0.5),) * 3,
        rigid_bodies=(body, RigidBody(4, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, 0)),
        skeletons=(Skeleton(9, (body, body)),),
        assets=(Asset(11, (body,), (marker, marker)),) if version >= V41 else (),
        labeled_markers=(marker,) * 3,
        force_plates=(AnalogData(1, ((1.0, 2.0), (3.0,))),),
        devices=(AnalogData(2, ((0.5,) * 4,)),),
        timecode=7, timecode_subframe=1, timestamp=35.35,
        camera_mid_exposure_ticks=10, camera_data_received_ticks=20, transmit_ticks=30,
        precision_timestamp_secs=1_700_000_000 if version >= V41 else 0,
        precision_timestamp_frac_secs=123 if version >= V41 else 0, params=2)


def test_41_frame_round_trip_and_byte_counts():
    frame = _rich_frame(V41)
    packet = encode_frame_of_data(frame, V41)
    assert decode_message(packet, V41) == frame
    # Walk the packet independently: each section is count (i32), byte count (i32), items.
    expected_sections = [
        ("marker sets", 2, (len("quad") + 1 + 4 + 2 * 12) + (len("all") + 1 + 4)),
        ("unlabeled", 3, 3 * 12),
        ("rigid bodies", 2, 2 * 38),
        ("skeletons", 1, 4 + 4 + 2 * 38),
        ("assets", 1, 4 + 4 + 38 + 4 + 2 * 26),
        ("labeled", 3, 3 * 26),
        ("force plates", 1, 4 + 4 + (4 + 2 * 4) + (4 + 4)),
        ("devices", 1, 4 + 4 + (4 + 4 * 4)),
    ]
    message_id, size = struct.unpack_from("<HH", packet)
    assert (message_id, size) == (MessageId.FRAMEOFDATA, len(packet) - 4)
    offset = 4 + 4
    for name, count, size in expected_sections:
        assert struct.unpack_from("<ii", packet, offset) == (count, size), name
        offset += 8 + size
    # Suffix: timecode, subframe, timestamp, three stamps, precision secs and fraction, params, end tag.
    assert struct.unpack_from("<IIdQQQIIHi", packet, offset) == (7, 1, 35.35, 10, 20, 30, 1_700_000_000, 123, 2, 0)
    assert offset + struct.calcsize("<IIdQQQIIHi") == len(packet)


def test_30_frame_round_trip_has_no_byte_counts():
    frame = _rich_frame(V30)
    packet = encode_frame_of_data(frame, V30)
    assert decode_message(packet, V30) == frame
    assert len(encode_frame_of_data(_rich_frame(V30), V40)) == len(packet)
    # 4.1 adds a byte count to each of the 7 sections, an empty asset section (count and byte
    # count) and the precision timestamp (two u32).
    assert len(encode_frame_of_data(frame, V41)) - len(packet) == 7 * 4 + 8 + 8
    with pytest.raises(ValueError, match="assets"):
        encode_frame_of_data(_rich_frame(V41), V30)


def test_rigid_body_description_grows_with_version():
    body = RigidBodyDescription("red", 1, -1, (0.125, 0.25, 0.5), (0.0, 0.0, 0.0, 1.0),
                                ((0.0, 0.0625, 0.0), (0.0625, 0.0, 0.0)), (0, 0), ("red_1", "red_2"))
    model = ModelDefinitions((body,))
    plain = ModelDefinitions((RigidBodyDescription("red", 1, -1, (0.125, 0.25, 0.5), (0.0, 0.0, 0.0, 1.0),
                                                   body.marker_positions, body.marker_labels),))
    sizes = {v: len(encode_model_definitions(model if v >= V40 else plain, v)) for v in (V30, V40, V41, V42)}
    assert sizes[V40] - sizes[V30] == len("red_1\0red_2\0")        # 4.0: marker names
    assert sizes[V41] - sizes[V40] == 4                           # 4.1: description byte count
    assert sizes[V42] - sizes[V41] == 16                          # 4.2: offset quaternion
    rotated = ModelDefinitions((RigidBodyDescription("red", 1, offset_quaternion=(0.0, 0.0, 0.625, 0.75)),))
    assert decode_message(encode_model_definitions(rotated, V42), V42) == rotated
    with pytest.raises(ValueError, match="4.2"):
        encode_model_definitions(rotated, V41)
    for v in (V40, V41, V42):
        assert decode_message(encode_model_definitions(model, v), v) == model
    assert decode_message(encode_model_definitions(plain, V30), V30) == plain


def test_41_modeldef_skips_unknown_description_types_by_byte_count():
    known = encode_model_definitions(ModelDefinitions((MarkerSetDescription("all", ("a", "b")),)), V41)
    payload = bytearray(known[4:])
    payload[0:4] = struct.pack("<i", 2)
    payload += struct.pack("<ii", 99, 5) + b"\x01\x02\x03\x04\x05"
    decoded = decode_model_definitions(bytes(payload), V41)
    assert decoded == ModelDefinitions((MarkerSetDescription("all", ("a", "b")),))
    with pytest.raises(NatNetDecodeError, match="unknown data description type 99"):
        decode_model_definitions(struct.pack("<ii", 1, 99), V30)


def test_version_is_required_and_checked():
    packet = encode_frame_of_data(FrameOfData(frame_number=1), V30)
    with pytest.raises(NatNetDecodeError, match="SERVERINFO"):
        decode_message(packet)
    with pytest.raises(NatNetDecodeError, match="NatNet 2.9 is not supported"):
        decode_message(packet, (2, 9))
    # A 4.1 frame read with the 3.0 layout is not silently accepted as the same frame.
    rich = encode_frame_of_data(_rich_frame(V41), V41)
    try:
        misread = decode_message(rich, V30)
    except NatNetDecodeError:
        misread = None
    assert misread != _rich_frame(V41)


# ----------------------------------------------------------------------------- property round trips

_f32 = st.floats(width=32, allow_nan=False)
_vec3 = st.tuples(_f32, _f32, _f32)
_quat = st.tuples(_f32, _f32, _f32, _f32)
_i32 = st.integers(-2**31, 2**31 - 1)
_u16 = st.integers(0, 0xFFFF)
_name = st.text(st.characters(blacklist_characters="\0", blacklist_categories=("Cs",)), max_size=12)
_bodies = st.lists(st.builds(RigidBody, _i32, _vec3, _quat, _f32, _u16), max_size=4).map(tuple)
_markers = st.lists(st.builds(LabeledMarker, _i32, _vec3, _f32, _u16, _f32), max_size=4).map(tuple)
_analog = st.lists(st.builds(AnalogData, _i32, st.lists(st.lists(_f32, max_size=3).map(tuple), max_size=3)
                             .map(tuple)), max_size=2).map(tuple)


@st.composite
def _frames(draw, version):
    modern = version >= V41
    return FrameOfData(
        frame_number=draw(_i32),
        marker_sets=tuple(draw(st.lists(st.builds(MarkerSet, _name, st.lists(_vec3, max_size=3).map(tuple)),
                                        max_size=2))),
        unlabeled_markers=tuple(draw(st.lists(_vec3, max_size=3))),
        rigid_bodies=draw(_bodies),
        skeletons=tuple(draw(st.lists(st.builds(Skeleton, _i32, _bodies), max_size=2))),
        assets=tuple(draw(st.lists(st.builds(Asset, _i32, _bodies, _markers), max_size=2))) if modern else (),
        labeled_markers=draw(_markers), force_plates=draw(_analog), devices=draw(_analog),
        timecode=draw(st.integers(0, 2**32 - 1)), timecode_subframe=draw(st.integers(0, 2**32 - 1)),
        timestamp=draw(st.floats(allow_nan=False)),
        camera_mid_exposure_ticks=draw(st.integers(0, 2**64 - 1)),
        camera_data_received_ticks=draw(st.integers(0, 2**64 - 1)),
        transmit_ticks=draw(st.integers(0, 2**64 - 1)),
        precision_timestamp_secs=draw(st.integers(0, 2**32 - 1)) if modern else 0,
        precision_timestamp_frac_secs=draw(st.integers(0, 2**32 - 1)) if modern else 0,
        params=draw(_u16))


_SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.parametrize("version", [V30, V40, V41, V42])
@_SETTINGS
@given(data=st.data())
def test_random_frames_round_trip(version, data):
    frame = data.draw(_frames(version))
    assert decode_message(encode_frame_of_data(frame, version), version) == frame


@st.composite
def _rigid_body_descriptions(draw, version):
    n = draw(st.integers(0, 3))
    return RigidBodyDescription(
        draw(_name), draw(_i32), draw(_i32), draw(_vec3),
        draw(_quat) if version >= V42 else (0.0, 0.0, 0.0, 1.0),
        tuple(draw(st.lists(_vec3, min_size=n, max_size=n))), tuple(draw(st.lists(_i32, min_size=n, max_size=n))),
        tuple(draw(st.lists(_name, min_size=n, max_size=n))) if version >= V40 else ())


@st.composite
def _models(draw, version):
    bodies = _rigid_body_descriptions(version)
    names = st.lists(_name, max_size=3).map(tuple)
    kinds = st.one_of(
        st.builds(MarkerSetDescription, _name, names),
        bodies,
        st.builds(SkeletonDescription, _name, _i32, st.lists(bodies, max_size=2).map(tuple)),
        st.builds(ForcePlateDescription, _i32, _name, _f32, _f32, _vec3,
                  st.lists(_f32, min_size=144, max_size=144).map(tuple),
                  st.lists(_f32, min_size=12, max_size=12).map(tuple), _i32, _i32, names),
        st.builds(DeviceDescription, _i32, _name, _name, _i32, _i32, names),
        st.builds(CameraDescription, _name, _vec3, _quat),
        st.builds(AssetDescription, _name, _i32, _i32, st.lists(bodies, max_size=2).map(tuple),
                  st.lists(st.builds(MarkerDescription, _name, _i32, _vec3, _f32, _u16), max_size=2).map(tuple)),
    )
    return ModelDefinitions(tuple(draw(st.lists(kinds, max_size=4))))


@pytest.mark.parametrize("version", [V30, V40, V41, V42])
@_SETTINGS
@given(data=st.data())
def test_random_model_definitions_round_trip(version, data):
    model = data.draw(_models(version))
    assert decode_message(encode_model_definitions(model, version), version) == model


@_SETTINGS
@given(name=_name.filter(lambda s: len(s.encode()) < 256), app=st.tuples(*[st.integers(0, 255)] * 4),
       natnet=st.sampled_from([(3, 0, 0, 0), (4, 1, 0, 0)]), clock=st.integers(0, 2**64 - 1),
       port=st.integers(0, 65535), multicast=st.booleans(),
       group=st.tuples(*[st.integers(0, 255)] * 4).map(lambda t: ".".join(map(str, t))))
def test_server_info_round_trip(name, app, natnet, clock, port, multicast, group):
    full = ServerInfo(name, app, natnet, clock, port, multicast, group)
    assert decode_message(encode_server_info(full)) == full
    assert decode_message(encode_server_info(ServerInfo(name, app, natnet))) == ServerInfo(name, app, natnet)


# ----------------------------------------------------------------------------- fuzzing: only our error


def _decode_everything(packet: bytes) -> None:
    """Decode as every message type and version; only NatNetDecodeError may escape."""
    for version in (V30, V41, V42):
        try:
            decode_message(packet, version)
        except NatNetDecodeError:
            pass
    if len(packet) >= 4:
        payload = packet[4:]
        for decoder in (decode_frame_of_data, decode_model_definitions):
            for version in (V30, V40, V41, V42):
                try:
                    decoder(payload, version)
                except NatNetDecodeError:
                    pass


def _real_and_synthetic_packets() -> list[tuple[bytes, tuple[int, int]]]:
    """(packet, the NatNet version it was written in)."""
    packets = [(encode_frame_of_data(_rich_frame(V41), V41), V41), (encode_frame_of_data(_rich_frame(V30), V30), V30),
               (encode_model_definitions(ModelDefinitions((
                   RigidBodyDescription("red", 1, marker_positions=((0.0, 0.125, 0.0),), marker_labels=(0,),
                                        marker_names=("m1",)),
                   MarkerSetDescription("red", ("m1",)))), V41), V41)]
    packets += [(_packet(name), V30) for name in ("mocapframe_packet_v3.bin", "mocapframe_packet_occluded_v3.bin",
                                                  "modeldef_packet_v3.bin", "serverinfo_packet_v3.bin")]
    return packets


def test_every_truncation_raises_only_our_error():
    end_tag = 4
    for packet, version in _real_and_synthetic_packets():
        is_frame = struct.unpack_from("<H", packet)[0] == MessageId.FRAMEOFDATA
        for cut in range(len(packet)):
            with pytest.raises(NatNetDecodeError):
                decode_message(packet[:cut], version)
            if cut < 4:
                continue
            honest = packet[:2] + struct.pack("<H", cut - 4) + packet[4:cut]
            _decode_everything(honest)
            # A frame cut anywhere before its optional end tag cannot decode.
            if is_frame and cut < len(packet) - end_tag:
                with pytest.raises(NatNetDecodeError):
                    decode_message(honest, version)


@_SETTINGS
@given(data=st.binary(max_size=400))
def test_random_bytes_raise_only_our_error(data):
    _decode_everything(data)


@_SETTINGS
@given(data=st.data())
def test_bit_flips_of_real_frames_raise_only_our_error(data):
    packet = bytearray(data.draw(st.sampled_from(_real_and_synthetic_packets()))[0])
    for _ in range(data.draw(st.integers(1, 4))):
        index = data.draw(st.integers(0, len(packet) - 1))
        packet[index] ^= 1 << data.draw(st.integers(0, 7))
    _decode_everything(bytes(packet))


def test_huge_counts_fail_fast_with_a_clear_message():
    packet = bytearray(encode_frame_of_data(_rich_frame(V30), V30))
    rigid_body_count_at = 4 + 4 + 4 + sum(len(ms.name) + 1 + 4 + 12 * len(ms.positions)
                                          for ms in _rich_frame(V30).marker_sets) + 4 + 3 * 12
    assert struct.unpack_from("<i", packet, rigid_body_count_at)[0] == 2
    struct.pack_into("<i", packet, rigid_body_count_at, 2**31 - 1)
    with pytest.raises(NatNetDecodeError, match=r"rigid body count 2147483647 needs at least"):
        decode_message(bytes(packet), V30)
    struct.pack_into("<i", packet, rigid_body_count_at, -1)
    with pytest.raises(NatNetDecodeError, match="negative rigid body count"):
        decode_message(bytes(packet), V30)


# ----------------------------------------------------------------------------- frames


def test_y_up_axis_mapping():
    positions, quaternions = motive_to_enu([[1.0, 2.0, 3.0]], [[0.1, 0.2, 0.3, 0.9]], "y")
    assert positions.tolist() == [[1.0, -3.0, 2.0]]
    assert quaternions.tolist() == [[0.1, -0.3, 0.2, 0.9]]
    same_p, same_q = motive_to_enu([1.0, 2.0, 3.0], [0.1, 0.2, 0.3, 0.9], "z")
    assert same_p.tolist() == [1.0, 2.0, 3.0] and same_q.tolist() == [0.1, 0.2, 0.3, 0.9]
    with pytest.raises(ValueError, match="up_axis"):
        motive_to_enu([0, 0, 0], [0, 0, 0, 1], "x")


def test_quaternion_mapping_is_consistent_with_positions():
    rng = np.random.default_rng(7)
    q_motive = Rotation.random(20, random_state=rng).as_quat()    # scalar last: (qx, qy, qz, qw)
    vectors = rng.normal(size=(20, 3))
    rotated_motive = Rotation.from_quat(q_motive).apply(vectors)
    _, q_enu = motive_to_enu(np.zeros((20, 3)), q_motive, "y")
    vectors_enu, _ = motive_to_enu(vectors, q_motive, "y")
    rotated_enu, _ = motive_to_enu(rotated_motive, q_motive, "y")
    # Rotating then mapping equals mapping then rotating with the mapped quaternion.
    assert np.allclose(Rotation.from_quat(q_enu).apply(vectors_enu), rotated_enu, atol=1e-12)
    back_p, back_q = enu_to_motive(vectors_enu, q_enu, "y")
    assert np.allclose(back_p, vectors, atol=0) and np.allclose(back_q, q_motive, atol=0)


def test_yaw_about_motive_up_is_enu_yaw():
    angles = np.linspace(-3.0, 3.0, 13)
    about_y = np.stack([np.zeros_like(angles), np.sin(angles / 2), np.zeros_like(angles), np.cos(angles / 2)], -1)
    _, q_enu = motive_to_enu(np.zeros((13, 3)), about_y, "y")
    assert np.allclose(yaw_from_quaternion(q_enu), angles, atol=1e-12)
    tilted = Rotation.from_euler("ZYX", np.stack([angles, 0.3 * np.ones(13), -0.2 * np.ones(13)], -1)).as_quat()
    assert np.allclose(yaw_from_quaternion(tilted), angles, atol=1e-12)
    assert math.isclose(float(yaw_from_quaternion([0.0, 0.0, 0.0, 1.0])), 0.0)
