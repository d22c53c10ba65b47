import numpy as np
import pytest

from services.common import geometry as G


def test_finite_diff_uses_dt():
    x = np.array([[0.0], [1.0], [4.0], [9.0]])  # t² at dt = 1
    np.testing.assert_allclose(G.finite_diff(x, 1.0, 2), [[2.0], [2.0]])
    np.testing.assert_allclose(G.finite_diff(x, 0.5, 1), [[2.0], [6.0], [10.0]])
    with pytest.raises(ValueError):
        G.finite_diff(x, 0.0)


def test_ego_frame_round_trip_and_orientation():
    origin, heading = np.array([10.0, 5.0]), np.pi / 2
    ahead_world = np.array([10.0, 8.0])  # 3 m along the heading
    np.testing.assert_allclose(G.world_to_ego(ahead_world, origin, heading), [3.0, 0.0], atol=1e-12)
    pts = np.random.default_rng(0).normal(size=(5, 2))
    np.testing.assert_allclose(G.ego_to_world(G.world_to_ego(pts, origin, 0.7), origin, 0.7), pts)


def test_project_to_polyline_signed_offset_and_extrapolation():
    poly = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    s, l = G.project_to_polyline(np.array([[5.0, 1.0], [11.0, 5.0], [-2.0, -1.0]]), poly)
    np.testing.assert_allclose(s, [5.0, 15.0, -2.0])
    np.testing.assert_allclose(l, [1.0, -1.0, -1.0])


def test_batched_projection_equals_one_polyline_at_a_time():
    rng = np.random.default_rng(0)
    arc = np.stack([30 * np.sin(np.linspace(0, 2, 25)), 30 * (1 - np.cos(np.linspace(0, 2, 25)))], -1)
    polylines = [
        np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]),
        np.array([[-50.0, 4.0], [200.0, 4.0]]),  # one segment: extrapolates at both ends
        arc,  # longest: the others are padded
        np.array([[0.0, -4.0], [5.0, -4.0], [5.0, -4.0], [40.0, -3.0]]),  # a repeated point
    ]
    points = rng.uniform(-60, 60, size=(7, 3, 2))
    s, l, u = G.project_to_polylines_with_tangent(points, polylines)
    assert s.shape == l.shape == (4, 7, 3) and u.shape == (4, 7, 3, 2)
    for i, poly in enumerate(polylines):
        s1, l1, u1 = G.project_to_polyline_with_tangent(points, poly)
        np.testing.assert_allclose(s[i], s1, atol=1e-9)
        np.testing.assert_allclose(l[i], l1, atol=1e-9)
        np.testing.assert_allclose(u[i], u1, atol=1e-12)
    with pytest.raises(ValueError, match="at least one"):
        G.project_to_polylines_with_tangent(points, [])
    with pytest.raises(ValueError, match="M >= 2"):
        G.project_to_polylines_with_tangent(points, [np.zeros((1, 2))])


def test_drop_straight_points_keeps_the_line():
    straight = np.stack([np.linspace(-100.0, 100.0, 41), np.linspace(3.0, 13.0, 41)], -1)
    ang = np.linspace(0, 1.5, 16)
    curve = np.stack([20 * np.sin(ang), 20 * (1 - np.cos(ang))], -1)
    bend = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 0.0], [10.0, 0.0], [10.0, 5.0], [10.0, 10.0]])
    same = [(2.0, 2.0), (2.0, 2.0)]  # degenerate: left as it was
    out = G.drop_straight_points([straight, curve, bend, same])
    np.testing.assert_array_equal(out[0], straight[[0, -1]])
    np.testing.assert_array_equal(out[1], curve)  # it turns at every point
    np.testing.assert_array_equal(out[2], [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    np.testing.assert_array_equal(out[3], same)
    back = np.array([[0.0, 0.0], [5.0, 0.0], [1.0, 0.0]])  # a U-turn is not straight on
    np.testing.assert_array_equal(G.drop_straight_points([back])[0], back)
    assert G.drop_straight_points([]) == []
    points = np.random.default_rng(1).uniform(-120, 120, size=(50, 2))
    for before, after in zip([straight, curve, bend], out):
        for a, b in zip(G.project_to_polyline_with_tangent(points, before),
                        G.project_to_polyline_with_tangent(points, after)):
            np.testing.assert_allclose(a, b, atol=1e-9)
        np.testing.assert_allclose(G.distance_to_polyline(points, before), G.distance_to_polyline(points, after),
                                   atol=1e-9)


def test_heading_and_curvature_of_a_circle():
    r = 20.0
    ang = np.linspace(0, 1.0, 11)
    pts = np.stack([r * np.sin(ang), r * (1 - np.cos(ang))], -1)
    np.testing.assert_allclose(G.curvature(pts, 0.1)[2:-2], 1 / r, rtol=1e-2)
    np.testing.assert_allclose(G.segment_headings(pts), (ang[1:] + ang[:-1]) / 2, rtol=1e-3)


def test_box_overlap_touching_rotated_and_separate():
    a = G.box_corners(np.array([0.0, 0.0]), np.array(0.0), np.array(4.0), np.array(2.0))
    near = G.box_corners(np.array([3.9, 0.0]), np.array(0.0), np.array(4.0), np.array(2.0))
    far = G.box_corners(np.array([4.1, 0.0]), np.array(0.0), np.array(4.0), np.array(2.0))
    diag = G.box_corners(np.array([3.0, 2.0]), np.array(np.pi / 4), np.array(4.0), np.array(1.0))
    assert G.boxes_overlap(a, near) and not G.boxes_overlap(a, far)
    assert G.boxes_overlap(a, diag)
    # a box rotated 45° whose AABB overlaps but the box does not
    corner = G.box_corners(np.array([3.6, 2.6]), np.array(np.pi / 4), np.array(2.0), np.array(2.0))
    assert not G.boxes_overlap(a, corner)


def test_distance_to_polyline_is_clamped():
    poly = np.array([[0.0, 0.0], [10.0, 0.0]])
    np.testing.assert_allclose(G.distance_to_polyline(np.array([[15.0, 0.0], [5.0, -3.0]]), poly), [5.0, 3.0])


def test_closed_form_box_overlap_equals_the_corner_test():
    rng = np.random.default_rng(1)
    n = 4000
    a = (rng.uniform(-10, 10, size=(n, 2)), rng.uniform(-4, 4, n), rng.uniform(1, 30, n), rng.uniform(1, 3, n))
    b = (rng.uniform(-10, 10, size=(n, 2)), rng.uniform(-4, 4, n), rng.uniform(1, 8, n), rng.uniform(1, 3, n))
    expected = G.boxes_overlap(G.box_corners(*a), G.box_corners(*b))
    assert 0.1 * n < expected.sum() < 0.9 * n
    np.testing.assert_array_equal(G.oriented_boxes_overlap(*a, *b), expected)
    # broadcast: 5 boxes against 7, and boxes that touch along an edge overlap
    grid = G.oriented_boxes_overlap(a[0][:5, None], a[1][:5, None], a[2][:5, None], a[3][:5, None],
                                    b[0][None, :7], b[1][None, :7], b[2][None, :7], b[3][None, :7])
    assert grid.shape == (5, 7)
    np.testing.assert_array_equal(grid, G.boxes_overlap(G.box_corners(*(x[:5] for x in a))[:, None],
                                                        G.box_corners(*(x[:7] for x in b))[None]))
    assert G.oriented_boxes_overlap(np.zeros(2), 0.0, 4.0, 2.0, np.array([4.0, 0.0]), 0.0, 4.0, 2.0)
    assert not G.oriented_boxes_overlap(np.zeros(2), 0.0, 4.0, 2.0, np.array([4.01, 0.0]), 0.0, 4.0, 2.0)


def test_distance_to_polylines_matches_one_at_a_time():
    rng = np.random.default_rng(1)
    lines = [np.cumsum(rng.normal(size=(n, 2)) * 5, axis=0) for n in (5, 12, 2)]
    pts = rng.uniform(-20, 20, size=(7, 3, 2))
    many = G.distance_to_polylines(pts, lines)
    assert many.shape == (3, 7, 3)
    for i, line in enumerate(lines):
        np.testing.assert_allclose(many[i], G.distance_to_polyline(pts, line), atol=1e-9)


def test_polyline_tangent_is_the_direction_of_the_segment_holding_each_arc_length():
    poly = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0]])  # east 10 m, then north 5 m
    t = G.polyline_tangent(poly, np.array([-3.0, 2.0, 9.9, 10.5, 14.0, 30.0]))
    np.testing.assert_allclose(t, [[1, 0], [1, 0], [1, 0], [0, 1], [0, 1], [0, 1]])


def test_frenet_to_xy_follows_the_polyline_and_extends_its_ends_straight():
    poly = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])  # east, then north
    pts = G.frenet_to_xy(poly, np.array([5.0, 15.0, 25.0, -2.0]), np.array([1.0, 1.0, 0.0, 0.0]))
    assert pts == pytest.approx(np.array([[5.0, 1.0], [9.0, 5.0], [10.0, 15.0], [-2.0, 0.0]]))
    s, l = G.project_to_polyline(pts[:2], poly)
    assert s == pytest.approx([5.0, 15.0]) and l == pytest.approx([1.0, 1.0])
