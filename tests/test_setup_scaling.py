"""The faster set-up against the dense path and the analytic sphere flow.

The compressed inverse (randomized range finder whose sample doubles, no
full SVD) must apply A^-T as the dense inverse does to its truncation
(flow.batched.COMPRESSION_TOLERANCE, relative to the largest singular value),
and the coupled response built on it must give the analytic flow past a sphere.
"""

import numpy as np
import pytest
import trimesh

from pgflow_cli.flow import PanelSolver
from pgflow_cli.flow.batched import COMPRESSION_TOLERANCE, SINGLE, CompressedInverse, panel_blocks
from pgflow_cli.guidance.responses import CoupledResponse
from pgflow_cli.scenario.models import GuidanceConfig


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=3)         # 1280 faces: four blocks of 320 panels


def test_the_compressed_inverse_applies_a_inverse_as_the_dense_one_does(sphere):
    solver = PanelSolver(sphere.triangles)
    inverse_t = solver.inverse_transpose()
    blocks = panel_blocks(solver.triangles)
    assert len(blocks) >= 4
    compressed = CompressedInverse(inverse_t, blocks)
    order = compressed.order
    rhs = np.random.default_rng(3).normal(size=(8, len(solver)))
    dense = (rhs @ inverse_t)[:, order]
    fast = compressed.apply(rhs[:, order].astype(SINGLE)).astype(float)
    # the quarters of a sphere couple at ranks 18 to 61, past the first sample of 32 columns: only a
    # sample that grew holds more than 32 per off-diagonal block in all (measured: 565 in 12 blocks)
    off_diagonal = len(blocks) * (len(blocks) - 1)
    assert compressed.stored < 0.6 * len(solver) ** 2 and compressed.rank > 32 * off_diagonal
    scale = np.linalg.norm(rhs, axis=1) * np.linalg.norm(inverse_t, 2)
    assert (np.linalg.norm(fast - dense, axis=1) / scale).max() < 10 * COMPRESSION_TOLERANCE   # float32 and truncation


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
