"""The on-disk cache: hits and misses, digest sensitivity, damaged entries, failed writes, the size bound."""

import io
import json
import logging
import os
import pickle
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

import pgflow_cli
from pgflow_cli import cache
from pgflow_cli.cache import cache_dir, cached, digest, source_digest
from pgflow_cli.guidance import build as guidance_build
from pgflow_cli.scenario import GuidanceConfig

KIND = "solver"


class Builder:
    """A build function that counts its calls and returns a fresh dict of arrays each time."""

    def __init__(self, payload_bytes: int = 0):
        self.calls = 0
        self.payload_bytes = payload_bytes

    def __call__(self) -> dict:
        self.calls += 1
        rng = np.random.default_rng(self.calls)
        return {"inverse": rng.normal(size=(7, 7)), "blocks": np.arange(12, dtype=np.int32).reshape(3, 4),
                "mask": rng.random(5) > 0.5, "scale": np.float32(0.25), "calls": self.calls,
                "padding": bytes(self.payload_bytes)}


def same(a: dict, b: dict) -> bool:
    return (a.keys() == b.keys()
            and all(np.array_equal(a[k], b[k]) and np.asarray(a[k]).dtype == np.asarray(b[k]).dtype for k in a))


@pytest.fixture
def root(tmp_path, monkeypatch) -> Path:
    folder = tmp_path / "cache"
    monkeypatch.setenv("PGFLOW_CACHE_DIR", str(folder))
    return folder


def warnings_of(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "pgflow_cli.cache" and r.levelno >= logging.WARNING]


# ------------------------------------------------------------------ hits and misses

def test_miss_then_hit_builds_once_and_returns_an_equal_object(root, caplog):
    build = Builder()
    key = digest("scene", np.eye(3))
    with caplog.at_level(logging.DEBUG, logger="pgflow_cli.cache"):
        first = cached(KIND, key, build)
        second = cached(KIND, key, build)
    assert build.calls == 1
    assert first["calls"] == second["calls"] == 1
    assert same(first, second)
    assert second is not first
    assert (root / KIND / f"{key}.npz").is_file()
    assert warnings_of(caplog) == []  # a plain miss is not worth a warning


def test_other_keys_and_kinds_are_separate_entries(root):
    build = Builder()
    a = cached(KIND, digest(1), build)
    b = cached(KIND, digest(2), build)
    c = cached("other", digest(1), build)
    assert build.calls == 3
    assert [a["calls"], b["calls"], c["calls"]] == [1, 2, 3]
    assert cached(KIND, digest(2), build)["calls"] == 2
    assert sorted(p.name for p in root.iterdir()) == ["other", KIND]


def test_a_hit_refreshes_the_entry_time(root):
    key = digest("touch")
    cached(KIND, key, Builder())
    path = root / KIND / f"{key}.npz"
    os.utime(path, (1000.0, 1000.0))
    cached(KIND, key, Builder())
    assert path.stat().st_mtime > 1e9


def test_entries_are_numbers_only_npz_files(root):
    key = digest("format")
    cached(KIND, key, Builder())
    with np.load(root / KIND / f"{key}.npz", allow_pickle=False) as entry:   # no member needs a pickle
        members = {name: entry[name] for name in entry.files}
    assert sorted(members) == ["a0", "a1", "a2", "a3", "a4", "layout"]
    assert all(array.dtype.kind in "biufc" for array in members.values())
    layout = json.loads(members["layout"].tobytes())
    assert layout["format"] == cache.FORMAT_VERSION and layout["object"]["d"][4] == [{"s": "calls"}, {"i": "1"}]


def test_an_array_held_twice_is_stored_once_and_comes_back_shared(root):
    factors = np.arange(12.0).reshape(3, 4)
    key = digest("shared")
    cached(KIND, key, lambda: {"factors": factors, "kernel": (factors, factors.T, np.ones(2))})
    with np.load(root / KIND / f"{key}.npz", allow_pickle=False) as entry:
        assert sorted(entry.files) == ["a0", "a1", "a2", "layout"]      # factors once, its transpose, the ones
    back = cached(KIND, key, lambda: pytest.fail("a hit builds nothing"))
    assert back["kernel"][0] is back["factors"] and np.array_equal(back["factors"], factors)
    np.testing.assert_array_equal(back["kernel"][1], factors.T)


def test_bad_kind_or_key_is_refused(root):
    for kind, key in (("../up", "k"), ("a/b", "k"), ("", "k"), (KIND, ".hidden"), (KIND, "a/../b"), (KIND, "")):
        with pytest.raises(ValueError):
            cached(kind, key, Builder())
    assert not root.exists()


# ------------------------------------------------------------------ folder and switch

def test_cache_dir_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("PGFLOW_CACHE_DIR", str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine"
    monkeypatch.delenv("PGFLOW_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "pgflow"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "pgflow"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache_dir() == tmp_path / "home" / ".cache" / "pgflow"


@pytest.mark.parametrize("value", ["", "off", "OFF", " off "])
def test_disabled_builds_every_time_and_writes_nothing(tmp_path, monkeypatch, value):
    monkeypatch.setenv("PGFLOW_CACHE_DIR", value)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    assert cache_dir() is None
    build = Builder()
    results = [cached(KIND, digest("same"), build) for _ in range(3)]
    assert build.calls == 3
    assert [r["calls"] for r in results] == [1, 2, 3]
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ digest

def test_digest_is_deterministic_hex():
    parts = ("city", np.linspace(0.0, 1.0, 9).reshape(3, 3), 0.3, 7, True, None, b"\x00\x01", [1, (2.0, "x")])
    assert digest(*parts) == digest(*parts)
    assert len(digest(*parts)) == 64 and int(digest(*parts), 16) >= 0


def test_digest_counts_dtype_shape_and_every_byte():
    values = np.arange(6, dtype=np.float64)
    base = digest(values)
    assert digest(values.astype(np.float32)) != base
    # the same bytes read as another dtype or laid out in another shape
    assert digest(values.view(np.int64)) != base
    assert values.reshape(2, 3).tobytes() == values.tobytes()
    shapes = {digest(values.reshape(s)) for s in [(6,), (2, 3), (3, 2), (1, 6), (6, 1)]}
    assert len(shapes) == 5
    changed = values.copy()
    changed.view(np.uint8)[17] ^= 1
    assert digest(changed) != base
    assert digest(values.copy()) == base
    # values count, not memory layout: a strided view digests as its contiguous copy
    grid = np.arange(24.0).reshape(4, 6)
    assert digest(grid[:, ::2]) == digest(np.ascontiguousarray(grid[:, ::2]))
    assert digest(grid.T) == digest(grid.T.copy()) != digest(grid)
    assert digest(np.zeros((0, 3))) != digest(np.zeros((3, 0)))


def test_digest_counts_order_and_boundaries_of_parts():
    assert digest("a", "b") != digest("b", "a")
    assert digest("ab", "c") != digest("a", "bc")
    # would collide if a part's end were told only by the next part's type tag ("s")
    assert digest("as", "b") != digest("a", "sb")
    assert digest(b"y", b"") != digest(b"", b"y")
    assert digest(("a", "b")) != digest("a", "b")
    assert digest((1, 2), 3) != digest(1, (2, 3))
    assert digest([1, 2]) == digest((1, 2))
    assert digest(np.arange(3), np.arange(3, 6)) != digest(np.arange(3, 6), np.arange(3))
    assert digest(np.arange(2), np.arange(4)) != digest(np.arange(4), np.arange(2))


def test_digest_tells_types_and_exact_float_values_apart():
    distinct = [1, True, 1.0, "1", b"1", None, 0, False, 0.0, -0.0, "", b"", (), 0.1, 0.1 + 2**-56 * 3]
    assert len({digest(p) for p in distinct}) == len(distinct)
    # numpy scalars digest as the Python scalar of the same value
    assert digest(np.int64(3), np.float64(0.5), np.bool_(True)) == digest(3, 0.5, True)
    assert digest(np.float32(0.1)) == digest(float(np.float32(0.1))) != digest(0.1)


def test_digest_mixes_in_the_versions(monkeypatch):
    before = digest("scene")
    monkeypatch.setattr(pgflow_cli, "__version__", "99.0.0")
    after_pgflow = digest("scene")
    monkeypatch.setattr(np, "__version__", "99.0.0")
    after_numpy = digest("scene")
    monkeypatch.setattr(cache, "FORMAT_VERSION", cache.FORMAT_VERSION + 1)
    after_format = digest("scene")
    assert len({before, after_pgflow, after_numpy, after_format}) == 4


def test_digest_refuses_what_it_cannot_hash_faithfully():
    for part in ({"a": 1}, {1, 2}, object(), np.array([object()]), np.zeros(2, dtype=[("x", "f8")])):
        with pytest.raises(TypeError):
            digest(part)


# ------------------------------------------------------------------ the guidance response's key

@pytest.fixture
def numerics(tmp_path) -> list[Path]:
    """Copies of the folders whose source builds a guidance response (flow/, guidance/), to edit freely."""
    copies = []
    for folder in guidance_build.numerics_folders():
        copies.append(tmp_path / folder.name)
        shutil.copytree(folder, copies[-1], ignore=shutil.ignore_patterns("__pycache__"))
    return copies


def test_the_source_digest_counts_every_file_its_name_and_its_place(numerics):
    assert [folder.name for folder in numerics] == ["flow", "guidance"]
    base = source_digest(*numerics)
    assert base == guidance_build.code_digest()        # only names inside the folders count, not where they lie
    files = sorted(path for folder in numerics for path in folder.rglob("*.py"))
    assert {"kernel.py", "law.py", "onsets.py", "responses.py", "build.py"} <= {path.name for path in files}
    digests = set()
    for path in files:
        source = path.read_bytes()
        path.write_bytes(source + b"\n")
        digests.add(source_digest(*numerics))
        path.write_bytes(source)
    assert len(digests) == len(files) and base not in digests
    assert source_digest(*numerics) == base
    law, onsets = numerics[1] / "law.py", numerics[1] / "onsets.py"
    (numerics[1] / "extra.py").write_text("")
    assert source_digest(*numerics) != base             # a new module
    (numerics[1] / "extra.py").unlink()
    onsets.rename(numerics[1] / "sources.py")
    assert source_digest(*numerics) != base             # a renamed one
    (numerics[1] / "sources.py").rename(onsets)
    law_source, onsets_source = law.read_bytes(), onsets.read_bytes()
    law.write_bytes(law_source + onsets_source[-40:])
    onsets.write_bytes(onsets_source[:-40])
    assert source_digest(*numerics) != base             # code moved from one module to another


def test_an_edit_of_the_numerics_gives_the_guidance_response_another_key(numerics, monkeypatch):
    triangles = np.array([[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]])
    config = GuidanceConfig()
    monkeypatch.setattr(guidance_build, "numerics_folders", lambda: tuple(numerics))
    guidance_build.code_digest.cache_clear()
    try:
        base = guidance_build.response_key(triangles, config, "coupled", np.float64)
        assert guidance_build.response_key(triangles.copy(), GuidanceConfig(), "coupled", np.float64) == base
        others = {guidance_build.response_key(triangles + 1e-9, config, "coupled", np.float64),
                  guidance_build.response_key(triangles, GuidanceConfig(speed=0.6), "coupled", np.float64),
                  guidance_build.response_key(triangles, config, "exact", np.float64),
                  guidance_build.response_key(triangles, config, "coupled", np.float32)}
        for folder, name in ((numerics[0], "kernel.py"), (numerics[1], "responses.py")):
            path = folder / name
            path.write_bytes(path.read_bytes() + b"# edited\n")
            guidance_build.code_digest.cache_clear()
            others.add(guidance_build.response_key(triangles, config, "coupled", np.float64))
        assert len(others) == 6 and base not in others
    finally:
        guidance_build.code_digest.cache_clear()


# ------------------------------------------------------------------ damaged entries

def _truncated(data: bytes) -> bytes:
    return data[:len(data) // 2]


def _flipped(data: bytes) -> bytes:
    # the zip's end-of-central-directory record is its last 22 bytes: break its signature
    return data[:-22] + b"\xff" + data[-21:]


def _members(data: bytes, **replaced: bytes) -> bytes:
    """The entry ``data`` (an npz) with some members' .npy bytes replaced."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as old, zipfile.ZipFile(out, "w") as new:
        for name in old.namelist():
            new.writestr(name, replaced.get(name.removesuffix(".npy"), old.read(name)))
    return out.getvalue()


def _npy(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=allow_pickle)
    return buffer.getvalue()


def _layout(obj: object) -> bytes:
    return _npy(np.frombuffer(json.dumps(obj).encode(), dtype=np.uint8))


@pytest.mark.parametrize("damage", [
    _truncated, _flipped, lambda data: b"", lambda data: b"not a cache entry at all",
    # a well-formed pickle where the entry should be (format 1, or planted)
    lambda data: pickle.dumps({"calls": -1}),
    # a layout of another format version, one that is not JSON, one naming a class outside pgflow
    lambda data: _members(data, layout=_layout({"format": cache.FORMAT_VERSION + 1, "object": None})),
    lambda data: _members(data, layout=_npy(np.frombuffer(b"{not json", dtype=np.uint8))),
    lambda data: _members(data, layout=_layout({"format": cache.FORMAT_VERSION,
                                                "object": {"o": "os:system", "v": {}}})),
    # an object array member (np.load would need a pickle to read it)
    lambda data: _members(data, a0=_npy(np.array([{"calls": -1}], dtype=object), allow_pickle=True)),
], ids=["truncated", "bad-zip", "empty", "garbage", "pickle", "other-format", "bad-json", "foreign-class",
        "object-array"])
def test_a_damaged_entry_is_rebuilt_and_overwritten(root, caplog, damage):
    build = Builder()
    key = digest("damaged")
    cached(KIND, key, build)
    path = root / KIND / f"{key}.npz"
    path.write_bytes(damage(path.read_bytes()))
    with caplog.at_level(logging.WARNING, logger="pgflow_cli.cache"):
        rebuilt = cached(KIND, key, build)
    assert build.calls == 2 and rebuilt["calls"] == 2
    assert len(warnings_of(caplog)) == 1 and str(path) in warnings_of(caplog)[0]
    caplog.clear()
    again = cached(KIND, key, build)
    assert build.calls == 2 and same(again, rebuilt)
    assert warnings_of(caplog) == []


# ------------------------------------------------------------------ failed writes

@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root ignores directory permissions")
def test_a_read_only_folder_still_returns_the_object(root, caplog):
    (root / KIND).mkdir(parents=True)
    (root / KIND).chmod(0o500)
    try:
        build = Builder()
        with caplog.at_level(logging.WARNING, logger="pgflow_cli.cache"):
            first = cached(KIND, digest("ro"), build)
            second = cached(KIND, digest("ro"), build)
        assert [first["calls"], second["calls"]] == [1, 2]
        assert list((root / KIND).iterdir()) == []
        assert len(warnings_of(caplog)) == 2
    finally:
        (root / KIND).chmod(0o700)


def test_a_cache_path_that_is_a_file_still_returns_the_object(tmp_path, monkeypatch, caplog):
    blocker = tmp_path / "not-a-folder"
    blocker.write_bytes(b"x")
    monkeypatch.setenv("PGFLOW_CACHE_DIR", str(blocker))
    build = Builder()
    with caplog.at_level(logging.WARNING, logger="pgflow_cli.cache"):
        obj = cached(KIND, digest("blocked"), build)
    assert obj["calls"] == 1 and obj["inverse"].shape == (7, 7)
    assert any("cannot write" in m for m in warnings_of(caplog))
    assert blocker.read_bytes() == b"x"


def test_a_result_with_code_in_it_is_returned_and_leaves_no_file(root, caplog):
    def build():
        return {"weights": np.ones(3), "callback": lambda: None}

    with caplog.at_level(logging.WARNING, logger="pgflow_cli.cache"):
        obj = cached(KIND, digest("lambda"), build)
    assert np.array_equal(obj["weights"], np.ones(3))
    assert any("cannot write" in m for m in warnings_of(caplog))
    assert list((root / KIND).iterdir()) == []


# ------------------------------------------------------------------ temporary files and the size bound

def test_writes_leave_no_temporary_files(root):
    for k in range(4):
        cached(KIND, digest(k), Builder())
    cached(KIND, digest(0), Builder())
    names = sorted(p.name for p in (root / KIND).iterdir())
    assert names == sorted(f"{digest(k)}.npz" for k in range(4))


def test_stale_temporary_files_are_removed_and_fresh_ones_kept(root):
    folder = root / KIND
    folder.mkdir(parents=True)
    stale, fresh = folder / ".abc.killed.tmp", folder / ".abc.writing.tmp"
    stale.write_bytes(b"half")
    fresh.write_bytes(b"half")
    old = os.stat(fresh).st_mtime - cache.STALE_TEMP_S - 60.0
    os.utime(stale, (old, old))
    cached(KIND, digest("tidy"), Builder())
    assert not stale.exists() and fresh.exists()


def test_the_size_bound_evicts_the_least_recently_used_entries(root, monkeypatch):
    build = Builder(payload_bytes=4000)
    keys = {name: digest(name) for name in "abcde"}
    paths = {name: root / KIND / f"{key}.npz" for name, key in keys.items()}
    for name in "abc":
        cached(KIND, keys[name], build)
    entry = paths["a"].stat().st_size
    assert entry > 4000 and all(abs(paths[n].stat().st_size - entry) < 100 for n in "abc")
    monkeypatch.setattr(cache, "MAX_KIND_BYTES", int(3.5 * entry))
    for age, name in enumerate("abc"):
        os.utime(paths[name], (1000.0 + age, 1000.0 + age))
    cached(KIND, keys["a"], build)  # a hit: "a" is now the most recently used
    assert build.calls == 3
    cached(KIND, keys["d"], build)  # four entries: over the bound, "b" is the oldest
    assert [n for n in "abcd" if paths[n].exists()] == ["a", "c", "d"]
    assert sum(p.stat().st_size for p in (root / KIND).iterdir()) <= cache.MAX_KIND_BYTES
    # an evicted entry is simply rebuilt
    assert cached(KIND, keys["b"], build)["calls"] == 5
    assert [n for n in "abcd" if paths[n].exists()] == ["a", "b", "d"]
    # an entry larger than the whole bound is kept alone rather than thrown away at once
    monkeypatch.setattr(cache, "MAX_KIND_BYTES", entry // 2)
    cached(KIND, keys["e"], build)
    assert [p.name for p in (root / KIND).iterdir()] == [paths["e"].name]
    assert cached(KIND, keys["e"], build)["calls"] == 6


def test_the_size_bound_is_per_kind(root, monkeypatch):
    build = Builder(payload_bytes=4000)
    cached("other", digest("kept"), build)
    entry = next((root / "other").iterdir()).stat().st_size
    monkeypatch.setattr(cache, "MAX_KIND_BYTES", int(1.5 * entry))
    for k in range(3):
        cached(KIND, digest(k), build)
    assert len(list((root / KIND).iterdir())) == 1
    assert len(list((root / "other").iterdir())) == 1


def test_the_suite_caches_in_a_private_temporary_folder(tmp_path_factory):
    # set by the session fixture in conftest.py: no test writes to the user's home cache
    assert cache_dir() is not None
    assert tmp_path_factory.getbasetemp() in cache_dir().parents


# ------------------------------------------------------------------ no code from the cache folder

class Planted:
    """A pickle that runs code when it is loaded: it writes the file it names."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "the planted pickle ran"))


def test_a_planted_pickle_never_runs(root, tmp_path, caplog):
    marker = tmp_path / "ran.txt"
    key = digest("planted")
    (root / KIND).mkdir(parents=True, mode=0o700)
    root.chmod(0o700)
    format_1 = b"pgflow-cache\0" + (1).to_bytes(4, "little")     # the header format 1 entries began with
    for name in (f"{key}.npz", f"{key}.pickle"):        # where an entry is read, and where format 1 kept it
        (root / KIND / name).write_bytes(format_1 + pickle.dumps(Planted(marker)))
    build = Builder()
    with caplog.at_level(logging.WARNING, logger="pgflow_cli.cache"):
        obj = cached(KIND, key, build)
    assert not marker.exists() and build.calls == 1 and obj["calls"] == 1
    assert any("not a readable entry" in m for m in warnings_of(caplog))
    assert not (root / KIND / f"{key}.pickle").exists()      # format 1 entries are tidied away, never read
    assert cached(KIND, key, build)["calls"] == 1 and not marker.exists()


@pytest.mark.skipif(os.name != "posix", reason="POSIX owners and modes")
@pytest.mark.parametrize("where", ["root", "kind", "entry"])
def test_a_folder_or_entry_others_may_write_is_not_used(root, caplog, where):
    build = Builder()
    key = digest("shared")
    cached(KIND, key, build)
    place = {"root": root, "kind": root / KIND, "entry": root / KIND / f"{key}.npz"}[where]
    place.chmod(place.stat().st_mode | 0o022)
    with caplog.at_level(logging.WARNING, logger="pgflow_cli.cache"):
        again = cached(KIND, key, build)
    assert build.calls == 2 and again["calls"] == 2
    assert any(str(place) in m and "others may write it" in m for m in warnings_of(caplog))


@pytest.mark.skipif(os.name != "posix", reason="POSIX owners and modes")
def test_a_folder_owned_by_someone_else_is_not_used(root, caplog, monkeypatch):
    build = Builder()
    cached(KIND, digest("theirs"), build)
    owner = root.stat().st_uid
    monkeypatch.setattr(os, "geteuid", lambda: owner + 1)     # as seen by another user
    with caplog.at_level(logging.WARNING, logger="pgflow_cli.cache"):
        assert cached(KIND, digest("theirs"), build)["calls"] == 2
    assert any(f"owned by uid {owner}" in m for m in warnings_of(caplog))


def test_a_new_cache_folder_is_the_users_alone(root):
    cached(KIND, digest("new"), Builder())
    if os.name == "posix":
        assert root.stat().st_mode & 0o777 == 0o700 and (root / KIND).stat().st_mode & 0o777 == 0o700


@pytest.mark.parametrize("solver", ["exact", "coupled", "scale"])
def test_every_guidance_response_reads_back_from_numbers_and_flies_alike(root, solver):
    from pgflow_cli.guidance import Guidance
    from pgflow_cli.scenario import load_scenario

    plan = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "paper_s1_hexagon.yaml")
    plan = plan.model_copy(update={"guidance": plan.guidance.model_copy(update={"solver": solver})})
    built = Guidance.from_scenario(plan)
    entries = list((root / "guidance").iterdir())
    assert len(entries) == 1 and entries[0].suffix == ".npz"
    stamp = entries[0].stat().st_mtime_ns
    os.utime(entries[0], ns=(stamp - 10**9, stamp - 10**9))
    read = Guidance.from_scenario(plan)
    assert entries[0].stat().st_mtime_ns > stamp - 10**9          # it was read (a hit refreshes the time)
    positions, goals = np.array([[-3.0, 2.0, 1.0], [3.0, 2.2, 1.2]]), np.array([[3.0, 2.0, 1.0], [-3.0, 2.0, 1.0]])
    np.testing.assert_array_equal(read.commands(positions, goals), built.commands(positions, goals))
