"""The real NatNet captures the tests read: vendored in tests/fixtures/natnet, BSD-3, their licence beside them.

They ship with the repository, so the tests that read them never skip: a missing file is a failure
(:func:`fixtures_dir` names it).  See tests/fixtures/natnet/README.md for what each file is.
"""

from __future__ import annotations

from pathlib import Path

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "natnet"
LICENCE = "LICENSE-python_natnet"
SINGLE = "v3-motive-2.1"
STREAM = "v3-motive-2.1-stream"
#: the first 217 lines of OptiTrack's SampleClient printout of the capture session (all the tests compare with)
SAMPLE_CLIENT = f"{SINGLE}/SampleClient_output_head.txt"
SINGLE_PACKETS = ("connect_packet_v3.bin", "discovery_packet_v3.bin", "echorequest_packet_v3.bin",
                  "echoresponse_packet_v3.bin", "mocapframe_packet_occluded_v3.bin", "mocapframe_packet_v3.bin",
                  "modeldef_packet_v3.bin", "requestmodeldef_packet_v3.bin", "serverinfo_packet_v3.bin")
STREAM_PACKETS = 518


def needed_files() -> list[str]:
    """Every file the NatNet tests read, relative to the fixtures folder (the licence included)."""
    return [LICENCE, "README.md", SAMPLE_CLIENT, *(f"{SINGLE}/{name}" for name in SINGLE_PACKETS),
            f"{STREAM}/expected_rigid_bodies.json", *(f"{STREAM}/{i:04d}.bin" for i in range(STREAM_PACKETS))]


def missing_files(root: Path = FIXTURES) -> list[str]:
    return [name for name in needed_files() if not (root / name).is_file()]


def fixtures_dir(root: Path = FIXTURES) -> Path:
    """The fixtures folder, once every file the tests need is seen there; FileNotFoundError naming the missing ones."""
    missing = missing_files(root)
    if missing:
        shown = ", ".join(missing[:3]) + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
        raise FileNotFoundError(f"NatNet capture fixtures missing under {root}: {shown}")
    return root
