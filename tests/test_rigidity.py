import numpy as np
import pytest

from bearing_formation.systems import rigidity as R

SQUARE = [[0, 0], [1, 0], [1, 1], [0, 1]]
CYCLE = [[0, 1], [1, 2], [2, 3], [3, 0]]


def test_graph_matrices_of_a_directed_path_and_an_undirected_triangle():
    edges = [[0, 1], [1, 2]]
    np.testing.assert_array_equal(
        R.adjacency_matrix(3, edges, directed=True),
        [[0, 1, 0], [0, 0, 1], [0, 0, 0]])
    np.testing.assert_array_equal(R.degree_matrix(3, edges, directed=True),
                                  np.diag([1, 1, 0]))
    np.testing.assert_array_equal(
        R.degree_matrix(3, edges, directed=True, which="in"),
        np.diag([0, 1, 1]))
    np.testing.assert_array_equal(R.incidence_matrix(3, edges),
                                  [[-1, 0], [1, -1], [0, 1]])
    triangle = [[0, 1], [1, 2], [2, 0]]
    L = R.laplacian_matrix(3, triangle)
    np.testing.assert_array_equal(L, [[2, -1, -1], [-1, 2, -1], [-1, -1, 2]])
    np.testing.assert_array_equal(R.incidence_matrix(3, triangle,
                                                     directed=False),
                                  [[1, 0, 1], [1, 1, 0], [0, 1, 1]])
    D = R.incidence_matrix(3, triangle)
    np.testing.assert_array_equal(D @ D.T, L)


def test_square_without_diagonal_is_not_rigid_with_diagonal_it_is():
    report = R.analyze_formation(SQUARE, CYCLE)
    # 4 edges x 2 rows, each projector of rank 1: rank 4 < 2*4-2-1 = 5.
    assert (report["rank"], report["expected_rank"]) == (4, 5)
    assert not report["infinitesimally_rigid"]
    assert not report["null_space_trivial"]
    assert report["nullity"] == 4
    assert report["laplacian_rank"] == 4
    report = R.analyze_formation(SQUARE, CYCLE + [[0, 2]])
    assert (report["rank"], report["nullity"]) == (5, 3)
    assert report["infinitesimally_rigid"] and report["null_space_trivial"]
    assert report["laplacian_rank"] == 5


def test_triangle_is_rigid_and_collinear_points_are_not():
    triangle = [[0, 0], [2, 0], [0, 1]]
    assert R.is_infinitesimally_rigid(triangle, [[0, 1], [1, 2], [2, 0]])
    assert R.has_trivial_null_space(triangle, [[0, 1], [1, 2], [2, 0]])
    assert R.laplacian_is_rigid(triangle, [[0, 1], [1, 2], [2, 0]])
    line = [[0, 0], [1, 0], [3, 0]]
    edges = [[0, 1], [1, 2], [2, 0]]
    # All bearings along x: only the y rows count, and they only see
    # relative y (rank 2 of 3); any motion along the line is free, so the
    # middle agent can slide: a non-trivial motion, rank 2 < 2*3-2-1 = 3.
    assert R.rank(R.bearing_rigidity_matrix(line, edges)) == 2
    assert not R.is_infinitesimally_rigid(line, edges)
    assert not R.has_trivial_null_space(line, edges)


def test_tetrahedron_in_3d():
    tetra = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    complete = [[i, j] for i in range(4) for j in range(i + 1, 4)]
    assert R.expected_rank(4, 3) == 8
    assert R.is_infinitesimally_rigid(tetra, complete)
    # A path through the four vertices: 3 edges x rank 2 = 6 < 8.
    assert R.rank(R.bearing_rigidity_matrix(tetra, [[0, 1], [1, 2],
                                                    [2, 3]])) == 6


@pytest.mark.parametrize("seed", range(4))
def test_rigidity_matrix_is_the_jacobian_of_the_bearing_function(seed):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(5, 3))
    edges = [[0, 1], [1, 2], [2, 3], [3, 4], [4, 0], [1, 3]]
    J = R.bearing_rigidity_matrix(p, edges)
    h = 1e-7
    numeric = np.zeros_like(J)
    for k in range(p.size):
        dp = np.zeros(p.size)
        dp[k] = h
        numeric[:, k] = (R.bearing_function(p + dp.reshape(p.shape), edges)
                         - R.bearing_function(p - dp.reshape(p.shape),
                                              edges)) / (2 * h)
    np.testing.assert_allclose(J, numeric, atol=1e-6)
    # Translations and scaling never change bearings.
    np.testing.assert_allclose(J @ R.trivial_motions(p), 0.0, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("d", [2, 3])
def test_heading_rigidity_matrix_is_the_jacobian_of_own_frame_bearings(seed,
                                                                       d):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(4, d))
    psi = rng.uniform(-2, 2, size=4)
    edges = [[i, j] for i in range(4) for j in range(4) if i != j]
    J = R.heading_rigidity_matrix(p, psi, edges)
    q = np.concatenate([p.ravel(), psi])
    h = 1e-7

    def f(q):
        return R.heading_bearings(q[:4 * d].reshape(4, d), q[4 * d:],
                                  edges).ravel()
    numeric = np.column_stack([(f(q + h * e) - f(q - h * e)) / (2 * h)
                               for e in np.eye(q.size)])
    np.testing.assert_allclose(J, numeric, atol=1e-6)
    # Translations, scaling and a common rotation about z are trivial.
    np.testing.assert_allclose(J @ R.heading_trivial_motions(p), 0.0,
                               atol=1e-12)
    # The complete graph is rigid: (d + 1) n - d - 2 = 8 in 2-D, 11 in 3-D.
    assert R.rank(J) == R.heading_expected_rank(4, d) == {2: 8, 3: 11}[d]


def test_bearing_laplacian_is_symmetric_psd_with_translations_in_its_kernel():
    g = R.bearing_vectors(SQUARE, CYCLE + [[0, 2]])
    B = R.bearing_laplacian(g, CYCLE + [[0, 2]], 4)
    np.testing.assert_allclose(B, B.T)
    assert np.linalg.eigvalsh(B).min() > -1e-12
    np.testing.assert_allclose(B @ np.kron(np.ones(4), [1, 0]), 0, atol=1e-12)
    np.testing.assert_allclose(B @ np.asarray(SQUARE, float).ravel(), 0,
                               atol=1e-12)


def test_two_leader_square_has_a_unique_scaled_target():
    edges = CYCLE + [[0, 2]]
    g = R.bearing_vectors(SQUARE, edges)
    result = R.target_formation(g, edges, [0, 1], [[2, 3], [4, 3]], 4,
                                leader_velocities=[[0.1, 0], [0.1, 0]])
    assert result["unique"] and result["lambda_min_Bff"] > 0
    # Leaders 2 m apart: the unit square doubles and moves to (2, 3).
    np.testing.assert_allclose(result["follower_positions"],
                               [[4, 5], [2, 5]], atol=1e-12)
    np.testing.assert_allclose(result["follower_velocities"],
                               [[0.1, 0], [0.1, 0]], atol=1e-12)
    # Without the diagonal the followers can slide: not unique.
    g = R.bearing_vectors(SQUARE, CYCLE)
    result = R.target_formation(g, CYCLE, [0, 1], [[2, 3], [4, 3]], 4)
    assert not result["unique"]
    assert result["follower_positions"] is None
    assert result["lambda_min_Bff"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("positions, edges, match", [
    (SQUARE, [[0, 0]], "self-loop"),
    (SQUARE, [[0, 7]], "out of range"),
    ([[0, 0], [0, 0], [1, 1]], [[0, 1]], "same point"),
    ([[0, 0], [np.nan, 0]], [[0, 1]], "not finite"),
    ([[0, 0, 0, 0], [1, 1, 1, 1]], [[0, 1]], "dimension 2 or 3"),
    (SQUARE, [[0, 1], [0, 1]], "twice"),
    (SQUARE, [[0, 1.5]], "integers"),
])
def test_degenerate_input_is_rejected(positions, edges, match):
    with pytest.raises(ValueError, match=match):
        R.analyze_formation(positions, edges)


def test_mismatched_leaders_and_headings_are_rejected():
    g = R.bearing_vectors(SQUARE, CYCLE)
    with pytest.raises(ValueError, match="leader positions"):
        R.target_formation(g, CYCLE, [0, 1], [[0, 0]], 4)
    with pytest.raises(ValueError, match="out of range"):
        R.target_formation(g, CYCLE, [9], [[0, 0]], 4)
    with pytest.raises(ValueError, match="headings"):
        R.heading_rigidity_matrix(SQUARE, [0.0, 1.0], CYCLE)
