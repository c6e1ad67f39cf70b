"""The set-up without a dense matrix (flow.hierarchical) against the dense path and the analytic sphere flow.

The tree factorization must solve as the dense LU does to its truncation
(flow.hierarchical.TOLERANCE), on one body (a sphere, split only by
bisection) and on several with the ground (split between bodies first); its
float32 per-step form must apply the same inverse (its compiled twins are
tests/test_compiled.py's); and it must never hold
anything of the size of the dense matrix.
"""

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pgflow_cli.bench import bench_scene
from pgflow_cli.flow import FAR_FIELD_FACTOR, HierarchicalSolver, PanelSolver
from pgflow_cli.flow.batched import body_labels
from pgflow_cli.flow.hierarchical import TOLERANCE, Assembler, panel_tree
from pgflow_cli.guidance.responses import CoupledResponse
from pgflow_cli.scenario.models import GuidanceConfig


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=3)         # 1280 faces: one body, four leaves


@pytest.fixture(scope="module")
def three_buildings():
    return bench_scene(3, 2, seed=5).triangles


def _relative(got: np.ndarray, expected: np.ndarray) -> float:
    return float(np.linalg.norm(got - expected) / np.linalg.norm(expected))


@pytest.mark.parametrize("case", ["sphere", "buildings"])
def test_the_tree_solves_as_the_dense_lu_does(case, sphere, three_buildings):
    triangles, ground = (sphere.triangles, False) if case == "sphere" else (three_buildings, True)
    dense = PanelSolver(triangles, ground=ground)
    tree = HierarchicalSolver(triangles, ground=ground, leaf=128)
    assert len(tree) == len(dense) and tree.dropped == dense.dropped
    assert len(tree.ranks) >= 4                                          # bodies split, and split again
    # every coupling really is of low rank: under half its smaller side (a one-factor block would be all of it)
    assert max(max(r) for r in tree.ranks) < 128
    rhs = np.random.default_rng(3).normal(size=(6, len(dense)))
    # truncation, plus the assembly's tier boundaries (a pair at exactly 3 panel radii may take either rule)
    assert _relative(tree.solve_rhs(rhs), dense.solve_rhs(rhs)) < 10 * TOLERANCE
    uniform = np.zeros((len(dense), 3))
    uniform[:, 0] = 1.0
    assert _relative(tree.solve(uniform), dense.solve(uniform)) < 10 * TOLERANCE
    # the algebra alone: a tree truncated at 1e-10 is the LU of the very matrix its blocks come from
    strict = HierarchicalSolver(triangles, ground=ground, leaf=128, tolerance=1e-10)
    matrix = Assembler(strict.panels.take(strict.order), ground, FAR_FIELD_FACTOR).block(
        (0, len(strict)), (0, len(strict)), diagonal=True)
    expected = np.linalg.solve(matrix, rhs[:, strict.order].T).T
    assert _relative(strict.solve_rhs(rhs)[:, strict.order], expected) < 1e-8


def test_the_float32_program_applies_the_same_inverse(monkeypatch, three_buildings):
    tree = HierarchicalSolver(three_buildings, ground=True, leaf=256)
    rhs = np.random.default_rng(4).normal(size=(24, len(tree)))
    expected = tree.solve_rhs(rhs)[:, tree.order]
    inverse = tree.inverse(release=True)
    with pytest.raises(RuntimeError, match="released"):
        tree.solve_rhs(rhs)
    rows = rhs[:, tree.order].astype(np.float32)
    many = inverse.apply(rows)                                           # 24 rows: the numpy program
    assert many.dtype == np.float32 and _relative(many, expected) < 1e-5
    few = inverse.apply(rows[:3])                                        # 3 rows: compiled where numba is
    assert _relative(few, expected[:3]) < 1e-5
    with monkeypatch.context() as patch:
        patch.setenv("PGFLOW_JIT", "off")
        np.testing.assert_allclose(inverse.apply(rows[:3]), few, rtol=0, atol=1e-5 * np.abs(few).max())
    with pytest.raises(ValueError, match="rhs"):
        inverse.apply(rows[:, :-1])
    assert inverse.stored < 0.6 * len(tree) ** 2


def test_the_tree_keeps_bodies_whole_until_they_are_alone(three_buildings):
    labels = body_labels(three_buildings)
    order, root = panel_tree(three_buildings.mean(axis=1), labels, leaf=64)
    np.testing.assert_array_equal(np.sort(order), np.arange(len(three_buildings)))
    pending, leaves = [root], []
    while pending:
        node = pending.pop()
        bodies = np.unique(labels[order[node.start:node.stop]])
        if node.children is None:
            leaves.append(node)
            assert node.stop - node.start <= 64
        else:
            first, second = node.children
            halves = [set(labels[order[c.start:c.stop]]) for c in (first, second)]
            # a node of several bodies splits between them, never through one
            assert len(bodies) == 1 or not (halves[0] & halves[1])
            pending += [first, second]
    assert all(len(np.unique(labels[order[leaf.start:leaf.stop]])) == 1 for leaf in leaves)
    # a triangle soup (no shared vertices: every triangle its own body) still makes leaves of about 64
    soup = three_buildings + np.random.default_rng(0).normal(scale=1e-9, size=three_buildings.shape)
    soup_labels = body_labels(soup)
    assert soup_labels.max() + 1 == len(soup)
    order, root = panel_tree(soup.mean(axis=1), soup_labels, leaf=64)
    np.testing.assert_array_equal(np.sort(order), np.arange(len(soup)))


def test_the_set_up_never_holds_a_dense_matrix():
    box = trimesh.creation.box([1.9, 1.9, 2.5])
    box = box.subdivide().subdivide().subdivide().subdivide()              # 3072 faces
    box.apply_translation([0.0, 0.0, 1.3])
    n = len(box.faces)
    tracemalloc.start()
    try:
        HierarchicalSolver(box.triangles, ground=True)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # the dense path holds A and its LU factors (2 x 8 n^2 bytes, and the old one A^-1 besides); the tree its
    # factors (about a third of n^2 numbers at this size, a fifth at 5628 panels) and one coupling at a time
    assert peak < 8 * n ** 2


def test_the_coupled_response_gives_the_flow_past_a_sphere(sphere):
    response = CoupledResponse(sphere.triangles, GuidanceConfig(ground=False, solver="coupled"))
    probes = np.random.default_rng(0).normal(size=(300, 3))
    probes *= 1.5 / np.linalg.norm(probes, axis=1, keepdims=True)
    east = np.tile([1.0, 0.0, 0.0], (len(probes), 1))
    flow = east + response.lateral(probes, east)
    r = np.linalg.norm(probes, axis=1, keepdims=True)
    unit = probes / r
    analytic = east + 0.5 * (east - 3.0 * (unit @ [1.0, 0.0, 0.0])[:, None] * unit) / r ** 3
    # collocation on 1280 faces: 0.73 % of U at r = 1.5 R (DESIGN); the float32 far field adds little
    assert np.linalg.norm(flow - analytic, axis=1).max() <= 0.01


def test_the_set_up_tells_its_stages_with_counts(three_buildings):
    from pgflow_cli.guidance import Guidance

    heard = []
    Guidance(three_buildings, GuidanceConfig(solver="coupled", exact_panels=0),
             progress=lambda stage, done, total: heard.append((stage, done, total)))
    stages = [stage for stage, _, _ in heard]
    # three small buildings: the tree, then A^-T's blocks (flow.blocks) for the step
    assert stages[0] == "leaves" and stages[-1] == "blocks" and set(stages) == {"leaves", "couplings", "blocks"}
    assert [(done, total) for s, done, total in heard if s == "blocks"] == [(0, 1), (1, 1)]
    for stage in ("leaves", "couplings"):
        counts = [(done, total) for s, done, total in heard if s == stage]
        assert [done for done, _ in counts] == list(range(1, len(counts) + 1))
        assert {total for _, total in counts} == {len(counts)}
    # in the scale mode each cluster says which it is
    heard.clear()
    Guidance(three_buildings, GuidanceConfig(solver="scale", cluster_gap=0.01),
             progress=lambda stage, done, total: heard.append(stage))
    clusters = {stage.split(",")[0] for stage in heard}
    assert len(clusters) == 3 and all(c.startswith("cluster ") and c.endswith("/3") for c in clusters)


def test_a_terminal_shows_the_stages_and_a_pipe_nothing():
    import io

    from rich.console import Console

    from pgflow_cli.cli.progress import guidance_progress
    from pgflow_cli.scenario import load_scene

    scene = load_scene(Path(__file__).resolve().parents[1] / "scenarios" / "paper_s2_gate.yaml")
    with guidance_progress(Console(file=io.StringIO()), scene) as told:
        assert told is None                                        # not a terminal: nothing to tell
    screen = io.StringIO()
    with guidance_progress(Console(file=screen, force_terminal=True, width=160), scene) as told:
        told("couplings", 3, 7)
    text = screen.getvalue()
    assert "building the guidance" in text and "couplings" in text and "3/7" in text


def test_a_cached_factorization_is_keyed_by_who_assembled_it(monkeypatch, three_buildings):
    from pgflow_cli.guidance.build import response_key

    config = GuidanceConfig()
    compiled = response_key(three_buildings, config, "coupled", np.float64)
    with monkeypatch.context() as patch:
        patch.setenv("PGFLOW_JIT", "off")
        in_numpy = response_key(three_buildings, config, "coupled", np.float64)
    assert compiled != in_numpy and compiled == response_key(three_buildings, config, "coupled", np.float64)


def test_several_small_buildings_step_through_a_inverse_blocks(monkeypatch, three_buildings):
    from pgflow_cli.flow.blocks import BLOCK_BODY_PANELS, CompressedInverse, block_form_suits, panel_blocks

    tree = HierarchicalSolver(three_buildings, ground=True)
    assert block_form_suits(tree.bodies)                                   # three buildings of ~200 panels
    assert not block_form_suits(np.zeros(len(three_buildings), dtype=int))  # one body: the tree's own form
    assert not block_form_suits(np.repeat([0, 1], BLOCK_BODY_PANELS + 1))   # a body too large to block
    inverse_t = tree.inverse_transpose()
    dense = PanelSolver(three_buildings, ground=True).inverse_transpose()
    assert _relative(inverse_t.astype(float), dense) < 10 * TOLERANCE
    blocks = CompressedInverse(inverse_t, panel_blocks(tree.triangles))
    rhs = np.random.default_rng(2).normal(size=(24, len(tree)))
    expected = (rhs @ dense)[:, blocks.order]
    assert _relative(blocks.apply(rhs[:, blocks.order].astype(np.float32)), expected) < 10 * TOLERANCE
    assert _relative(blocks.apply(rhs[:3, blocks.order].astype(np.float32)), expected[:3]) < 10 * TOLERANCE
    with monkeypatch.context() as patch:
        patch.setenv("PGFLOW_JIT", "off")
        assert _relative(blocks.apply(rhs[:3, blocks.order].astype(np.float32)), expected[:3]) < 10 * TOLERANCE
    # between buildings a few directions each: fewer numbers than the tree's own form, which a step reads
    assert blocks.stored < tree.inverse().stored
    response = CoupledResponse(three_buildings, GuidanceConfig(solver="coupled"))
    assert isinstance(response.inverse, CompressedInverse)
