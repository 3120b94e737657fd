"""ibvs_geometry.capsule: closest point on a segment, capsule-sphere distance, Danskin rate."""

import numpy as np
import pytest

from ibvs_geometry import capsule_sphere_distance, capsule_sphere_distance_rate, segment_point_closest


def _brute_force(a, b, c, n=200001):
    """Reference: the segment sampled at ``n`` points, nearest sample (independent of the code)."""
    s = np.linspace(0.0, 1.0, n)
    pts = a[None] + s[:, None] * (b - a)[None]
    d = np.linalg.norm(pts - c[None], axis=1)
    i = int(np.argmin(d))
    return s[i], pts[i], d[i]


def test_closest_point_hand_cases():
    a, b = np.zeros(3), np.array([2.0, 0.0, 0.0])
    t, p, d = segment_point_closest(a, b, [0.5, 1.0, 0.0])
    assert t == pytest.approx(0.25) and d == pytest.approx(1.0)
    np.testing.assert_allclose(p, [0.5, 0.0, 0.0])
    t, p, d = segment_point_closest(a, b, [-3.0, 4.0, 0.0])  # beyond a: clamped to t = 0
    assert t == 0.0 and d == pytest.approx(5.0)
    t, p, d = segment_point_closest(a, b, [5.0, 0.0, 4.0])  # beyond b: clamped to t = 1
    assert t == 1.0 and d == pytest.approx(5.0)
    t, p, d = segment_point_closest(a, a, [0.0, 3.0, 4.0])  # degenerate segment: a point
    assert t == 0.0 and d == pytest.approx(5.0)


def test_closest_point_matches_brute_force_sampling():
    rng = np.random.default_rng(0)
    for _ in range(100):
        a, b = rng.normal(size=3), rng.normal(size=3)
        c = rng.normal(size=3) * 2.0
        t, p, d = segment_point_closest(a, b, c)
        ts, ps, ds = _brute_force(a, b, c)
        L = np.linalg.norm(b - a)
        h = L / 200000
        assert d <= ds + 1e-12  # the exact minimum is never above the sampled one
        assert d == pytest.approx(ds, abs=h * h + 1e-12 + h * 1e-6)  # quadratic: error O(h^2)
        assert abs(t - ts) <= 1e-4 + 1e-5 / max(L, 1e-9)
        np.testing.assert_allclose(p, a + t * (b - a), atol=1e-15)
        assert 0.0 <= t <= 1.0


def test_vectorised_equals_loop():
    rng = np.random.default_rng(1)
    a, b, c = rng.normal(size=(4, 5, 3)), rng.normal(size=(4, 5, 3)), rng.normal(size=(4, 5, 3))
    t, p, d = segment_point_closest(a, b, c)
    assert t.shape == (4, 5) and p.shape == (4, 5, 3) and d.shape == (4, 5)
    for i in range(4):
        for j in range(5):
            ti, pi, di = segment_point_closest(a[i, j], b[i, j], c[i, j])
            assert t[i, j] == ti and d[i, j] == di
            np.testing.assert_array_equal(p[i, j], pi)
    # broadcasting: one point against many segments
    t2, _, d2 = segment_point_closest(a, b, c[0, 0])
    assert d2.shape == (4, 5) and d2[0, 0] == d[0, 0]


def test_capsule_sphere_distance_sign_and_value():
    a, b = np.zeros(3), np.array([0.0, 0.0, 1.0])
    assert capsule_sphere_distance(a, b, 0.1, [0.5, 0.0, 0.5], 0.2) == pytest.approx(0.2)
    assert capsule_sphere_distance(a, b, 0.1, [0.25, 0.0, 0.5], 0.2) == pytest.approx(-0.05)
    assert capsule_sphere_distance(a, b, 0.1, [0.0, 0.0, 1.5], 0.1) == pytest.approx(0.3)  # over the end cap
    assert isinstance(capsule_sphere_distance(a, b, 0.1, [0.5, 0.0, 0.5], 0.2), float)


@pytest.mark.parametrize("bad", [
    dict(a=[0.0, np.nan, 0.0]), dict(b=[0.0, 0.0]), dict(c=[np.inf, 0, 0]), dict(r_capsule=-0.1),
    dict(r_sphere=np.nan),
])
def test_bad_inputs_raise_valueerror_naming_them(bad):
    kw = dict(a=[0.0, 0.0, 0.0], b=[1.0, 0.0, 0.0], r_capsule=0.1, c=[0.0, 1.0, 0.0], r_sphere=0.1) | bad
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        capsule_sphere_distance(**kw)


def _danskin_case(rng, where):
    """A segment, a point and velocities with the minimiser interior / clamped at 0 / at 1."""
    a, b = rng.normal(size=3), rng.normal(size=3)
    u = b - a
    perp = np.cross(u, rng.normal(size=3))
    perp /= np.linalg.norm(perp)
    s = {"interior": rng.uniform(0.2, 0.8), "a": rng.uniform(-1.0, -0.3), "b": rng.uniform(1.3, 2.0)}[where]
    c = a + s * u + rng.uniform(0.2, 1.0) * perp
    return a, b, c, rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)


@pytest.mark.parametrize("where", ["interior", "a", "b"])
def test_danskin_rate_matches_central_differences(where):
    rng = np.random.default_rng({"interior": 2, "a": 3, "b": 4}[where])
    h = 1e-6
    for _ in range(50):
        a, b, c, ad, bd, cd = _danskin_case(rng, where)
        t, _, _ = segment_point_closest(a, b, c)
        if where == "a":
            assert t == 0.0
        elif where == "b":
            assert t == 1.0
        else:
            assert 0.0 < t < 1.0
        f = lambda s: segment_point_closest(a + s * ad, b + s * bd, c + s * cd)[2]  # noqa: E731
        fd = (f(h) - f(-h)) / (2 * h)
        rate = capsule_sphere_distance_rate(a, b, c, ad, bd, cd)
        assert rate == pytest.approx(fd, rel=1e-6, abs=1e-7)
        # the contract's formula written out here, independently of the helper
        _, p, d = segment_point_closest(a, b, c)
        n = (c - p) / d
        assert n @ (cd - ((1 - t) * ad + t * bd)) == pytest.approx(fd, rel=1e-6, abs=1e-7)


def test_danskin_rate_vectorised():
    rng = np.random.default_rng(5)
    cases = [_danskin_case(rng, w) for w in ("interior", "a", "b") * 4]
    arrs = [np.array(x) for x in zip(*cases, strict=True)]
    rates = capsule_sphere_distance_rate(*arrs)
    for i, case in enumerate(cases):
        assert rates[i] == pytest.approx(float(capsule_sphere_distance_rate(*case)), rel=1e-14, abs=1e-15)
