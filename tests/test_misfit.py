"""The closest-point misfit: exact projections and a gradient that follows the surface."""

from __future__ import annotations

import numpy as np
import pytest

import liverreg as lr


@pytest.fixture(scope="module")
def cap(cap_mesh):
    return lr.load_mesh(cap_mesh(), fixed="flat", matching="cap")


def _brute_force_distance(points, X, tris):
    """Distance to a triangle mesh by dense sampling of every triangle (reference)."""
    n = 40
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1))
    keep = i + j <= n
    w = np.column_stack([i[keep], j[keep], n - i[keep] - j[keep]]) / n
    samples = np.einsum("sk,tkd->tsd", w, X[tris]).reshape(-1, 3)
    return np.array([np.min(np.linalg.norm(samples - p, axis=1)) for p in points])


def _cloud(body, rng, m=60, offset=3e-3):
    X = body.input_points
    tris = body.zones["matching"].triangles
    pick = tris[rng.choice(len(tris), m)]
    w = rng.dirichlet(np.ones(3), m)
    p = np.einsum("ij,ijk->ik", w, X[pick])
    return p + offset * rng.standard_normal((m, 3))


def test_projection_is_exact(cap):
    rng = np.random.default_rng(0)
    y = _cloud(cap, rng, m=15)
    mf = lr.Misfit(cap, y)
    value, _ = mf.surface_value_and_gradient(np.zeros((len(mf.nodes), 3)))
    ref = _brute_force_distance(y, mf.reference, mf.triangles)
    # dense sampling overestimates by at most its spacing; the exact one is never larger
    assert np.all(mf.last["distances"] <= ref + 1e-12)
    assert np.allclose(mf.last["distances"], ref, atol=5e-4)
    assert np.isclose(value, np.mean(mf.last["distances"] ** 2) / 2)


@pytest.mark.parametrize("loss,kw", [("l2", {}), ("huber", {"delta": 2e-3}),
                                     ("trimmed", {"trim": 0.2})])
def test_rest_value_is_the_undeformed_surfaces(cap, loss, kw):
    """J at zero displacement without an evaluation: the evaluation's value, and with
    ``below`` a lower bound, returned only when it reaches ``below``; what an evaluation
    keeps (its last details) is left as it was."""
    rng = np.random.default_rng(3)
    y = _cloud(cap, rng, m=80, offset=6e-3)
    weights = rng.uniform(0.5, 2.0, len(y))
    mf = lr.Misfit(cap, y, weights=weights, loss=loss, **kw)
    moved = 1e-3 * rng.standard_normal((len(mf.nodes), 3))
    mf.surface_value_and_gradient(moved)
    kept = mf.last
    exact, _ = lr.Misfit(cap, y, weights=weights, loss=loss, **kw).surface_value_and_gradient(
        np.zeros((len(mf.nodes), 3)))
    assert mf.rest_value() == pytest.approx(exact, rel=1e-12)
    assert mf.rest_value(below=10 * exact) == pytest.approx(exact, rel=1e-12)
    bound = mf.rest_value(below=0.0)
    assert 0.0 <= bound <= exact
    assert mf.last is kept


def test_rest_value_bound_with_a_weighted_trim(cap):
    """With unequal weights a trimmed J is no monotone function of the distances (the
    points it keeps change): the bound must still be below J (a draw where the sum of
    the bounds the trim would keep was 2.3 times J)."""
    X, tris = cap.input_points, cap.zones["matching"].triangles
    rng = np.random.default_rng(84)
    pick = tris[rng.choice(len(tris), 60)]
    p = np.einsum("ij,ijk->ik", rng.dirichlet(np.ones(3), 60), X[pick])
    off = rng.uniform(0, 4e-2, 60)
    y = p + off[:, None] * p / np.linalg.norm(p, axis=1)[:, None]  # out along the radius
    weights = np.where(off > 2.5e-2, 100.0, 1.0)  # the far ones heavy: trimmed
    mf = lr.Misfit(cap, y, weights=weights, loss="trimmed", trim=0.3)
    exact = mf.rest_value()
    assert mf.rest_value(below=0.0) <= exact
    assert mf.rest_value(below=exact * (1 + 1e-9)) == pytest.approx(exact, rel=1e-12)


def test_each_rank_queries_its_share_of_the_points(cap):
    # on several ranks the closest-point queries are divided among them and gathered:
    # every rank has the whole, exact answer, and queried about m / size points
    import igl

    comm = cap.comm
    rng = np.random.default_rng(7)
    y = _cloud(cap, rng, m=61)
    mf = lr.Misfit(cap, y)
    n = len(mf.nodes)
    calls, closest = [0], mf._closest

    def counted(query):
        calls[0] += 1
        return closest(query)

    mf._closest = counted
    for scale in (0.0, 1e-3, 4e-3):
        u = scale * np.sin(np.arange(3 * n)).reshape(n, 3)
        mf.surface_value_and_gradient(u)
        sq, _, p = igl.point_mesh_squared_distance(mf.points, mf.reference + u, mf.triangles)
        assert np.allclose(mf.last["distances"], np.sqrt(sq), rtol=0, atol=1e-12)
        assert np.allclose(mf.last["projections"], p, rtol=0, atol=1e-12)
    share, total = mf.queries["points"], comm.allreduce(mf.queries["points"])
    assert calls[0] >= 3 and total == calls[0] * len(y), (share, total, calls)
    assert share <= calls[0] * -(-len(y) // comm.size), (share, calls)


def test_every_rank_takes_rank_zeros_cloud(cap):
    # (on several ranks, in the suite's mpirun run) clouds of other sizes and noise on
    # every rank, as from an unseeded generator: rank 0's, on every rank, not a mix of
    # the ranks' shares, nor a hang
    comm = cap.comm
    y = _cloud(cap, np.random.default_rng(comm.rank), m=40 + comm.rank)
    w = np.linspace(1.0, 2.0, len(y))
    mf = lr.Misfit(cap, y, weights=w)
    y0, w0 = comm.bcast((y, w), root=0)
    assert np.array_equal(mf.points, y0) and np.array_equal(mf.weights, w0)
    value, _ = mf.surface_value_and_gradient(np.zeros((len(mf.nodes), 3)))
    alone = lr.Misfit(cap, y0, weights=w0)
    assert value == alone.surface_value_and_gradient(np.zeros((len(mf.nodes), 3)))[0]
    assert len(set(comm.allgather(value))) == 1


@pytest.mark.parametrize("loss,kw", [("l2", {}), ("huber", {"delta": 2e-3}),
                                     ("trimmed", {"trim": 0.2})])
def test_gradient_matches_finite_differences_with_moving_surface(cap, loss, kw):
    rng = np.random.default_rng(1)
    y = _cloud(cap, rng)
    w = rng.uniform(0.5, 2.0, len(y))
    mf = lr.Misfit(cap, y, weights=w, loss=loss, **kw)
    n = len(mf.nodes)
    u = 2e-3 * rng.standard_normal((n, 3))  # a deformed surface
    du = 1e-3 * rng.standard_normal((n, 3))
    _, g = mf.surface_value_and_gradient(u)
    # points off a convex edge project onto it: libigl may name either triangle
    # there, which must not matter
    eps = 1e-6
    jp, _ = mf.surface_value_and_gradient(u + eps * du)
    jm, _ = mf.surface_value_and_gradient(u - eps * du)
    fd = (jp - jm) / (2 * eps)
    assert np.isclose(fd, np.sum(g * du), rtol=1e-6, atol=1e-14), (fd, np.sum(g * du))


def test_robust_losses_limit_outliers(cap):
    rng = np.random.default_rng(2)
    y = _cloud(cap, rng, offset=1e-4)
    y[:5] += 0.05  # five gross outliers, 5 cm off
    l2 = lr.Misfit(cap, y)
    hub = lr.Misfit(cap, y, loss="huber", delta=1e-3)
    trim = lr.Misfit(cap, y, loss="trimmed", trim=0.1)
    zero = np.zeros((len(l2.nodes), 3))
    gl = np.abs(l2.surface_value_and_gradient(zero)[1]).max()
    gh = np.abs(hub.surface_value_and_gradient(zero)[1]).max()
    trim.surface_value_and_gradient(zero)
    assert gh < 0.1 * gl
    assert np.all(trim.last["weights"][:5] == 0)


def test_owned_gradient_is_the_surface_gradient(cap):
    rng = np.random.default_rng(3)
    mf = lr.Misfit(cap, _cloud(cap, rng))
    u = 1e-3 * rng.standard_normal((len(cap.dof_input), 3))
    value, g = mf.value_and_gradient(u)
    v2, gs = mf.surface_value_and_gradient(mf.surface_displacement(u))
    full = cap.to_input_order(g.reshape(-1, 3), fill=0.0)
    assert value == v2
    assert np.allclose(full[mf.nodes], gs)
    mask = np.ones(cap.n_input, bool)
    mask[mf.nodes] = False
    assert not full[mask].any()


@pytest.mark.parametrize("kwargs,message", [
    ({"points": np.zeros((0, 3))}, "non-empty"),
    ({"points": np.zeros((3, 2))}, "non-empty"),
    ({"points": np.full((2, 3), np.nan)}, "non-finite"),
    ({"points": np.zeros((2, 3)), "weights": [1.0]}, "weights"),
    ({"points": np.zeros((2, 3)), "weights": [-1.0, 1.0]}, "weights"),
    ({"points": np.zeros((2, 3)), "loss": "l1"}, "loss"),
    ({"points": np.zeros((2, 3)), "loss": "huber"}, "delta"),
    ({"points": np.zeros((2, 3)), "loss": "trimmed", "trim": 1.0}, "trim"),
])
def test_bad_inputs(cap, kwargs, message):
    with pytest.raises(ValueError, match=message):
        lr.Misfit(cap, **kwargs)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_displacement_that_is_not_finite_is_refused(cap, bad):
    """(It used to send the subset's choice into an endless doubling of its radius.)"""
    tris = cap.zones["matching"].triangles
    mf = lr.Misfit(cap, cap.input_points[np.unique(tris)][:20])
    u = np.zeros((len(mf.nodes), 3))
    u[0, 0] = bad
    with pytest.raises(ValueError, match="not finite"):
        mf.surface_value_and_gradient(u)


@pytest.mark.parametrize("where", ["u0", "S", "c"])
def test_a_linear_surface_that_is_not_finite_is_refused(cap, where):
    """(An endless doubling of the subset's radius, as for the surface above.)"""
    tris = cap.zones["matching"].triangles
    mf = lr.Misfit(cap, cap.input_points[np.unique(tris)][:20])
    n, k = len(mf.nodes), 4
    u0, S, c = np.zeros((n, 3)), np.ones((3 * n, k)) * 1e-3, np.ones(k)
    {"u0": u0, "S": S, "c": c}[where].flat[0] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        mf.linear_value_and_gradient(lr.LinearSurface(u0, S), c)
    if where == "c":  # after a good start too, on the subset's fast path
        good = np.ones(k)
        surface = lr.LinearSurface(u0, S)
        mf.linear_value_and_gradient(surface, good)
        with pytest.raises(ValueError, match="not finite"):
            mf.linear_value_and_gradient(surface, c)


def test_a_refilled_buffer_is_a_new_cloud(cap):
    """A camera loop refills one array with each frame: the misfit keeps its own copy
    (its k-d trees index it), so the refill changes nothing until set_points."""
    rng = np.random.default_rng(4)
    buf = _cloud(cap, rng, offset=1e-4)
    mf = lr.Misfit(cap, buf, weights=np.ones(len(buf)))
    zero = np.zeros((len(mf.nodes), 3))
    v0 = mf.surface_value_and_gradient(zero)[0]
    first = buf.copy()
    buf += 2e-3  # the next frame, in the same memory
    assert np.array_equal(mf.points, first)
    assert mf.surface_value_and_gradient(zero)[0] == v0
    mf.set_points(buf)
    check = lr.Misfit(cap, buf.copy())
    assert mf.surface_value_and_gradient(zero)[0] == check.surface_value_and_gradient(zero)[0]


def test_trimming_is_among_the_points_weighed(cap):
    """Points of weight zero are out already: the trimmed fraction is of the others, so
    that a weighted outlier is still trimmed."""
    rng = np.random.default_rng(6)
    y = _cloud(cap, rng, m=100, offset=1e-4)
    y[:10] += 0.03  # far, and given no weight
    y[10:15] += 0.01  # outliers among the weighed
    w = np.ones(100)
    w[:10] = 0.0
    mf = lr.Misfit(cap, y, weights=w, loss="trimmed", trim=0.1)
    mf.surface_value_and_gradient(np.zeros((len(mf.nodes), 3)))
    kept = mf.last["weights"]
    assert not kept[:15].any()  # the five outliers trimmed with the unweighed
    assert np.count_nonzero(kept) == 81  # ceil(0.9 x 90)


def test_missing_cloud_file(cap, tmp_path):
    with pytest.raises(FileNotFoundError):
        lr.Misfit(cap, tmp_path / "none.txt")


def test_near_subset_gives_the_full_surface_answer(cap):
    """The subset query is exact: same distances as libigl on the whole surface, over a
    walk of states that moves the surface, and across a change of cloud."""
    import igl

    rng = np.random.default_rng(3)
    y = _cloud(cap, rng, m=80, offset=1e-3)
    y = y[y[:, 0] > 0]  # a partial cloud, so that the subset is a real one
    mf = lr.Misfit(cap, y)
    u = np.zeros((len(mf.nodes), 3))
    smooth = np.sin(40 * mf.reference[:, [1, 2, 0]])
    for k in range(12):
        u = u + 4e-4 * k * smooth * rng.standard_normal(3)  # growing steps re-anchor
        mf.surface_value_and_gradient(u)
        X = mf.reference + u
        sq, _, _ = igl.point_mesh_squared_distance(mf.points, X, mf.triangles)
        assert np.allclose(mf.last["distances"], np.sqrt(sq), rtol=0, atol=1e-12)
        if k == 6:
            mf.set_points(y + 5e-4)
    assert mf.queries["subset"] > 0 and mf.queries["anchor"] > 1, mf.queries


def test_set_points_equals_a_new_misfit(cap):
    rng = np.random.default_rng(4)
    y1, y2 = _cloud(cap, rng, m=30), _cloud(cap, rng, m=45)
    u = 1e-3 * np.cos(30 * lr.Misfit(cap, y1).reference)
    mf = lr.Misfit(cap, y1)
    mf.surface_value_and_gradient(u)
    mf.set_points(y2)
    v1, g1 = mf.surface_value_and_gradient(u)
    v2, g2 = lr.Misfit(cap, y2).surface_value_and_gradient(u)
    # the same projections up to round-off (another tree may order the sums differently)
    assert v1 == pytest.approx(v2, rel=1e-12)
    assert np.allclose(g1, g2, rtol=0, atol=1e-9 * np.abs(g2).max())
    with pytest.raises(ValueError, match="weights"):
        mf.set_points(y1, weights=np.ones(3))



def _partial(cap, rng, m=80, axis=0):
    y = _cloud(cap, rng, m=m, offset=1e-3)
    return y[y[:, axis] > 0]  # a partial cloud, so that the subset is a real one


@pytest.mark.parametrize("scale", [1e-3, 3e-3])  # motions of about a triangle, and more
def test_linear_surface_query_is_exact_over_controls_and_clouds(cap, scale):
    """The linear path (subset rows, grown tree, a kept subset across new clouds and
    new linear surfaces) gives libigl's full-surface answer, value and derivative, at
    every state."""
    import igl

    rng = np.random.default_rng(5)
    mf = lr.Misfit(cap, _partial(cap, rng))
    n, k = len(mf.nodes), 6
    modes = np.stack([np.sin((20 + 7 * i) * mf.reference[:, [(i + 1) % 3, (i + 2) % 3, i % 3]])
                      for i in range(k)], axis=-1)  # (n, 3, k) smooth responses
    S = scale * modes.reshape(3 * n, k)
    surface = lr.LinearSurface(np.zeros((n, 3)), S)
    c = np.zeros(k)
    check = lr.Misfit(cap, mf.points)  # the plain path, for the derivative
    kept = 0  # new surfaces served by the subset already chosen
    for step in range(24):
        c = c + 0.15 * (1 + step % 5) * rng.standard_normal(k)  # small and large moves
        if step in (8, 16):  # a new frame: new points, partly elsewhere
            y = _partial(cap, rng, axis=step // 8 - 1)
            mf.set_points(y)
            check.set_points(y)
        if step in (4, 12, 20):  # a new linearisation: another S, through the state at c
            S = S * (1 + 0.2 * rng.standard_normal(S.shape))
            surface = lr.LinearSurface(surface.displacement(c) - (S @ c).reshape(n, 3), S)
            anchors = mf.queries["anchor"]
        value, grad = mf.linear_value_and_gradient(surface, c)
        if step in (4, 12, 20):
            kept += mf.queries["anchor"] == anchors
        X = mf.reference + surface.displacement(c)
        sq, _, _ = igl.point_mesh_squared_distance(mf.points, X, mf.triangles)
        assert np.allclose(mf.last["distances"], np.sqrt(sq), rtol=0, atol=1e-12)
        v2, g2 = check.surface_value_and_gradient(surface.displacement(c))
        assert value == pytest.approx(v2, rel=1e-10)
        assert np.allclose(grad, S.T @ g2.ravel(), rtol=0, atol=1e-9 * np.abs(grad).max())
    q = mf.queries
    # the grown tree outlived some states, and a subset outlived a new cloud
    assert q["tree"] < q["subset"] and q["anchor"] < 24, q
    assert kept >= 1, q


@pytest.mark.parametrize("linear", [False, True])
def test_a_far_state_does_not_make_every_later_evaluation_choose_again(cap, linear):
    """A state whose surface is far from the cloud (an optimiser's wild trial) needs the
    whole surface; the evaluations after it, back near the cloud, keep that choice and
    its tree (exact, nothing is left out) instead of choosing anew each time, and the
    next cloud chooses the subset a misfit that never saw the far state chooses."""
    import igl

    rng = np.random.default_rng(8)
    y = _cloud(cap, rng, m=80, offset=2e-4)
    y = y[y[:, 0] > 0.02]  # a small part of the cap, so that the subset is a real one
    mf, twin = lr.Misfit(cap, y), lr.Misfit(cap, y)
    n = len(mf.nodes)
    smooth = 1e-3 * np.sin(30 * mf.reference[:, [1, 2, 0]])
    surface = lr.LinearSurface(np.zeros((n, 3)), smooth.reshape(3 * n, 1))

    def evaluate(f, t):
        if linear:
            f.linear_value_and_gradient(surface, np.array([t]))
        else:
            f.surface_value_and_gradient(t * smooth)
        X = f.reference + t * smooth
        sq, _, _ = igl.point_mesh_squared_distance(f.points, X, f.triangles)
        assert np.allclose(f.last["distances"], np.sqrt(sq), rtol=0, atol=1e-12)

    for f in (mf, twin):
        evaluate(f, 0.5)
        assert len(f._near.subset) < len(f.triangles)  # a real subset
    evaluate(mf, 1e6)  # the surface a kilometre off: no subset is smaller than the whole
    anchors = mf.queries["anchor"]
    for t in np.linspace(0.4, 0.6, 6):
        for f in (mf, twin):
            evaluate(f, t)
    assert mf.queries["anchor"] == anchors, mf.queries
    for f in (mf, twin):
        f.set_points(y + 1e-4)
        evaluate(f, 0.5)
    assert len(mf._near.subset) == len(twin._near.subset) < len(mf.triangles)


def test_linear_surface_gain_bounds_the_motion(cap):
    rng = np.random.default_rng(6)
    n, k = 30, 5
    S = rng.standard_normal((3 * n, k))
    surface = lr.LinearSurface(np.zeros((n, 3)), S)
    for _ in range(20):
        dc = rng.standard_normal(k)
        moved = np.linalg.norm((S @ dc).reshape(n, 3), axis=1)
        assert np.all(moved <= surface.gain * np.linalg.norm(dc) * (1 + 1e-12))
    # the bound is attained by some direction: the gain is the block's norm
    i = 3
    _, sv, vt = np.linalg.svd(S.reshape(n, 3, k)[i])
    assert np.linalg.norm((S @ vt[0]).reshape(n, 3)[i]) == pytest.approx(surface.gain[i])
    with pytest.raises(ValueError, match="S must be"):
        lr.LinearSurface(np.zeros((n, 3)), S[:-1])


def test_linear_surface_keeps_only_the_last_controls_displacement():
    rng = np.random.default_rng(7)
    n, k = 30, 5
    u0, S = rng.standard_normal((n, 3)), rng.standard_normal((3 * n, k))
    surface = lr.LinearSurface(u0, S)
    c = rng.standard_normal(k)
    a = surface.displacement(c)
    assert np.allclose(a, u0 + (S @ c).reshape(n, 3)) and surface.displacement(c) is a
    c[2] += 1.0  # the same array, other values: not the kept answer
    b = surface.displacement(c)
    assert np.allclose(b, u0 + (S @ c).reshape(n, 3))
    assert np.allclose(surface.displacement(c - 0.5), u0 + (S @ (c - 0.5)).reshape(n, 3))
    with pytest.raises(ValueError, match="read-only"):
        b[0, 0] = 0.0  # a kept answer cannot be changed under its next caller


def test_linear_surface_nodes_far_from_the_cloud_moving_in(cap):
    """Triangles left out of the subset that move in front of the cloud are found:
    their motion (bounded, then computed) voids the subset's proof."""
    import igl

    rng = np.random.default_rng(7)
    mf = lr.Misfit(cap, _partial(cap, rng))  # points with x > 0
    n = len(mf.nodes)
    ref = mf.reference
    # one control: the x < 0 half of the cap (symmetric in x) folds onto the x > 0
    # half, 1 mm above it
    left = ref[:, 0] < 0
    mode = np.zeros((n, 3))
    mode[left, 0] = -2 * ref[left, 0]
    mode[left, 2] = 1e-3
    surface = lr.LinearSurface(np.zeros((n, 3)), mode.reshape(3 * n, 1))
    found_left_out = False
    for t in np.linspace(0.0, 1.0, 11):
        c = np.array([t])
        mf.linear_value_and_gradient(surface, c)
        X = ref + surface.displacement(c)
        sq, tri, _ = igl.point_mesh_squared_distance(mf.points, X, mf.triangles)
        assert np.allclose(mf.last["distances"], np.sqrt(sq), rtol=0, atol=1e-12)
        found_left_out |= bool(np.any(ref[mf.triangles[tri]][:, :, 0].max(axis=1) < 0))
    assert found_left_out  # the case happened: some points ended on the moved half
