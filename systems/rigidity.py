"""Graph matrices and bearing-rigidity theory (Ch. 2.2, Ch. 4), pure numpy.

Conventions: agents are indexed 0..n-1, ``positions`` has shape (n, d) with
d = 2 or 3, an edge (i, j) means agent i measures the bearing of agent j,
g_ij = (p_j - p_i) / ||p_j - p_i||. The oriented incidence matrix has -1 at
the tail i and +1 at the head j of each edge, so D^T p stacks p_j - p_i.
"""

import numpy as np

RANK_TOLERANCE = 1e-9


def check_edges(n, edges, allow_empty=False):
    """Edges as an (m, 2) int array; ValueError on self-loops, indices out
    of range, duplicates or a malformed list."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"number of agents must be a positive integer, "
                         f"got {n!r}")
    try:
        array = np.asarray(edges, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"edges must be pairs of indices, got {edges!r}") \
            from None
    if array.size == 0:
        if allow_empty:
            return np.zeros((0, 2), dtype=int)
        raise ValueError("edges must not be empty")
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"edges must be pairs of indices, got {edges!r}")
    if not np.all(np.isfinite(array)) or np.any(array != np.round(array)):
        raise ValueError(f"edge indices must be integers, got {edges!r}")
    array = array.astype(int)
    for k, (i, j) in enumerate(array):
        if not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"edge {k} ({i}, {j}) has an index out of range "
                             f"0..{n - 1}")
        if i == j:
            raise ValueError(f"edge {k} ({i}, {j}) is a self-loop")
    seen = set()
    for k, (i, j) in enumerate(array):
        if (i, j) in seen:
            raise ValueError(f"edge {k} ({i}, {j}) is listed twice")
        seen.add((i, j))
    return array


def check_positions(positions, dimension=None):
    """Positions as an (n, d) float array with d in (2, 3), all finite."""
    try:
        array = np.asarray(positions, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"positions must be a list of points, got "
                         f"{positions!r}") from None
    if array.ndim != 2 or array.shape[1] not in (2, 3):
        raise ValueError(f"positions must be n points of dimension 2 or 3, "
                         f"got shape {array.shape}")
    if dimension is not None and array.shape[1] != dimension:
        raise ValueError(f"positions have dimension {array.shape[1]}, "
                         f"expected {dimension}")
    bad = np.argwhere(~np.isfinite(array))
    if bad.size:
        i = int(bad[0, 0])
        raise ValueError(f"position of agent {i} is not finite: "
                         f"{array[i].tolist()!r}")
    return array


# ---- graph matrices (Eq. 2.30-2.34) -----------------------------------
def adjacency_matrix(n, edges, directed=False):
    """A[i, j] = 1 if (i, j) is an edge (and A[j, i] too if undirected)."""
    edges = check_edges(n, edges, allow_empty=True)
    A = np.zeros((n, n))
    for i, j in edges:
        A[i, j] = 1.0
        if not directed:
            A[j, i] = 1.0
    return A


def degree_matrix(n, edges, directed=False, which="out"):
    """Diagonal degree matrix; for a directed graph the out- (default) or
    in-degrees (``which="in"``)."""
    A = adjacency_matrix(n, edges, directed)
    if which not in ("out", "in"):
        raise ValueError(f"which must be 'out' or 'in', got {which!r}")
    return np.diag(A.sum(axis=1) if which == "out" else A.sum(axis=0))


def incidence_matrix(n, edges, directed=True):
    """n x m incidence matrix: oriented (-1 tail, +1 head) for a directed
    graph (Eq. 2.33), 0/1 for an undirected one (Eq. 2.32)."""
    edges = check_edges(n, edges, allow_empty=True)
    D = np.zeros((n, len(edges)))
    for k, (i, j) in enumerate(edges):
        D[i, k] = -1.0 if directed else 1.0
        D[j, k] = 1.0
    return D


def laplacian_matrix(n, edges, directed=False):
    """L = Delta - A (Eq. 2.34); out-degrees for a directed graph."""
    return degree_matrix(n, edges, directed) - adjacency_matrix(n, edges,
                                                                directed)


# ---- bearings -----------------------------------------------------------
def projection(g):
    """P = I - g g^T, the projector onto the plane orthogonal to unit g
    (any scalar type)."""
    g = np.asarray(g)
    return np.eye(g.size) - np.outer(g, g)


def _edge_vectors(positions, edges):
    positions = check_positions(positions)
    edges = check_edges(len(positions), edges)
    e = positions[edges[:, 1]] - positions[edges[:, 0]]
    lengths = np.linalg.norm(e, axis=1)
    for k, length in enumerate(lengths):
        if length < 1e-12:
            i, j = edges[k]
            raise ValueError(f"edge {k} ({i}, {j}): agents {i} and {j} are "
                             f"at the same point {positions[i].tolist()!r}")
    return positions, edges, e, lengths


def bearing_vectors(positions, edges):
    """(m, d) unit bearings g_ij of each edge."""
    _, _, e, lengths = _edge_vectors(positions, edges)
    return e / lengths[:, None]


def bearing_function(positions, edges):
    """The bearing function: all bearings stacked into one m d vector."""
    return bearing_vectors(positions, edges).ravel()


def bearing_rigidity_matrix(positions, edges):
    """R_B = d(bearing_function)/dp (m d x n d): block row k of edge (i, j)
    is -P_gk / ||e_k|| at agent i and +P_gk / ||e_k|| at agent j."""
    positions, edges, e, lengths = _edge_vectors(positions, edges)
    n, d = positions.shape
    R = np.zeros((len(edges) * d, n * d))
    for k, (i, j) in enumerate(edges):
        block = projection(e[k] / lengths[k]) / lengths[k]
        R[k * d:(k + 1) * d, i * d:(i + 1) * d] = -block
        R[k * d:(k + 1) * d, j * d:(j + 1) * d] = block
    return R


def trivial_motions(positions):
    """Basis of span{1 (x) I_d, p}: translations and scaling (n d x d+1)."""
    positions = check_positions(positions)
    n, d = positions.shape
    translations = np.kron(np.ones((n, 1)), np.eye(d))
    centred = (positions - positions.mean(axis=0)).reshape(-1, 1)
    return np.hstack([translations, centred])


def rank(matrix, tolerance=RANK_TOLERANCE):
    """Numerical rank with a tolerance relative to the largest singular
    value."""
    s = np.linalg.svd(matrix, compute_uv=False)
    if s.size == 0 or s[0] == 0.0:
        return 0
    return int(np.sum(s > tolerance * s[0]))


def null_space(matrix, tolerance=RANK_TOLERANCE):
    _, s, vt = np.linalg.svd(matrix)
    r = int(np.sum(s > tolerance * s[0])) if s.size and s[0] > 0 else 0
    return vt[r:].T


def _null_space_in_span(matrix, basis):
    """True iff Null(matrix) lies in span(basis)."""
    N = null_space(matrix)
    if N.shape[1] == 0:
        return True
    Q, _ = np.linalg.qr(basis)
    residual = N - Q @ (Q.T @ N)
    return bool(np.max(np.abs(residual)) < 1e-6)


def expected_rank(n, d):
    """d n - d - 1 (Eq. 4.2)."""
    return d * n - d - 1


def is_infinitesimally_rigid(positions, edges):
    """rank(R_B) = d n - d - 1 (Eq. 4.2)."""
    positions = check_positions(positions)
    n, d = positions.shape
    return rank(bearing_rigidity_matrix(positions, edges)) == \
        expected_rank(n, d)


def has_trivial_null_space(positions, edges):
    """Null(R_B) = span{1 (x) I_d, p} (Eq. 4.1)."""
    return _null_space_in_span(bearing_rigidity_matrix(positions, edges),
                               trivial_motions(positions))


# ---- bearing Laplacian and the target formation (Eq. 4.19-4.22) --------
def bearing_laplacian(desired_bearings, edges, n, directed=False):
    """B (n d x n d) from desired bearings g*_k of each edge (Eq. 4.19):
    [B]_ij = -P_g*ij for (i, j) an edge, [B]_ii = sum_k P_g*ik. For an
    undirected graph each edge also counts from j to i."""
    edges = check_edges(n, edges)
    g = np.asarray(desired_bearings, dtype=float)
    if g.ndim != 2 or g.shape[0] != len(edges) or g.shape[1] not in (2, 3):
        raise ValueError(f"desired_bearings must be one {2}- or 3-vector per "
                         f"edge ({len(edges)}), got shape {g.shape}")
    d = g.shape[1]
    B = np.zeros((n * d, n * d))
    for k, (i, j) in enumerate(edges):
        norm = np.linalg.norm(g[k])
        if not np.isfinite(norm) or norm < 1e-12:
            raise ValueError(f"desired bearing of edge {k} ({i}, {j}) must "
                             f"be finite and nonzero, got {g[k].tolist()!r}")
        P = projection(g[k] / norm)
        pairs = [(i, j)] if directed else [(i, j), (j, i)]
        for a, b in pairs:
            B[a * d:(a + 1) * d, b * d:(b + 1) * d] -= P
            B[a * d:(a + 1) * d, a * d:(a + 1) * d] += P
    return B


def laplacian_is_rigid(positions, edges):
    """rank(B) = d n - d - 1 for the bearings of `positions` (Eq. 4.4)."""
    positions = check_positions(positions)
    n, d = positions.shape
    B = bearing_laplacian(bearing_vectors(positions, edges), edges, n)
    return rank(B) == expected_rank(n, d)


def target_formation(desired_bearings, edges, leaders, leader_positions, n,
                     leader_velocities=None):
    """The unique target of Lemma 4.3.1: p_f* = -B_ff^-1 B_fl p_l (and
    v_f*, Eq. 4.21-4.22). Returns a dict with ``unique``, ``lambda_min_Bff``,
    ``followers`` (indices), ``follower_positions`` (or None) and
    ``follower_velocities``. ValueError on bad leader lists."""
    edges = check_edges(n, edges)
    leaders = [int(i) for i in leaders]
    if not leaders:
        raise ValueError("leaders must name at least one agent")
    for i in leaders:
        if not 0 <= i < n:
            raise ValueError(f"leader index {i} out of range 0..{n - 1}")
    if len(set(leaders)) != len(leaders):
        raise ValueError(f"leaders listed twice: {leaders!r}")
    B = bearing_laplacian(desired_bearings, edges, n)
    d = B.shape[0] // n
    p_l = check_positions(leader_positions, d)
    if len(p_l) != len(leaders):
        raise ValueError(f"{len(leaders)} leaders but {len(p_l)} leader "
                         f"positions")
    followers = [i for i in range(n) if i not in leaders]
    fi = np.concatenate([np.arange(i * d, (i + 1) * d) for i in followers]) \
        if followers else np.zeros(0, dtype=int)
    li = np.concatenate([np.arange(i * d, (i + 1) * d) for i in leaders])
    B_ff, B_fl = B[np.ix_(fi, fi)], B[np.ix_(fi, li)]
    eigenvalues = np.linalg.eigvalsh(B_ff) if followers else np.array([0.0])
    lam = float(eigenvalues.min())
    unique = bool(followers) and bool(lam > 1e-9 * max(1.0, eigenvalues.max()))
    result = {"unique": unique, "lambda_min_Bff": lam,
              "followers": followers, "follower_positions": None,
              "follower_velocities": None}
    if unique:
        p_f = -np.linalg.solve(B_ff, B_fl @ p_l.ravel())
        result["follower_positions"] = p_f.reshape(-1, d)
        if leader_velocities is not None:
            v_l = np.asarray(leader_velocities, dtype=float).reshape(-1)
            result["follower_velocities"] = -np.linalg.solve(
                B_ff, B_fl @ v_l).reshape(-1, d)
    return result


# ---- agents with a heading (R^d x S^1, Eq. 4.8, 4.11) -------------------
def _rz(angle, d):
    c, s = np.cos(angle), np.sin(angle)
    R = np.eye(d)
    R[0:2, 0:2] = [[c, -s], [s, c]]
    return R


def _skew_z(d):
    S = np.zeros((d, d))
    S[0, 1], S[1, 0] = -1.0, 1.0
    return S


def heading_bearings(positions, headings, edges):
    """(m, d) bearings in each observer's heading frame:
    b_ij = Rz(psi_i)^T (p_j - p_i) / ||p_j - p_i||."""
    positions, edges, e, lengths = _edge_vectors(positions, edges)
    headings = _check_headings(headings, len(positions))
    d = positions.shape[1]
    return np.array([_rz(headings[i], d).T @ e[k] / lengths[k]
                     for k, (i, _) in enumerate(edges)])


def _check_headings(headings, n):
    h = np.asarray(headings, dtype=float)
    if h.shape != (n,):
        raise ValueError(f"headings must have one angle per agent ({n}), "
                         f"got {np.asarray(headings).tolist()!r}")
    if not np.all(np.isfinite(h)):
        raise ValueError(f"headings must be finite, got {h.tolist()!r}")
    return h


def heading_rigidity_matrix(positions, headings, edges):
    """World-frame rigidity matrix of agents with a heading (Eq. 4.8):
    d(bearings)/d(p, psi), (m d) x ((d + 1) n); block row of edge (i, j):
    -P R_i^T / d_ij at p_i, +P R_i^T / d_ij at p_j, -S b_ij at psi_i."""
    positions, edges, e, lengths = _edge_vectors(positions, edges)
    n, d = positions.shape
    headings = _check_headings(headings, n)
    S = _skew_z(d)
    R = np.zeros((len(edges) * d, (d + 1) * n))
    for k, (i, j) in enumerate(edges):
        R_iT = _rz(headings[i], d).T
        b = R_iT @ e[k] / lengths[k]
        block = projection(b) @ R_iT / lengths[k]
        rows = slice(k * d, (k + 1) * d)
        R[rows, i * d:(i + 1) * d] -= block
        R[rows, j * d:(j + 1) * d] += block
        R[rows, d * n + i] = -S @ b
    return R


def heading_trivial_motions(positions):
    """Translations (d), scaling and a common rotation about z."""
    positions = check_positions(positions)
    n, d = positions.shape
    S = _skew_z(d)
    translations = np.vstack([np.kron(np.ones((n, 1)), np.eye(d)),
                              np.zeros((n, d))])
    centred = positions - positions.mean(axis=0)
    scaling = np.concatenate([centred.ravel(), np.zeros(n)])
    rotation = np.concatenate([(centred @ S.T).ravel(), np.ones(n)])
    return np.column_stack([translations, scaling, rotation])


def heading_expected_rank(n, d):
    """(d + 1) n - d - 2: all motions but the d + 2 trivial ones."""
    return (d + 1) * n - d - 2


def analyze_formation(positions, edges, headings=None, leaders=None,
                      leader_positions=None):
    """Everything `formation rigidity` reports, as a dict."""
    positions = check_positions(positions)
    n, d = positions.shape
    edges = check_edges(n, edges)
    if headings is None:
        R = bearing_rigidity_matrix(positions, edges)
        expected = expected_rank(n, d)
        trivial = trivial_motions(positions)
    else:
        R = heading_rigidity_matrix(positions, headings, edges)
        expected = heading_expected_rank(n, d)
        trivial = heading_trivial_motions(positions)
    r = rank(R)
    g = bearing_vectors(positions, edges)
    B = bearing_laplacian(g, edges, n)
    report = {
        "n": n, "dimension": d, "num_edges": len(edges),
        "with_headings": headings is not None,
        "rank": r, "expected_rank": expected,
        "infinitesimally_rigid": r == expected,
        "nullity": R.shape[1] - r,
        "null_space_trivial": _null_space_in_span(R, trivial),
        "laplacian_rank": rank(B),
        "laplacian_expected_rank": expected_rank(n, d),
    }
    if leaders is not None:
        if leader_positions is None:
            raise ValueError("leader_positions must be given with leaders")
        target = target_formation(g, edges, leaders, leader_positions, n)
        report["unique_target"] = target["unique"]
        report["lambda_min_Bff"] = target["lambda_min_Bff"]
        report["follower_positions"] = None if not target["unique"] else \
            target["follower_positions"].tolist()
    return report
