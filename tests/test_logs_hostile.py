"""Damaged and hostile log folders (issue 14): replay reads them with warnings or refuses in one line, exit 2.

Each case once ended in a traceback, a hang or gigabytes: a FIFO or /dev/zero as meta.json, JSON nested
100 000 deep, a goal index of 10^30, a zero-byte, corrupt, bombed or malformed meshes.npz, a stored
scenario.yaml nested deep or naming other drones than meta.json.  The folder is a real one, flown by
``pgflow sim`` once per module; each test damages its own copy.
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.logs import read_log

SCENARIO = """\
name: hostile-log
arena: {bounds: [[-3, -3, 0], [3, 3, 3]]}
guidance: {panel_size: 0.5}
buildings:
  - {name: block, shape: box, size: [0.8, 0.8, 1.5], center: [0, 0, 0]}
drones:
  - {name: red, start: [-2, 0.5, 1], goals: [[2, 0.5, 1]]}
  - {name: blue, start: [2, -0.5, 1], goals: [[-2, -0.5, 1]]}
sim: {duration_s: 3}
"""

runner = CliRunner()


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("flown")
    (root / "s.yaml").write_text(SCENARIO, encoding="utf-8")
    result = runner.invoke(app, ["sim", str(root / "s.yaml"), "--out", str(root / "logs")])
    assert result.exit_code in (0, 1), result.output
    (folder,) = (root / "logs").iterdir()
    return folder


@pytest.fixture
def folder(flown, tmp_path) -> Path:
    copy = tmp_path / flown.name
    shutil.copytree(flown, copy)
    return copy


def _replay(folder: Path, *options: str) -> tuple[int, list[str]]:
    result = runner.invoke(app, ["replay", str(folder), *options])
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result.exit_code, result.stderr.splitlines()


def _refused(folder: Path, *options: str) -> str:
    code, lines = _replay(folder, *options)
    assert code == 2, lines
    assert len(lines) == 1, lines
    return lines[0]


# ------------------------------------------------------------------ meta.json

@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
def test_a_fifo_meta_json_is_refused_without_blocking(folder):
    (folder / "meta.json").unlink()
    os.mkfifo(folder / "meta.json")
    assert _refused(folder) == f"{folder / 'meta.json'}: not a regular file; meta.json must be one"


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero here")
def test_meta_json_linked_to_dev_zero_is_not_read(folder):
    (folder / "meta.json").unlink()
    (folder / "meta.json").symlink_to("/dev/zero")
    assert "not a regular file" in _refused(folder)


def test_deeply_nested_meta_json_is_one_line(folder):
    (folder / "meta.json").write_text("[" * 100_000 + "]" * 100_000)
    assert _refused(folder) == f"{folder / 'meta.json'}: not valid JSON: nested too deep"


@pytest.mark.parametrize("change, words", [
    (lambda meta: meta.update(rate_hz=0), "rate_hz 0 out of range"),
    (lambda meta: meta["drones"][1].update(name=meta["drones"][0]["name"]), "drone names missing or repeated"),
    (lambda meta: meta["drones"][0].update(radius=float("nan")), "not finite"),
    (lambda meta: meta.update(bounds=[[0, 0, 0], [0, 1, 1]]), "arena bounds out of range"),
])
def test_a_meta_json_with_impossible_values_is_one_line(folder, change, words):
    meta = json.loads((folder / "meta.json").read_text())
    change(meta)
    (folder / "meta.json").write_text(json.dumps(meta))
    line = _refused(folder)
    assert line.startswith(f"{folder / 'meta.json'}: missing or invalid flight set-up") and words in line, line


# -------------------------------------------------------------------- log.csv

def test_a_huge_goal_index_skips_the_row(folder):
    lines = (folder / "log.csv").read_text().splitlines(keepends=True)
    fields = lines[5].split(",")
    fields[16] = "1" + "0" * 30
    lines[5] = ",".join(fields)
    (folder / "log.csv").write_text("".join(lines))
    code, stderr = _replay(folder)
    assert code == 0
    assert any("skipped 1 unreadable row(s) (line 6)" in line for line in stderr), stderr
    assert len(read_log(folder).t) > 0


# ----------------------------------------------------------------- meshes.npz

def _meshes(folder: Path, **arrays) -> None:
    np.savez(folder / "meshes.npz", names=np.array(["block"]), **arrays)


@pytest.mark.parametrize("damage, words", [
    (lambda f: (f / "meshes.npz").write_bytes(b""), "cannot read the building meshes"),
    (lambda f: (f / "meshes.npz").write_bytes(os.urandom(4096)), "cannot read the building meshes"),
    (lambda f: _meshes(f, vertices_0=np.zeros((3, 3)), faces_0=np.array([[0, 1, 7]])), "not a triangle mesh"),
    (lambda f: _meshes(f, vertices_0=np.zeros((3, 3)), faces_0=np.array([[0, 1, -1]])), "not a triangle mesh"),
    (lambda f: _meshes(f, vertices_0=np.full((3, 3), np.nan), faces_0=np.array([[0, 1, 2]])), "not a triangle mesh"),
    (lambda f: _meshes(f, vertices_0=np.zeros((3, 2)), faces_0=np.array([[0, 1, 2]])), "not a triangle mesh"),
    (lambda f: _meshes(f, vertices_0=np.zeros((3, 3)), faces_0=np.zeros((0, 3), dtype=int)), "not a triangle mesh"),
    (lambda f: _meshes(f, vertices_0=np.zeros((3, 3))), "cannot read the building meshes"),
])
def test_a_damaged_meshes_npz_is_one_line(folder, damage, words):
    damage(folder)
    line = _refused(folder)
    assert line.startswith(f"{folder / 'meshes.npz'}:") and words in line, line


def test_a_zip_bomb_in_meshes_npz_is_refused_before_it_unpacks(folder):
    # 1 GiB of zeros deflates to ~1 MiB; the directory says how large it unpacks
    with zipfile.ZipFile(folder / "meshes.npz", "w", compression=zipfile.ZIP_DEFLATED) as archive:
        with archive.open("vertices_0.npy", "w", force_zip64=True) as member:
            zeros = bytes(1 << 20)
            for _ in range(1024):
                member.write(zeros)
    line = _refused(folder)
    assert "unpack to 1,073,741,824 bytes, over the 256 MiB limit" in line, line


# -------------------------------------------------------------- scenario.yaml

def test_a_stored_scenario_nested_deep_is_a_warning_for_plots_and_a_refusal_for_resimulate(folder, tmp_path):
    (folder / "scenario.yaml").write_text("name: x\nextra: " + "[" * 100_000 + "]" * 100_000 + "\n")
    code, stderr = _replay(folder, "--plot", str(tmp_path / "p.png"))
    assert code == 0 and any("nested deeper than 64 levels" in line for line in stderr), stderr
    code, stderr = _replay(folder, "--resimulate")
    assert code == 2 and "Traceback" not in "\n".join(stderr)


def test_a_stored_scenario_with_other_drones_is_refused_under_resimulate(folder):
    text = (folder / "scenario.yaml").read_text()
    (folder / "scenario.yaml").write_text(text.replace("name: blue", "name: green"))
    code, stderr = _replay(folder, "--resimulate")
    assert code == 2, stderr
    assert any("its drones (red, green) are not the flight's (red, blue) in meta.json" in line for line in stderr), stderr


def test_an_array_header_claiming_more_than_its_member_holds_is_refused(folder):
    import io

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (10**12, 3)})
    with zipfile.ZipFile(folder / "meshes.npz", "w") as archive:
        archive.writestr("names.npy", _npy(np.array(["block"])))
        archive.writestr("vertices_0.npy", header.getvalue() + bytes(72))
        archive.writestr("faces_0.npy", _npy(np.array([[0, 1, 2]])))
    line = _refused(folder)
    assert "vertices_0.npy claims 24,000,000,000,000 bytes of data" in line, line


def _npy(array: np.ndarray) -> bytes:
    import io

    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()
